"""Crash-proof runs: a SIGKILLed run resumes to the uninterrupted one; a busy, read-only or full --out.

Real `cvfl simulate` processes on the tiny task of tests/blobs.py.
"""

import json
import os
import random
import signal
import subprocess
import time

import pytest

from cvfl.core.config import dump_config
from cvfl.core.errors import ExitCode
from cvfl.launch import program_command
from cvfl.server.checkpoint import load_checkpoint
from cvfl.simulation import run_simulation
from tests.conftest import CvflServer, assert_same_metrics, blobs_config, run_cli

pytestmark = pytest.mark.slow

# Step 5 at round 4 (clustering state), continuous mobility (the world's state), jitter: all must survive
SLOW_ROUNDS = (
    "training.local_epochs=40",
    "clustering.round=4",
    "clustering.fraction=1.0",
    "world.mobility=continuous",
    "training.time_jitter=0.5",
)
ROUNDS = 8


def _config(tmp_path, *overrides):
    config = blobs_config(*SLOW_ROUNDS, *overrides, rounds=ROUNDS, seed=7, shift=True)
    path = tmp_path / "config.toml"
    dump_config(config, path)
    return config, path


def _start(config_path, out, *flags):
    return subprocess.Popen(
        [
            *program_command("cvfl.cli.main"),
            "simulate",
            "--config",
            str(config_path),
            "--out",
            str(out),
            "--quiet",
            *flags,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _rounds_written(out) -> int:
    path = out / "metrics.jsonl"
    return len(path.read_text().splitlines()) if path.exists() else 0


def _kill_after(process, out, rounds: int) -> int:
    deadline = time.monotonic() + 120
    while _rounds_written(out) < rounds or not (out / "checkpoint.npz").exists():
        assert process.poll() is None, process.stderr.read()
        assert time.monotonic() < deadline, "the run did not reach its round"
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()
    return _rounds_written(out)


def one_line_error(result, code: ExitCode) -> str:
    """Return the error line a failed run ended with (the tiny task logs a partition warning before it); fail unless
    it ended with exit ``code``."""
    assert result.returncode == code, (result.returncode, code, result.stdout)
    assert "Traceback" not in result.stderr, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith(("cvfl: error: ", "cvfl-server: error: ")), result.stderr
    return line


def _metrics(out) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The metrics and the directory of :func:`_config`'s run, uninterrupted and in-process: made once, it is what
    every killed, resumed or contended run of that config must equal."""
    out = tmp_path_factory.mktemp("uninterrupted")
    config, _ = _config(out)
    return run_simulation(config, out / "run")[0], out / "run"


@pytest.mark.parametrize("kill_after", [2, 5])
def test_a_killed_simulation_resumes_to_the_uninterrupted_run(tmp_path, kill_after, uninterrupted):
    _, path = _config(tmp_path)
    uninterrupted, uninterrupted_out = uninterrupted
    out = tmp_path / "run"
    killed_at = _kill_after(_start(path, out), out, kill_after)
    assert killed_at < ROUNDS, "the run finished before it was killed"
    for name in ("metrics.jsonl", "rounds.jsonl"):
        with open(out / name, "a") as lines:
            lines.write('{"round": 99, "test_acc')  # a line cut by the crash
    refused = run_cli("simulate", "--config", str(path), "--out", str(out), "--quiet")
    assert "already holds a run" in one_line_error(refused, ExitCode.OUTPUT_DIR) and "--resume" in refused.stderr
    resumed = run_cli("simulate", "--config", str(path), "--out", str(out), "--quiet", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_metrics(_metrics(out), uninterrupted)
    assert (out / "rounds.jsonl").read_text() == (uninterrupted_out / "rounds.jsonl").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rounds"] == ROUNDS and 0 < summary["resumed_from_round"] < ROUNDS
    assert summary["final_test_accuracy"] == pytest.approx(uninterrupted[-1]["test_accuracy"], abs=1e-6)


def test_resume_refuses_another_configuration(tmp_path):
    config, path = _config(tmp_path)
    out = tmp_path / "run"
    _kill_after(_start(path, out), out, 1)
    (tmp_path / "other").mkdir()
    _, other = _config(tmp_path / "other", "cluster.max_members=3")
    result = run_cli("simulate", "--config", str(other), "--out", str(out), "--quiet", "--resume")
    assert "needs the run's own configuration" in one_line_error(result, ExitCode.CHECKPOINT)


def test_a_second_run_on_a_busy_out_is_refused_naming_the_holder(tmp_path, uninterrupted):
    _, path = _config(tmp_path)
    out = tmp_path / "run"
    first = _start(path, out)
    try:
        while _rounds_written(out) < 1:
            assert first.poll() is None, first.stderr.read()
            time.sleep(0.01)
        second = run_cli("simulate", "--config", str(path), "--out", str(out), "--quiet", "--force")
        assert f"in use by another cvfl run (pid {first.pid})" in one_line_error(second, ExitCode.OUTPUT_DIR)
        assert first.wait(timeout=120) == 0
    finally:
        if first.poll() is None:
            first.kill()
    assert_same_metrics(_metrics(out), uninterrupted[0])  # the first run's outputs are whole


@pytest.fixture
def tmpfs(tmp_path):
    """Mount small tmpfs file systems under tmp_path (root only); unmount them at the end."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mounts = []

    def mount(name: str, options: str):
        point = tmp_path / name
        point.mkdir()
        result = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], capture_output=True, text=True
        )
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
        mounts.append(point)
        return point

    yield mount
    for point in mounts:
        subprocess.run(["umount", str(point)], check=False)


def test_a_read_only_out_is_refused_before_the_run(tmp_path, tmpfs):
    _, path = _config(tmp_path)
    out = tmpfs("ro", "ro,size=64k")
    result = run_cli("simulate", "--config", str(path), "--out", str(out), "--quiet")
    assert "cannot write to the output directory" in one_line_error(result, ExitCode.OUTPUT_DIR)


def test_a_full_disk_is_one_line_and_keeps_the_last_checkpoint(tmp_path, tmpfs):
    config, path = _config(tmp_path)
    # room for the outputs of one round (a checkpoint is ~40 kB here), not for a second checkpoint beside it
    probe = tmp_path / "probe"
    run_simulation(blobs_config(*SLOW_ROUNDS, "training.local_epochs=1", rounds=1, seed=7, shift=True), probe)
    one_round = sum(f.stat().st_size for f in probe.iterdir())
    out = tmpfs("full", f"size={int(one_round * 1.5) // 4096 * 4096 + 4096}")
    result = run_cli("simulate", "--config", str(path), "--out", str(out), "--quiet")
    assert "the disk is full" in one_line_error(result, ExitCode.OUTPUT_DIR)
    done = _rounds_written(out)
    checkpoint = load_checkpoint(out)
    assert done >= 1 and checkpoint is not None  # it loads: whole,
    assert checkpoint.round_index in (done - 1, done)  # and of the last complete round


HOSTS = ("0-2", "3-5")
"""The 6 vehicles of the server-restart tests, as two ``cvfl-vehicle --vehicle-ids`` processes."""


def test_a_killed_server_resumes_to_the_uninterrupted_run(tmp_path):
    config = blobs_config(
        "world.mobility=continuous",
        "clustering.round=3",
        "clustering.fraction=1.0",
        vehicles=6,
        rounds=6,
        seed=11,
        shift=True,
    )
    uninterrupted, _ = run_simulation(config)
    server = CvflServer(config, tmp_path)
    try:
        # the fleet as two processes of three vehicles (--vehicle-ids): each vehicle its own identity and session,
        # the torch import and the data set once a process (decisions #191)
        for hosted in HOSTS:
            server.start_vehicle(vehicle_ids=hosted)
        while server.next("round")["metrics"]["round"] < 2:
            pass
        while not (server.out / "checkpoint.npz").exists():
            time.sleep(0.01)
        for process in [server.process, *server.vehicles]:  # the whole fleet goes down: a power cut
            process.send_signal(signal.SIGKILL)
            process.wait()
    finally:
        server.stop()
    # a new server on another port, new vehicle processes: they join the resumed run like any run
    with CvflServer(config, tmp_path, server_args=["--resume"]) as resumed:
        for hosted in HOSTS:
            resumed.start_vehicle(vehicle_ids=hosted)
        summary = resumed.next("done")["summary"]
        assert resumed.process.wait(timeout=60) == 0
        assert summary["resumed_from_round"] >= 2
        assert_same_metrics(resumed.metrics(), uninterrupted)


# Three different kill points drawn from rounds 2..6 of 8, a new draw each day (the date is the seed, so a
# failing draw can be rerun: KILL_POINTS_SEED=20261215 pytest ...).
_KILL_SEED = int(os.environ.get("KILL_POINTS_SEED", time.strftime("%Y%m%d")))
KILL_POINTS = sorted(random.Random(_KILL_SEED).sample(range(2, 7), 3))


@pytest.mark.parametrize("kill_after", KILL_POINTS)
def test_vehicles_ride_out_a_server_restart(tmp_path, kill_after):
    config = blobs_config(
        "world.mobility=continuous",
        "clustering.round=3",
        "clustering.fraction=1.0",
        vehicles=6,
        rounds=8,
        seed=13,
        shift=True,
    )
    uninterrupted, _ = run_simulation(config)
    first = CvflServer(config, tmp_path)
    vehicles = [first.start_vehicle(vehicle_ids=hosted) for hosted in HOSTS]  # each vehicle reconnects on its own
    try:
        while first.next("round")["metrics"]["round"] < kill_after:
            pass
        while not (first.out / "checkpoint.npz").exists():
            time.sleep(0.01)
        first.process.send_signal(signal.SIGKILL)
        first.process.wait()
        time.sleep(2)
        assert all(v.poll() is None for v in vehicles), "a vehicle gave up on its server"
        first.vehicles.clear()  # they belong to the next server now
    finally:
        first.stop()
    # the same address: the vehicles call it again
    with CvflServer(config, tmp_path, listen=first.address, server_args=["--resume"]) as resumed:
        resumed.vehicles.extend(vehicles)
        summary = resumed.next("done")["summary"]
        assert resumed.process.wait(timeout=60) == 0
        assert all(v.wait(timeout=60) == 0 for v in vehicles)
    assert summary["resumed_from_round"] >= kill_after
    assert_same_metrics(resumed.metrics(), uninterrupted)


@pytest.mark.waits  # a frozen server: the vehicles wait out the keepalive (20 s) and network.reconnect_s
def test_a_vehicle_gives_up_on_a_frozen_server_in_one_line(tmp_path):
    config = blobs_config("network.reconnect_s=3", vehicles=2, rounds=30, seed=2)  # its waiting lane's CPU: 3 processes
    server = CvflServer(config, tmp_path)
    try:
        vehicles = [server.start_vehicle(vehicle_id=k, log_name=f"v{k}.log") for k in range(config.run.vehicles)]
        server.next("round")
        server.process.send_signal(signal.SIGSTOP)
        codes = [v.wait(timeout=90) for v in vehicles]  # keepalive (20 s) + reconnect_s
        assert codes == [ExitCode.UNREACHABLE] * len(vehicles)
        last = (tmp_path / "v0.log").read_text().strip().splitlines()[-1]
        assert "did not come back within network.reconnect_s = 3 s" in last, last
    finally:
        server.process.send_signal(signal.SIGCONT)
        server.stop()


def test_a_second_server_on_the_same_out_is_refused_before_it_listens(tmp_path, tmpfs):
    config = blobs_config(vehicles=3, rounds=2, seed=1)
    with CvflServer(config, tmp_path) as first:  # listening, waiting for its vehicles: it holds --out
        second = run_cli(
            "--listen",
            "127.0.0.1:0",
            "--config",
            str(tmp_path / "config.toml"),
            "--out",
            str(first.out),
            "--force",
            "--insecure",
            module="cvfl.cli.server",
        )
        assert f"in use by another cvfl run (pid {first.process.pid})" in one_line_error(second, ExitCode.OUTPUT_DIR)
        assert "listening" not in second.stdout
    read_only = tmpfs("ro", "ro,size=64k")
    third = run_cli(
        "--listen",
        "127.0.0.1:0",
        "--config",
        str(tmp_path / "config.toml"),
        "--out",
        str(read_only),
        "--insecure",
        module="cvfl.cli.server",
    )
    assert (
        "cannot write to the output directory" in one_line_error(third, ExitCode.OUTPUT_DIR)
        and "listening" not in third.stdout
    )


def test_a_server_frozen_for_less_than_reconnect_s_finishes_its_run(tmp_path):
    config = blobs_config("network.reconnect_s=60", vehicles=4, rounds=4, seed=3)
    uninterrupted, _ = run_simulation(config)
    with CvflServer(config, tmp_path) as server:
        vehicles = [server.start_vehicle(vehicle_id=k) for k in range(config.run.vehicles)]
        assert server.next("round")["metrics"]["round"] == 1
        server.process.send_signal(signal.SIGSTOP)
        time.sleep(5)
        server.process.send_signal(signal.SIGCONT)
        server.next("done")
        assert server.process.wait(timeout=60) == 0 and all(v.wait(timeout=60) == 0 for v in vehicles)
        assert_same_metrics(server.metrics(), uninterrupted)
