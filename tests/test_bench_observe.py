"""`cvfl bench observe`: watched and plain runs alternate, each round timed from outside, and watching changes no
metric. Real `cvfl simulate` processes with --dashboard, a following client and both tracking stores."""

import pytest

from cvfl.bench.observe import run_observe_bench
from tests.conftest import blobs_config

pytestmark = pytest.mark.slow


def test_a_watched_run_is_followed_and_timed_against_the_plain_one():
    config = blobs_config("training.local_epochs=1", vehicles=6, rounds=4, seed=1)
    result = run_observe_bench(config, pairs=1, transport="simulate")
    assert result["same_non_timing_metrics"] is True
    assert result["observers"] == "view,tracking"  # all that cvfl simulate has
    assert result["events_streamed"] >= 4  # the client saw the run's rounds as they came
    assert result["plain_s_per_round"] > 0 and result["watched_s_per_round"] > 0
    assert result["cost_pooled"] == pytest.approx(result["watched_s_per_round"] / result["plain_s_per_round"] - 1)
    assert result["client_cpu_s_per_run"] > 0  # the clients' own CPU is told apart from the run's


def test_a_launch_is_scraped_at_once_and_then_every_interval():
    config = blobs_config("training.local_epochs=1", vehicles=6, rounds=4, seed=1)
    result = run_observe_bench(config, pairs=1, observers=("metrics",), scrape_every_s=0.2)
    assert result["same_non_timing_metrics"] is True and result["observers"] == "metrics"
    assert result["metrics_scrapes"] >= 3 and result["scrape_every_s"] == 0.2


def test_too_few_rounds_and_an_unknown_transport_are_refused():
    with pytest.raises(ValueError, match="at least 3 rounds"):
        run_observe_bench(blobs_config(rounds=2), transport="simulate")
    with pytest.raises(ValueError, match="launch or simulate"):
        run_observe_bench(blobs_config(rounds=4), transport="ray")
    with pytest.raises(ValueError, match="with transport launch"):  # cvfl simulate serves no metrics
        run_observe_bench(blobs_config(rounds=4), transport="simulate", observers=("metrics",))
    with pytest.raises(ValueError, match="scrape interval must be > 0"):
        run_observe_bench(blobs_config(rounds=4), scrape_every_s=0)
    with pytest.raises(ValueError, match="some of view, metrics, tracking"):
        run_observe_bench(blobs_config(rounds=4), observers=("browser",))
