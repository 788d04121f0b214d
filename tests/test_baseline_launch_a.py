"""`cvfl launch` ≡ `cvfl simulate` on every non-timing metric for the server-side baselines of issue 26
(fedavg-sampled, hierfavg, cfl, feddrift).

Real processes on loopback (a server and six vehicles, three to a process) on the tiny task of tests/blobs.py, against the
in-process run of the same config and seed, as in tests/test_launch_equivalence.py.
"""

import json

import pytest

from cvfl.launch import launch
from cvfl.simulation import run_simulation
from tests.conftest import assert_same_metrics, blobs_config

pytestmark = pytest.mark.slow  # 3-process runs

SMALL = {"vehicles": 6, "rounds": 3}


def _launched(config, out) -> list[dict]:
    # three vehicles to a process (--per-process): each its own identity, session and V2V service, and what is
    # compared, the metrics over the wire, unchanged; the torch import and the data set once a process (#191)
    launch(config, out, per_process=3)
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_fedavg_sampled_samples_the_same_vehicles_over_the_network(tmp_path):
    config = blobs_config(
        "run.clients_per_round=4", "training.local_epochs=1", algorithm="fedavg-sampled", seed=2, **SMALL
    )
    simulated, _ = run_simulation(config)
    networked = _launched(config, tmp_path)
    assert {m["algorithm"] for m in networked} == {"fedavg-sampled"}
    assert all(len(m["uploads"]) + m["n_lost"] == 4 for m in simulated)  # 4 sampled a round, the channel decides
    assert_same_metrics(networked, simulated)


def test_hierfavg_collects_at_the_same_fixed_edges_over_the_network(tmp_path):
    config = blobs_config(
        "hierfavg.edges=2", "hierfavg.kappa2=2", "training.local_epochs=1", algorithm="hierfavg", seed=1, **SMALL
    )
    simulated, _ = run_simulation(config)
    networked = _launched(config, tmp_path)
    assert {m["algorithm"] for m in networked} == {"hierfavg"}
    assert len({tuple(m["cluster_heads"]) for m in simulated}) == 1  # the same edge heads every round
    assert all(m["n_model_versions"] == 2 for m in simulated)  # κ₂ = 2: one model per edge
    assert any(len(carried) > 1 for m in simulated for _, carried in m["uploads"])  # members reached their edge
    assert_same_metrics(networked, simulated)


def test_cfl_splits_and_hands_out_the_same_versions_over_the_network(tmp_path):
    config = blobs_config(
        "run.clients_per_round=6",
        "cfl.eps1=100",  # ε₁ ≫ every mean update and ε₂ = 0: a cluster of ≥ 3 updates splits at once
        "cfl.eps2=0",
        "cfl.max_clusters=3",
        "training.local_epochs=1",
        algorithm="cfl",
        scenario="parking-lot",
        shift=True,
        seed=1,
        **SMALL,
    )
    simulated, _ = run_simulation(config)
    networked = _launched(config, tmp_path)
    assert {m["algorithm"] for m in networked} == {"cfl"}
    assert simulated[-1]["n_model_versions"] >= 2  # the vehicles trained more than one cluster's version
    assert_same_metrics(networked, simulated)


def test_feddrift_founds_and_merges_the_same_versions_over_the_network(tmp_path):
    from cvfl.simulation import build_simulation

    config = blobs_config(
        "run.clients_per_round=6",
        "feddrift.delta=0",  # any rise of a vehicle's loss is a drift,
        "feddrift.isolation_rounds=0",  # a new version is open the round after
        "feddrift.merge_delta=1",  # and open versions always merge
        "training.lr=0.2",
        "training.local_epochs=1",
        algorithm="feddrift",
        scenario="parking-lot",
        shift=True,
        seed=4,
        **SMALL,
    )
    engine, _ = build_simulation(config)
    simulated = engine.run()
    state = engine.state.algorithm
    assert state.drift_rounds and state.merge_rounds  # versions were founded, merged away and renumbered
    networked = _launched(config, tmp_path)
    assert {m["algorithm"] for m in networked} == {"feddrift"}
    assert_same_metrics(networked, simulated)
