"""rounds.jsonl: what became of every vehicle's update, and why, from the round's plans and what arrived.

The fates are asserted from their definitions (docs/outputs.md, "rounds.jsonl") on a plan
written by hand and settled by the real settlement; a real run's records agree with its
metrics line by line.
"""

import json

import numpy as np
import pytest

from cvfl.learning.aggregation import Update
from cvfl.rounds.messages import Feedback, RoundPlan, Upload, VehiclePlan
from cvfl.rounds.record import CAUSES, OUTCOMES, round_record
from cvfl.rounds.settlement import settle
from cvfl.simulation import run_simulation
from tests.conftest import blobs_config

K = 11


def _update() -> Upload:
    return Update(np.zeros(3), 10, 0)  # type: ignore[return-value]


def _plans() -> tuple[RoundPlan, RoundPlan, dict[int, str]]:
    """A round of 11 vehicles, as estimated and as delivered on a trajectory, and why the truth made two late."""
    estimated = (
        VehiclePlan(0, "head", 0, members=(1, 2, 3), resource_blocks=(0,), arrival_s=5.0, deadline_s=50.0),
        VehiclePlan(1, "member", 0, head_id=0, arrival_s=1.0, deadline_s=3.0),
        VehiclePlan(2, "member", 0, head_id=0, arrival_s=4.0, deadline_s=3.0),  # late on the plan itself
        VehiclePlan(3, "member", 0, head_id=0, arrival_s=2.0, deadline_s=3.0),  # its link breaks at 1.5 s
        VehiclePlan(4, "member", 1, head_id=5, arrival_s=1.0, deadline_s=3.0),  # on time; its head is not
        VehiclePlan(5, "head", 1, members=(4,), resource_blocks=(1, 2), arrival_s=6.0, deadline_s=20.0),
        VehiclePlan(6, "direct", 0, resource_blocks=(3,), arrival_s=2.0, deadline_s=30.0),  # no update comes
        VehiclePlan(9, "direct", 1, resource_blocks=(4,), arrival_s=2.0, deadline_s=30.0),  # the MEC's rule
        VehiclePlan(10, "direct", 0, resource_blocks=(5,), arrival_s=2.0, deadline_s=30.0),
    )
    delivered = tuple(
        {3: VehiclePlan(3, "member", 0, head_id=0, arrival_s=2.0, deadline_s=1.5),
         5: VehiclePlan(5, "head", 1, members=(4,), resource_blocks=(1, 2), arrival_s=6.0, deadline_s=5.5)}.get(
            p.vehicle_id, p
        )
        for p in estimated
    )  # fmt: skip
    return RoundPlan(4, estimated), RoundPlan(4, delivered), {3: "link", 5: "handover"}


def _record(**changes):
    estimated, delivered, late = _plans()
    uploads = {
        0: Upload(0, _update(), (0,), rejected_members=(1,)),  # head 0's rule left member 1 out
        5: Upload(5, _update(), (5, 4)),
        9: Upload(9, _update(), (9,)),
        10: Upload(10, _update(), (10,)),
    }
    outcome = settle(delivered, uploads)
    reported = set(range(K)) - {8}
    feedback = [
        Feedback(v, 10, np.ones(2), 0.01, np.array([0.2, 0.7]) if v % 2 else np.array([0.9, 0.1])) for v in reported
    ]
    arguments = dict(
        round_index=4,
        positions_m=(np.arange(K) * 10.0, np.full(K, 2.0)),
        reported=reported,
        estimated=estimated,
        delivered=delivered,
        late=late,
        outcome=outcome,
        rejected={9},
        next_feedback=feedback,
        clustering_round=False,
    )
    return round_record(**(arguments | changes))


def test_every_update_gets_its_fate_and_its_cause():
    record = _record()
    fates = dict(enumerate(zip(record["outcome"], record["cause"])))
    assert fates[0] == ("received", "")
    assert fates[1] == ("head_rejected", "suspect")
    assert fates[2] == ("lost", "deadline")
    assert fates[3] == ("lost", "link")
    assert fates[4] == ("lost", "head")  # on time at head 5, whose upload the handover lost
    assert fates[5] == ("lost", "handover")
    assert fates[6] == ("lost", "missing")
    assert fates[9] == ("rejected", "suspect")
    assert fates[10] == ("received", "")
    assert fates[7] == fates[8] == ("", "")
    assert set(record["outcome"]) <= set(OUTCOMES) and set(record["cause"]) <= set(CAUSES)


def test_roles_links_blocks_and_versions_are_the_delivered_plans():
    record = _record()
    assert record["role"][7] == "idle" and record["role"][8] == "absent"  # 8 never answered Step 1
    assert [v for v, r in enumerate(record["role"]) if r == "head"] == [0, 5]
    assert [(v, h) for v, h in enumerate(record["head"]) if h >= 0] == [(1, 0), (2, 0), (3, 0), (4, 5)]
    assert record["rbs"][5] == [1, 2] and record["rbs"][1] == []
    assert record["version"][4] == 1 and record["version"][7] == -1
    assert record["preferred"][8] == -1 and record["preferred"][3] == 1 and record["preferred"][2] == 0
    assert record["deadline_s"][3] == 1.5 and record["deadline_s"][7] is None and record["arrival_s"][0] == 5.0
    assert record["x_m"][3] == 30.0 and record["round"] == 4 and record["clustering_round"] is False


def test_a_vehicle_off_the_network_has_no_position():
    x_m = np.arange(K) * 10.0
    x_m[8] = np.nan
    record = _record(positions_m=(x_m, np.where(np.isnan(x_m), np.nan, 2.0)))
    assert record["x_m"][8] is None and record["y_m"][8] is None
    json.dumps(record, allow_nan=False)  # what rounds.jsonl is written with


@pytest.mark.parametrize("shift", [False, True])
def test_a_runs_records_agree_with_its_metrics(tmp_path, shift):
    config = blobs_config("training.time_jitter=3.0", "training.batch_seconds=0.1", rounds=4, seed=3, shift=shift)
    history, _ = run_simulation(config, tmp_path)
    records = [json.loads(line) for line in (tmp_path / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in records] == [m["round"] for m in history]
    for record, metrics in zip(records, history):
        roles = record["role"]
        assert len(roles) == config.run.vehicles
        assert [v for v, r in enumerate(roles) if r == "head"] == metrics["cluster_heads"]
        assert [[v, h] for v, h in enumerate(record["head"]) if roles[v] == "member"] == metrics["members"]
        assert record["outcome"].count("received") + record["outcome"].count("rejected") == metrics["n_participants"]
        assert record["outcome"].count("lost") == metrics["n_lost"]
        assert [v for v, o in enumerate(record["outcome"]) if o == "head_rejected"] == metrics["head_rejected_ids"]
        assert sum(r != "absent" for r in roles) == metrics["n_reporting"]
        assert len({q for blocks in record["rbs"] for q in blocks}) == metrics["rb_used"]
        assert record["clustering_round"] == metrics["clustering_round"]
        assert record["n_model_versions"] == metrics["n_model_versions"]
        assert record["emulated_seconds"] == pytest.approx(metrics["emulated_seconds"], abs=1e-6)
    starts = [r["emulated_start_s"] for r in records]
    assert starts == pytest.approx(np.cumsum([0] + [m["emulated_seconds"] for m in history[:-1]]).tolist())
    assert sum(m["n_lost"] for m in history) > 0  # the case causes are for
    for r in records:  # no trajectory and no process to die: late on the plan, or behind a head that was
        for v, (outcome, cause) in enumerate(zip(r["outcome"], r["cause"])):
            if outcome == "lost":
                assert (cause == "deadline" and r["arrival_s"][v] > r["deadline_s"][v]) or (
                    cause == "head" and r["outcome"][r["head"][v]] == "lost"
                ), (r["round"], v)


@pytest.mark.parametrize("mobility", ["resample", "continuous"])
def test_the_records_positions_are_the_worlds_of_that_round(tmp_path, mobility):
    from cvfl.core.config import load_config
    from cvfl.report.round_plot import _rebuilt

    history, _ = run_simulation(blobs_config(f"world.mobility={mobility}", rounds=3, seed=5), tmp_path)
    config = load_config(tmp_path / "config.toml")
    for line in (tmp_path / "rounds.jsonl").read_text().splitlines():
        record = json.loads(line)
        _, x_m, y_m = _rebuilt(config, history, record["round"])  # what cvfl plot-round drew before rounds.jsonl
        assert record["x_m"] == pytest.approx(x_m.tolist(), abs=0.005)
        assert record["y_m"] == pytest.approx(y_m.tolist(), abs=0.005)
