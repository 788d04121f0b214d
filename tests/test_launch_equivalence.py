"""`cvfl launch` ≡ `cvfl simulate` on every metric except wall-clock timings, lost updates and plug-ins included.

Real processes on loopback (a server and ten vehicles) on the tiny task of
tests/blobs.py, against the in-process run of the same config and seed. The run with lost updates has a
process per vehicle; the others host five vehicles to a process (`cvfl launch --per-process 5`: each vehicle
still has its own identity, session and V2V service over gRPC), a fifth of the CPU of eleven processes'
start-up (tests/test_networked.py launches a process per vehicle on the real data set).
"""

import json

import pytest

from cvfl.launch import launch
from cvfl.simulation import run_simulation
from tests.conftest import RANDOM_HEADS, assert_same_metrics, blobs_config

pytestmark = pytest.mark.slow  # 3- and 11-process runs

# jitter × 4 on slow CPUs: some members miss their head's collection deadline every round
LOSSY = ("training.time_jitter=3.0", "training.batch_seconds=0.1")


def _launched(config, out, per_process: int = 5) -> list[dict]:
    launch(config, out, per_process=per_process)
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_a_run_with_lost_updates_is_the_same_over_the_network(tmp_path):
    config = blobs_config(*LOSSY, vehicles=10, rounds=3, seed=3)
    simulated, _ = run_simulation(config, tmp_path / "simulated")
    networked = _launched(config, tmp_path / "launched", per_process=1)
    assert sum(m["n_lost"] for m in simulated) > 0  # the case the metrics used to disagree on (train_loss)
    assert_same_metrics(networked, simulated)
    # what became of every vehicle, and why: the same records (rounds.jsonl holds no wall-clock time)
    assert (tmp_path / "launched" / "rounds.jsonl").read_text() == (tmp_path / "simulated" / "rounds.jsonl").read_text()


def test_a_plug_in_algorithm_plans_the_same_over_the_network(tmp_path):
    config = blobs_config(vehicles=10, rounds=3, seed=4, algorithm=RANDOM_HEADS)
    simulated, _ = run_simulation(config)
    networked = _launched(config, tmp_path)
    assert {m["algorithm"] for m in networked} == {"random-heads"}
    assert_same_metrics(networked, simulated)


@pytest.mark.parametrize("kind", ["sign-flip", "free-rider", "sample-inflation"])
def test_an_attacked_run_is_the_same_over_the_network(tmp_path, kind):
    """Malicious vehicles (and heads) drawn by the seed attack the same way in vehicle processes as in-process."""
    config = blobs_config("attack.fraction=0.3", f"attack.kind={kind}", "attack.scale=3", vehicles=10, rounds=3, seed=6)
    simulated, _ = run_simulation(config)
    networked = _launched(config, tmp_path)
    assert sum(m["n_attackers_participating"] for m in simulated) > 0
    assert_same_metrics(networked, simulated)


@pytest.mark.parametrize(
    "mec", [("aggregation.mec=flame",), ("aggregation.mec=anchored", "aggregation.root_samples=40")]
)
def test_a_defended_run_rejects_the_same_vehicles_at_both_tiers_over_the_network(tmp_path, mec):
    """Heads screen their members (anchored) and report whom they left out; the MEC runs FLAME, or judges
    against its own update on its root set, and quarantines."""
    config = blobs_config(
        "attack.fraction=0.3",
        "attack.kind=sign-flip",
        "attack.scale=3",
        *mec,
        "aggregation.head=anchored",
        "aggregation.quarantine_rounds=1",
        vehicles=10,
        rounds=3,
        seed=6,
    )
    simulated, _ = run_simulation(config)
    networked = _launched(config, tmp_path)
    assert all(m["head_rejected_ids"] for m in simulated) and any(m["rejected_ids"] for m in simulated)
    assert_same_metrics(networked, simulated)
