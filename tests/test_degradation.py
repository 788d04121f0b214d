"""A run that learned little from its fleet says so (issue 24, part 5): the classification, from its definition
(docs/outputs.md, "Degraded runs"), then the programs: simulate, launch and the server, and `cvfl status`.

The cheap way to a round with no participant: a round deadline (``radio.round_deadline_s``) no upload can meet,
so the plan holds no one. The way to a starved fleet: a server that starts with 1 of its 3 vehicles.
"""

from __future__ import annotations

import json

import pytest

from cvfl.core.errors import ExitCode, RunDegraded
from cvfl.server.degradation import degradation, describe, final_status, refuse_degraded, round_causes
from cvfl.simulation import run_simulation
from tests.conftest import BLOBS_ENV, CvflServer, assert_same_metrics, blobs_args, blobs_config, one_line_error, run_cli

VEHICLES = 10


def _round(
    index: int = 1,
    participants: int = 4,
    lost: int = 0,
    head_rejected: tuple[int, ...] = (),
    rejected: tuple[int, ...] = (),
    uploads: list | None = None,
    reporting: int = VEHICLES,
) -> dict:
    """Return the metrics fields the classification reads, of one round (by default: 4 direct uploads, all in)."""
    return {
        "round": index,
        "n_participants": participants,
        "n_lost": lost,
        "head_rejected_ids": list(head_rejected),
        "rejected_ids": list(rejected),
        "n_reporting": reporting,
        "uploads": uploads if uploads is not None else [[k, [k]] for k in range(participants)],
    }


# --- the classification, a pure function ---------------------------------------------------------------------


def test_a_healthy_run_is_complete():
    degraded = degradation([_round(1), _round(2)], VEHICLES)
    assert degraded == {"rounds": [], "causes": {}}
    assert final_status(degraded) == "complete"


def test_one_round_without_participant_degrades_the_run_and_names_that_round():
    degraded = degradation([_round(1), _round(2, participants=0), _round(3)], VEHICLES)
    assert degraded == {"rounds": [2], "causes": {"no_participant": [2]}}
    assert final_status(degraded) == "degraded"
    assert describe(degraded, 3) == "no participant in round 2 of 3"


def test_no_participant_in_any_round():
    history = [_round(r, participants=0) for r in (1, 2, 3)]  # nothing planned at all: nothing refused either
    assert degradation(history, VEHICLES) == {"rounds": [1, 2, 3], "causes": {"no_participant": [1, 2, 3]}}
    assert describe(degradation(history, VEHICLES), 3) == "no participant in rounds 1-3 of 3"


def test_exactly_half_refused_is_not_most_and_one_more_is():
    # 4 planned: 2 arrived, 2 lost
    assert round_causes(_round(participants=2, lost=2), VEHICLES) == []
    # 5 planned: 2 arrived, 3 lost
    assert round_causes(_round(participants=2, lost=3), VEHICLES) == ["most_refused"]


def test_a_rejected_upload_refuses_every_contributor_and_a_head_rejection_counts_too():
    # head 0 carries members 1, 2, 3 and left member 4 out; direct 5 and 6 arrived: 7 planned
    uploads = [[0, [0, 1, 2, 3]], [5, [5]], [6, [6]]]
    assert round_causes(_round(participants=6, head_rejected=(4,), uploads=uploads), VEHICLES) == []
    # the MEC rejects the head's upload: 4 contributors + 1 left out = 5 of 7 refused
    assert round_causes(_round(participants=6, head_rejected=(4,), rejected=(0,), uploads=uploads), VEHICLES) == [
        "most_refused"
    ]
    # it rejects the two direct ones instead: 2 + 1 = 3 of 7, not most
    assert round_causes(_round(participants=6, head_rejected=(4,), rejected=(5, 6), uploads=uploads), VEHICLES) == []


def test_every_update_lost_is_both_no_participant_and_most_refused():
    assert round_causes(_round(participants=0, lost=3), VEHICLES) == ["no_participant", "most_refused"]


def test_a_starved_fleet_is_more_than_half_missing_from_step_1():
    assert round_causes(_round(reporting=VEHICLES // 2), VEHICLES) == []  # half missing: not most
    assert round_causes(_round(reporting=VEHICLES // 2 - 1), VEHICLES) == ["fleet_starved"]
    without = {k: v for k, v in _round().items() if k != "n_reporting"}  # a round written before the field
    assert round_causes(without, VEHICLES) == []


def test_causes_keep_their_own_rounds_and_a_stopped_run_keeps_its_status():
    history = [_round(1, participants=0), _round(2, reporting=2), _round(3), _round(4, participants=1, lost=4)]
    degraded = degradation(history, VEHICLES)
    assert degraded == {
        "rounds": [1, 2, 4],
        "causes": {"no_participant": [1], "most_refused": [4], "fleet_starved": [2]},
    }
    assert describe(degraded, 4) == (
        "no participant in round 1 of 4; most updates refused or lost in round 4 of 4; "
        "most of the fleet missing from Step 1 in round 2 of 4"
    )
    assert final_status(degraded, "quorum lost") == "quorum lost"


def test_strictness_refuses_only_a_degraded_run_with_exit_3():
    degraded = degradation([_round(1, participants=0), _round(2, participants=0)], VEHICLES)
    with pytest.raises(
        RunDegraded,
        match=r"^the run ended degraded \(--fail-on-degraded\): no participant in "
        r"rounds 1-2 of 2$",
    ) as info:
        refuse_degraded({"status": "degraded", "degraded": degraded, "rounds": 2})
    assert info.value.exit_code == ExitCode.DEGRADED
    refuse_degraded({"status": "complete", "degraded": {"rounds": [], "causes": {}}, "rounds": 2})
    refuse_degraded({"status": "quorum lost", "degraded": degraded, "rounds": 2})  # exited 2 already


def test_an_honest_run_is_complete_and_reports_its_whole_fleet_every_round():
    history, summary = run_simulation(blobs_config(vehicles=4, rounds=2, seed=1))
    assert summary["status"] == "complete" and summary["degraded"] == {"rounds": [], "causes": {}}
    assert [m["n_reporting"] for m in history] == [4, 4]


# --- the programs ---------------------------------------------------------------------------------------------

NO_ONE = ("radio.round_deadline_s=0.001",)  # no upload can meet it: every round's plan is empty
NO_ONE_LINE = "the run ended degraded (--fail-on-degraded): no participant in rounds 1-2 of 2"
SMALL = dict(vehicles=3, rounds=2, seed=1)


def _summary(out) -> dict:
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow  # programs in fresh interpreters
def test_simulate_says_degraded_exits_0_and_3_with_fail_on_degraded_and_status_names_the_cause(tmp_path):
    args = ["simulate", *blobs_args(*NO_ONE), "--vehicles", "3", "--rounds", "2", "--seed", "1", "--quiet"]
    result = run_cli(*args, "--out", str(tmp_path / "run"), env=BLOBS_ENV)
    assert result.returncode == 0, result.stderr
    assert "degraded" in result.stdout and "no participant in rounds 1-2 of 2" in result.stdout
    summary = _summary(tmp_path / "run")
    assert summary["status"] == "degraded"
    assert summary["degraded"] == {"rounds": [1, 2], "causes": {"no_participant": [1, 2]}}

    strict = run_cli(*args, "--out", str(tmp_path / "strict"), "--fail-on-degraded", env=BLOBS_ENV)
    assert strict.returncode == ExitCode.DEGRADED
    assert one_line_error(strict) == f"cvfl: error: {NO_ONE_LINE}"
    strict_summary = _summary(tmp_path / "strict")  # the outputs are written all the same
    assert (strict_summary["status"], strict_summary["degraded"]) == (summary["status"], summary["degraded"])

    status = run_cli("status", str(tmp_path / "run"), env=BLOBS_ENV)
    assert status.returncode == 0, status.stderr
    assert "finished, degraded" in status.stdout and "no participant in rounds 1-2 of 2" in status.stdout


@pytest.mark.slow  # a server and its vehicles
def test_launch_ends_degraded_as_simulate_does_and_fails_on_degraded(tmp_path):
    config = blobs_config(*NO_ONE, **SMALL)
    simulated, summary = run_simulation(config)
    result = run_cli(
        "launch",
        *blobs_args(*NO_ONE),
        "--vehicles",
        "3",
        "--rounds",
        "2",
        "--seed",
        "1",
        "--quiet",
        "--out",
        str(tmp_path / "run"),
        "--fail-on-degraded",
        "--per-process",  # the three vehicles in one process: the launcher's exit code is under test, not hosting
        "3",
        env=BLOBS_ENV,
        timeout_s=300,
    )
    assert result.returncode == ExitCode.DEGRADED, result.stderr
    assert result.stderr.strip().splitlines()[-1] == f"cvfl: error: {NO_ONE_LINE}"
    launched = _summary(tmp_path / "run")
    assert (
        (launched["status"], launched["degraded"])
        == (summary["status"], summary["degraded"])
        == ("degraded", {"rounds": [1, 2], "causes": {"no_participant": [1, 2]}})
    )
    assert_same_metrics(
        [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()], simulated
    )


@pytest.mark.slow  # a server and its vehicle
def test_a_server_short_of_most_of_its_fleet_ends_degraded_and_exits_3_when_strict(tmp_path):
    config = blobs_config("network.quorum=0.3", "network.join_timeout_s=20", **SMALL)
    with CvflServer(config, tmp_path, server_args=["--fail-on-degraded"]) as server:
        server.start_vehicle(vehicle_id=0)  # vehicles 1 and 2 never join: the server starts without them
        summary = server.next("done")["summary"]
        assert server.process.wait(timeout=60) == ExitCode.DEGRADED
        assert [m["n_reporting"] for m in server.metrics()] == [1, 1]
    assert summary["status"] == "degraded"
    assert summary["degraded"] == {"rounds": [1, 2], "causes": {"fleet_starved": [1, 2]}}
    assert server.log.read_text().strip().splitlines()[-1] == (
        "cvfl-server: error: the run ended degraded (--fail-on-degraded): most of the fleet missing from Step 1 in "
        "rounds 1-2 of 2"
    )
