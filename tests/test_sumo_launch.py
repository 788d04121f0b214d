"""`cvfl launch` ≡ `cvfl simulate` on sumo-freeway: the server runs SUMO, the vehicle processes need none."""

import json

import pytest

from cvfl.launch import launch
from cvfl.simulation import run_simulation
from tests.conftest import assert_same_metrics, blobs_config

pytestmark = pytest.mark.slow  # a server and ten vehicles in two processes


def test_a_sumo_run_is_the_same_over_the_network(tmp_path, monkeypatch):
    monkeypatch.setenv("CVFL_DATA_DIR", str(tmp_path / "cache"))  # the scenario is generated once, by simulate
    # a short road and slow CPUs: vehicles leave mid-round, so trajectory losses and joins are compared too
    config = blobs_config(
        "run.scenario=sumo-freeway",
        "world.road_length_m=400",
        "training.batch_seconds=0.5",
        vehicles=10,
        rounds=3,
        seed=5,
    )
    simulated, _ = run_simulation(config)
    launch(config, tmp_path / "run", per_process=5)  # five vehicles to a process, each its own session (#191)
    networked = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert sum(m["n_vehicles_left"] for m in simulated) > 0
    assert sum(m["n_lost_trajectory"] for m in simulated) > 0
    assert_same_metrics(networked, simulated)
