"""``cvfl bench launch``: the networked round against ``cvfl simulate`` at its default workers and on one process."""

import pytest

from cvfl.bench.networked import run_networked_bench
from tests.conftest import blobs_config


@pytest.mark.slow
def test_the_bench_names_each_sides_parallelism_and_compares_the_launch_with_both_simulations():
    config = blobs_config(vehicles=4, rounds=2)
    result = run_networked_bench(config, per_process=2, workers=2)
    assert (result["simulate_workers"], result["launch_vehicle_processes"]) == (2, 2)
    launch_s = result["launch_s_per_round"]
    assert result["ratio"] == pytest.approx(launch_s / result["simulate_s_per_round"])
    assert result["ratio_workers1"] == pytest.approx(launch_s / result["simulate_workers1_s_per_round"])
    # both simulations and both launches: one schedule, one set of metrics
    assert result["same_heads_every_round"] and result["same_non_timing_metrics"]
