"""`cvfl launch` ≡ `cvfl simulate` on every non-timing metric for the training-side baselines (issue 26).

FedProx's µ reaches each vehicle process only in the configuration the server sends at Join, and CVFL with a
proximal term trains it on both tiers: a vehicle that trained without it would upload other weights, and
every later round's metrics would differ. IFCA's vehicles report every version's loss in their Step 1 feedback
over the wire, and the MEC plans each on the version of least loss: a loss lost or misread on the way would
send a vehicle to train another version. Real processes on loopback (a server and six vehicles, three to a process) on the tiny
task of tests/blobs.py, against the in-process run of the same config and seed.
"""

import json

import pytest

from cvfl.launch import launch
from cvfl.simulation import run_simulation
from tests.conftest import assert_same_metrics, blobs_config

pytestmark = pytest.mark.slow  # 3-process runs

SMALL = ("training.local_epochs=1",)


def _launched(config, out) -> list[dict]:
    # three vehicles to a process (--per-process): each its own identity, session and V2V service, and what is
    # compared, the metrics over the wire, unchanged; the torch import and the data set once a process (#191)
    launch(config, out, per_process=3)
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize(
    ("algorithm", "overrides"),
    [
        ("fedprox", ()),  # its own µ = 0.01, set by the algorithm's default
        ("cvfl", ("training.proximal_mu=0.1",)),  # the proximal term on CVFL's two tiers
        ("ifca", ("ifca.warmup_rounds=1", "run.shift=true")),  # rounds 2 and 3 planned on the vehicles' losses
    ],
)
def test_a_baseline_runs_the_same_over_the_network(tmp_path, algorithm, overrides):
    config = blobs_config(*SMALL, *overrides, vehicles=6, rounds=3, seed=5, algorithm=algorithm)
    assert config.training.proximal_mu > 0 if algorithm != "ifca" else config.training.proximal_mu == 0
    simulated, _ = run_simulation(config)
    networked = _launched(config, tmp_path)
    assert {m["algorithm"] for m in networked} == {algorithm}
    assert sum(m["n_participants"] for m in simulated) > 0
    if algorithm == "ifca":
        assert {m["n_model_versions"] for m in networked} == {2}
    assert_same_metrics(networked, simulated)
