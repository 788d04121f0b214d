"""Integration: a real cvfl-server and real cvfl-vehicle processes over loopback gRPC."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from cvfl.core.config import load_config
from cvfl.core.errors import ExitCode
from cvfl.launch import launch
from cvfl.learning.datasets import DEBIAN_FASHION_MNIST_DIR
from cvfl.simulation import run_simulation
from tests.conftest import CvflServer, assert_same_metrics, blobs_config

pytestmark = pytest.mark.skipif(not DEBIAN_FASHION_MNIST_DIR.is_dir(), reason="needs dataset-fashion-mnist")
pytestmark = [pytestmark, pytest.mark.slow]  # 11-process runs, kills and restarts: left out of `make test-fast`


@pytest.fixture(scope="module")
def shift_runs(tmp_path_factory):
    """The same shift config, launched as 11 processes and simulated in-process."""
    out = tmp_path_factory.mktemp("launch")
    config = load_config(
        None, ["clustering.round=3", "clustering.fraction=1.0"], vehicles=10, rounds=4, seed=1, shift=True
    )
    summary = launch(config, out / "net")
    simulated, _ = run_simulation(config)
    networked = [json.loads(line) for line in (out / "net" / "metrics.jsonl").read_text().splitlines()]
    return config, summary, networked, simulated, out / "net"


def test_launch_writes_the_same_outputs_as_simulate(shift_runs):
    config, summary, networked, _, out = shift_runs
    assert (out / "config.toml").is_file() and (out / "summary.json").is_file()
    assert load_config(out / "config.toml") == config
    assert json.loads((out / "summary.json").read_text())["final_test_accuracy"] == summary["final_test_accuracy"]
    assert len(networked) == config.run.rounds


def test_launch_equals_simulate_round_by_round(shift_runs):
    _, _, networked, simulated, _ = shift_runs
    assert_same_metrics(networked, simulated)  # every field but the wall-clock timings


def test_shift_run_crosses_t_c_and_ends_with_two_versions(shift_runs):
    _, _, networked, _, _ = shift_runs
    assert [m["n_model_versions"] for m in networked] == [1, 1, 2, 2]
    assert networked[2]["clustering_round"]


def test_members_reach_the_mec_only_through_their_head(shift_runs):
    _, _, networked, _, _ = shift_runs
    for m in networked:
        if m["clustering_round"]:  # Step 5: raw updates straight from each vehicle
            assert m["n_cluster_heads"] == 0 and all(contributors == [sender] for sender, contributors in m["uploads"])
            continue
        head_of = dict(m["members"])
        assert {sender for sender, _ in m["uploads"]} <= set(m["cluster_heads"])
        for sender, contributors in m["uploads"]:
            assert contributors[0] == sender and all(head_of[c] == sender for c in contributors[1:])
        assert sum(len(c) for _, c in m["uploads"]) > len(m["uploads"])  # some members did get through


def test_links_that_break_early_make_every_member_late(tmp_path):
    config = load_config(None, ["world.link_lifetime_factor=0.001"], vehicles=10, rounds=2, seed=3)
    # five vehicles to a process: each still serves V2V on its own port, and a head refuses a late member over gRPC
    launch(config, tmp_path, per_process=5)
    for m in (json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()):
        assert m["n_members"] > 0
        assert m["n_lost"] == m["n_members"]  # every member refused by its head, counted
        assert m["n_participants"] == m["n_cluster_heads"]  # the heads' own updates still arrive


@pytest.fixture
def fault_config():
    # parking lot: every vehicle in range and never leaving, so all 6 are scheduled every round.
    # time_scale=1: a round lasts its emulated ≈ 3 s in wall-clock time, asleep: each vehicle trains its one epoch,
    # then waits for its upload's emulated arrival (round 2's victims: member 1.5 s, head 2.8 s after the plan), so
    # a vehicle killed as the plan goes out is killed mid-round however loaded the machine, and rounds last as long
    # under load as on a quiet machine. 20 rounds leave 14 (≈ 40 s) after round 3 for a restarted vehicle's rejoin
    # (≈ 10 s on a loaded machine) and the 3 plans after it.
    return load_config(
        None, ["network.grace_s=10", "network.time_scale=1"], scenario="parking-lot", vehicles=6, rounds=20, seed=2
    )


@pytest.mark.parametrize("victim_role", ["member", "head"])
def test_a_vehicle_killed_mid_round_is_lost_then_rejoins(tmp_path, fault_config, victim_role):
    # rounds of ≈ 3 s, mostly waiting (before: 20 local epochs a round, to make training outlast the kill); the
    # run is stopped once the restarted victim is scheduled again
    run = CvflServer(fault_config, tmp_path, timeout_s=900)
    vehicles = {k: run.start_vehicle(vehicle_id=k) for k in range(fault_config.run.vehicles)}
    try:
        plan = run.next("plan")  # round 1
        assert plan["round"] == 1
        plan = run.next("plan")  # round 2: kill one vehicle as soon as instructions go out
        roles = {v: role for v, role, _ in plan["vehicles"]}
        victim = next(v for v, role in roles.items() if role == victim_role)
        members_of_victim = [v for v, role, head in plan["vehicles"] if role == "member" and head == victim]
        killed_at = time.monotonic()
        os.kill(vehicles[victim].pid, signal.SIGKILL)
        metrics = run.next("round")["metrics"]
        assert metrics["round"] == 2
        # the round ends within its wall-clock deadline (grace) plus the time to train (up to 10 s under load)
        assert time.monotonic() - killed_at < fault_config.network.grace_s + 15
        delivered = {c for _, contributors in metrics["uploads"] for c in contributors}
        assert victim not in delivered
        assert metrics["n_lost"] >= 1 + (len(members_of_victim) if victim_role == "head" else 0)
        assert metrics["n_participants"] + metrics["n_lost"] == len(plan["vehicles"])
        # the next round schedules without it
        plan3 = run.next("plan")
        assert victim not in {v for v, _, _ in plan3["vehicles"]}
        # restarted, it joins again and is scheduled again (it may miss the broadcast under way)
        vehicles[victim] = run.start_vehicle(vehicle_id=victim)
        while run.next("joined")["vehicle"] != victim:
            pass
        later = [run.next("plan") for _ in range(3)]
        assert any(victim in {v for v, _, _ in p["vehicles"]} for p in later)
        # what is under test is done; the rounds left would only take time: SIGTERM ends the run as Ctrl-C does
        run.process.terminate()
        assert run.process.wait(timeout=60) == ExitCode.TERMINATED
    finally:
        run.stop()


def _alive(pids):
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        # a zombie is gone for good; only running processes count
        state = (
            open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
            if os.path.exists(f"/proc/{pid}/stat")
            else "X"
        )
        if state != "Z":
            alive.append(pid)
    return alive


def _descendants(pid):
    children = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(c) for c in children] + [d for c in children for d in _descendants(int(c))]


@pytest.mark.parametrize("whole_group", [True, False])
def test_ctrl_c_on_launch_leaves_no_process_behind(tmp_path, whole_group):
    launcher = subprocess.Popen(
        # rounds enough that the run cannot end before the signal, however slowly this test is scheduled
        [
            sys.executable,
            "-m",
            "cvfl.cli.main",
            "launch",
            "--vehicles",
            "4",
            "--rounds",
            "2000",
            "--out",
            str(tmp_path),
            "-q",
            "--per-process",
            "2",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # as from a terminal: a suite started in the background (`cmd &`) inherits SIGINT ignored, and Python keeps it so
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120
    while not (tmp_path / "metrics.jsonl").is_file() or not (tmp_path / "metrics.jsonl").read_text():
        assert time.monotonic() < deadline and launcher.poll() is None, "the run never started a round"
        time.sleep(0.2)
    children = _descendants(launcher.pid)
    assert len(children) >= 3  # the server and two processes of two vehicles each
    if whole_group:  # a terminal's Ctrl-C reaches every process of the foreground group
        os.killpg(launcher.pid, signal.SIGINT)
    else:  # only the launcher is interrupted: it must stop its children itself
        launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=60) != 0
    assert "Traceback" not in launcher.stderr.read()
    assert _alive(children) == []


def test_time_scale_makes_rounds_last_their_emulated_duration(tmp_path):
    config = load_config(None, ["network.time_scale=0.5"], vehicles=4, rounds=2, seed=4)
    launch(config, tmp_path, per_process=4)  # the waiting is the server's and each vehicle's, hosted or not
    networked = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    simulated, _ = run_simulation(config)  # in-process ignores time_scale: same schedule, no waiting
    for net, sim in zip(networked, simulated):
        assert net["emulated_seconds"] > 1.0  # δ = 2 s alone makes a round last seconds
        assert net["wall_seconds"] >= 0.9 * 0.5 * net["emulated_seconds"]
        assert (net["cluster_heads"], net["members"], net["n_lost"]) == (
            sim["cluster_heads"],
            sim["members"],
            sim["n_lost"],
        )
    assert all(m["wall_seconds"] < 0.5 * m["emulated_seconds"] for m in simulated)


def test_step_5_is_retried_when_raw_uploaders_are_killed(tmp_path):
    """Round 2 is Step 5; two of its three raw uploaders die before uploading: Step 5 runs again in round 3."""
    config = blobs_config(
        "clustering.round=2", "clustering.fraction=0.5", "network.grace_s=10", vehicles=6, rounds=4, seed=1, shift=True
    )
    with CvflServer(config, tmp_path) as run:
        vehicles = {k: run.start_vehicle(vehicle_id=k) for k in range(config.run.vehicles)}
        while (plan := run.next("plan"))["round"] < 2:
            pass
        raw = [v for v, role, _ in plan["vehicles"] if role == "raw"]
        assert len(raw) == 3
        for victim in raw[:2]:
            os.kill(vehicles[victim].pid, signal.SIGKILL)
        run.next("done")
        assert run.process.wait(timeout=60) == 0
        metrics = run.metrics()
    assert [m["round"] for m in metrics if m["clustering_round"]] == [2, 3]
    assert metrics[1]["n_participants"] == 1 and metrics[1]["n_model_versions"] == 1  # one update: nothing to compare
    assert metrics[-1]["n_model_versions"] == 2
