"""A run's --out as a new user meets it (issue 23): `--resume` alone, a default that never collides, refusals
before the start-up, and a refused run that changes nothing.

Real programs in fresh interpreters on the tiny task of tests/blobs.py; the run to resume is made in-process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cvfl.core.config import dump_config, load_config
from cvfl.core.errors import ExitCode
from cvfl.server.outputs import RunOutputs
from cvfl.simulation import run_simulation
from tests.conftest import assert_same_metrics, blobs_config, one_line_error, run_cli

ROOT = Path(__file__).resolve().parents[1]
ENV = os.environ | {"PYTHONPATH": str(ROOT)}  # tests.blobs from any working directory
CONFIG = dict(rounds=2, vehicles=4, seed=3)


class Stop(Exception):
    """Raised after a round: what a killed run leaves (its checkpoint, its rounds so far, no summary)."""


def stopped_run(out: Path, after_round: int = 1) -> list[dict]:
    """Leave in ``out`` a run of :data:`CONFIG` stopped after ``after_round``; return the uninterrupted run's rounds."""
    config = blobs_config(**CONFIG)

    def stop(metrics: dict) -> None:
        if metrics["round"] == after_round:
            raise Stop

    with pytest.raises(Stop):
        run_simulation(config, out, stop)
    assert not (out / "summary.json").exists()
    return run_simulation(config)[0]


def _metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _snapshot(directory: Path) -> dict[str, tuple[int, bytes]]:
    """Return every file under ``directory`` but its lock: (inode, bytes), by relative path."""
    return {
        str(p.relative_to(directory)): (p.stat().st_ino, p.read_bytes())
        for p in sorted(directory.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


# --- 1. --resume alone continues with the run's own config.toml -------------------------------------------


@pytest.mark.slow  # programs in fresh interpreters
def test_resume_alone_continues_with_the_runs_own_config(tmp_path):
    out = tmp_path / "run"
    uninterrupted = stopped_run(out)
    result = run_cli("simulate", "--out", str(out), "--resume", "--quiet", env=ENV)
    assert result.returncode == 0, result.stderr
    assert_same_metrics(_metrics(out), uninterrupted)
    assert json.loads((out / "summary.json").read_text())["resumed_from_round"] == 1


@pytest.mark.slow
def test_launch_resume_alone_continues_with_the_runs_own_config(tmp_path):
    out = tmp_path / "run"
    uninterrupted = stopped_run(out)
    # its four vehicles in one process (--per-process): what is tested is the launcher's own config, not the hosting
    result = run_cli(
        "launch", "--out", str(out), "--resume", "--insecure", "--quiet", "--per-process", "4", env=ENV, timeout_s=300
    )
    assert result.returncode == 0, result.stderr
    assert_same_metrics(_metrics(out), uninterrupted)


@pytest.mark.slow
def test_server_resume_alone_takes_the_runs_own_config(tmp_path):
    out = tmp_path / "run"
    stopped_run(out)
    server = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from cvfl.cli.server import main; main()",
            "--listen",
            "127.0.0.1:0",
            "--out",
            str(out),
            "--resume",
            "--insecure",
            "--events",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    try:
        first = server.stdout.readline()
        assert first and json.loads(first)["event"] == "listening", server.stderr.read()
    finally:
        server.kill()
        server.wait()


@pytest.mark.slow
@pytest.mark.parametrize("program", [["simulate"], ["launch", "--insecure"], ["server"]])
def test_resume_with_other_options_names_the_keys_and_the_command(tmp_path, program):
    out = tmp_path / "run"
    stopped_run(out)
    before = _snapshot(out)
    args = ["--out", str(out), "--resume", "--rounds", "20", "--set", "radio.resource_blocks=7"]
    if program == ["server"]:
        result = run_cli("--listen", "127.0.0.1:0", "--insecure", *args, module="cvfl.cli.server", env=ENV)
        command = "cvfl-server"
    else:
        result = run_cli(*program, *args, "--quiet", env=ENV)
        command = f"cvfl {program[0]}"
    line = one_line_error(result, ExitCode.CHECKPOINT)  # a resume refused: not with these options
    stored = load_config(out / "config.toml")
    assert "needs the run's own configuration" in line
    assert f"run.rounds: 2 in {out / 'config.toml'}, 20 given" in line
    assert f"radio.resource_blocks: {stored.radio.resource_blocks} in {out / 'config.toml'}, 7 given" in line
    assert f"`{command} --out {out} --resume` with no other options" in line
    assert _snapshot(out) == before


@pytest.mark.slow
def test_resume_with_the_same_values_given_is_accepted(tmp_path):
    out = tmp_path / "run"
    uninterrupted = stopped_run(out)
    result = run_cli("simulate", "--out", str(out), "--resume", "--rounds", "2", "--seed", "3", "--quiet", env=ENV)
    assert result.returncode == 0, result.stderr
    assert_same_metrics(_metrics(out), uninterrupted)


# --- 2. the default --out: a new directory each run, runs/latest links to it -------------------------------


def test_a_new_run_directory_never_collides(tmp_path):
    from cvfl.core.paths import new_run_directory

    first = new_run_directory(tmp_path, "simulate", "20261221-181500")
    second = new_run_directory(tmp_path, "simulate", "20261221-181500")
    third = new_run_directory(tmp_path, "simulate", "20261221-181500")
    assert [first.name, second.name, third.name] == [
        "simulate-20261221-181500",
        "simulate-20261221-181500-2",
        "simulate-20261221-181500-3",
    ]
    assert all(p.is_dir() for p in (first, second, third))


def test_latest_is_a_symlink_replaced_in_place(tmp_path):
    from cvfl.core.paths import link_latest, new_run_directory

    first = new_run_directory(tmp_path, "simulate", "20261221-181500")
    second = new_run_directory(tmp_path, "launch", "20261221-181501")
    assert link_latest(tmp_path, first) is None and (tmp_path / "latest").resolve() == first.resolve()
    assert link_latest(tmp_path, second) is None and (tmp_path / "latest").resolve() == second.resolve()
    assert os.readlink(tmp_path / "latest") == second.name  # relative: runs/ may move
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["latest", first.name, second.name])  # no temporary


def test_latest_as_a_real_directory_of_an_older_cvfl_is_left_alone(tmp_path):
    from cvfl.core.paths import link_latest, new_run_directory

    (tmp_path / "latest").mkdir()
    (tmp_path / "latest" / "metrics.jsonl").write_text("{}\n")
    run = new_run_directory(tmp_path, "simulate", "20261221-181500")
    note = link_latest(tmp_path, run)
    assert note is not None and "left as it is" in note and "\n" not in note
    assert (tmp_path / "latest" / "metrics.jsonl").read_text() == "{}\n"


@pytest.mark.slow
def test_two_runs_without_out_both_run_and_resume_alone_takes_latest(tmp_path):
    config = tmp_path / "tiny.toml"
    dump_config(blobs_config(**CONFIG), config)
    results = [run_cli("simulate", "--config", str(config), "--quiet", cwd=tmp_path, env=ENV) for _ in range(2)]
    assert all(r.returncode == 0 for r in results), results[-1].stderr
    runs = sorted(p for p in (tmp_path / "runs").iterdir() if p.name.startswith("simulate-"))
    assert len(runs) == 2
    assert (tmp_path / "runs" / "latest").is_symlink() and (tmp_path / "runs" / "latest").resolve() == runs[-1]
    for result, run in zip(results, runs):
        assert f"runs/{run.name}" in result.stderr  # printed at start
    resumed = run_cli("simulate", "--resume", "--quiet", cwd=tmp_path, env=ENV)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((runs[-1] / "summary.json").read_text())["resumed_from_round"] == CONFIG["rounds"]


@pytest.mark.slow
def test_resume_without_out_and_without_latest_is_one_line(tmp_path):
    line = one_line_error(run_cli("simulate", "--resume", "--quiet", cwd=tmp_path, env=ENV))
    assert "runs/latest" in line and "--out" in line


# --- 3. refusals that need no work come before the start-up ------------------------------------------------

NO_TORCH = """
import sys
sys.argv = {argv!r}
from {module} import main
try:
    main()
except SystemExit as exc:
    code = exc.code
else:
    code = 0
assert 'torch' not in sys.modules, 'torch was imported before the refusal'
sys.exit(code)
"""


def _without_torch(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    program = "cvfl-server" if module == "cvfl.cli.server" else "cvfl"
    return subprocess.run(
        [sys.executable, "-c", NO_TORCH.format(argv=[program, *args], module=module)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=cwd,
        env=ENV,
    )


def _holding_a_run(directory: Path) -> Path:
    directory.mkdir()
    for name in ("metrics.jsonl", "summary.json"):
        (directory / name).write_text("{}\n")
    return directory


@pytest.mark.slow
@pytest.mark.parametrize("command", [["simulate"], ["launch"], ["server"]])
@pytest.mark.parametrize("case", ["holds a run", "nothing to resume", "no data set"])
def test_refusals_come_before_torch_is_imported(tmp_path, command, case):
    module, args = (
        ("cvfl.cli.server", ["--listen", "127.0.0.1:0", "--insecure"])
        if command == ["server"]
        else ("cvfl.cli.main", [*command, "--quiet"])
    )
    if case == "holds a run":
        args += ["--out", str(_holding_a_run(tmp_path / "run"))]
        expected, code = "already holds a run", ExitCode.OUTPUT_DIR
    elif case == "nothing to resume":
        args += ["--out", str(tmp_path / "empty"), "--resume"]
        expected, code = "nothing to resume", ExitCode.CHECKPOINT
    else:
        (tmp_path / "data").mkdir()
        args += ["--out", str(tmp_path / "fresh"), "--dataset", "mnist", "--data-dir", str(tmp_path / "data")]
        expected, code = "mnist", ExitCode.DATA
    result = _without_torch(module, *args, cwd=tmp_path)
    assert "torch was imported" not in result.stderr, result.stderr
    line = one_line_error(result, code)
    assert expected in line, line
    assert not (tmp_path / "fresh").exists() and not (tmp_path / "empty").exists()  # nothing created
    assert not (tmp_path / "runs").exists()


def test_the_checkpoint_outputs_name_is_the_checkpoints():
    from cvfl.server import checkpoint, outputs

    assert outputs.CHECKPOINT == checkpoint.CHECKPOINT  # named twice so that checking a directory needs no torch


# --- 4. a run refused on a busy --out changes nothing ------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags",
    [
        ["simulate", "--force"],
        ["simulate", "--resume"],
        ["simulate"],
        ["launch", "--force"],
        ["launch", "--resume"],
        ["launch"],
    ],
)
def test_a_run_refused_on_a_busy_out_changes_nothing(tmp_path, flags):
    out = tmp_path / "run"
    stopped_run(out)
    (out / "tls").mkdir()
    (out / "tls" / "server.crt").write_text("the live run's certificate\n")
    (out / "logs").mkdir()
    (out / "logs" / "server.log").write_text("the live run's log\n")
    with RunOutputs(out, "resume", None):  # held, as a live run holds it
        before = _snapshot(out)
        result = run_cli(*flags, "--out", str(out), "--quiet", env=ENV)
        assert "in use by another cvfl run" in one_line_error(result, ExitCode.OUTPUT_DIR)
        assert _snapshot(out) == before
