"""Experiment tracking (docs/tracking.md): TensorBoard event files and an MLflow file store hold exactly the round
metrics of metrics.jsonl, read back with TensorBoard's and MLflow's own readers.

What "the round metrics" are is the page's definition, written here without cvfl's code: every field of a
round's line that is a number (a bool as 0/1), at step = its round; lists and strings are not metrics. TensorBoard
keeps a scalar as a 32-bit float, MLflow as a 64-bit one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from cvfl.core.config import load_config, read_toml
from cvfl.core.errors import ConfigError, ExitCode
from cvfl.launch import program_command
from cvfl.server.outputs import config_differences
from cvfl.simulation import run_simulation
from tests.conftest import (
    BLOBS_ENV,
    CLI_TIMEOUT_S,
    assert_same_metrics,
    blobs_args,
    blobs_config,
    one_line_error,
    run_cli,
)
from tests.test_experiments import BLOBS_CONFIG, write_experiment

REPOSITORY = Path(__file__).resolve().parents[1]
SMALL = ("--vehicles", "6", "--rounds", "3", "--set", "training.local_epochs=1", "--quiet")
ARTIFACTS = {"config.toml", "metrics.jsonl", "summary.json", "plot.png"}


@pytest.fixture(autouse=True)
def mlflow_env(monkeypatch):
    """MLflow 3 opens a file store only with MLFLOW_ALLOW_FILE_STORE; the in-process runs' settings end here."""
    for name, value in (
        ("MLFLOW_ALLOW_FILE_STORE", "true"),
        ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2"),
        ("MLFLOW_HTTP_REQUEST_TIMEOUT", "10"),
    ):
        monkeypatch.setenv(name, value)


def rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def expected(run_dir: Path, float32: bool = False) -> dict[str, list[tuple[int, float]]]:
    """Return every numeric field of metrics.jsonl as key → [(round, value)], rounds in order."""
    series: dict[str, list[tuple[int, float]]] = {}
    for row in rows(run_dir):
        for key, value in row.items():
            if key != "round" and isinstance(value, (int, float)):  # bool is an int
                series.setdefault(key, []).append((row["round"], float(np.float32(value)) if float32 else value))
    return series


def tensorboard_series(directory: Path) -> dict[str, list[tuple[int, float]]]:
    accumulator = EventAccumulator(str(directory), size_guidance={"scalars": 0})
    accumulator.Reload()
    scalars = {tag: accumulator.Scalars(tag) for tag in accumulator.Tags()["scalars"]}
    return {tag: [(e.step, e.value) for e in events] for tag, events in scalars.items() if events}


def mlflow_runs(store: Path, experiment: str = "cvfl") -> tuple[MlflowClient, list]:
    client = MlflowClient(tracking_uri=store.resolve().as_uri())
    found = client.get_experiment_by_name(experiment)
    assert found is not None, f"no MLflow experiment {experiment!r} in {store}"
    return client, client.search_runs([found.experiment_id])


def mlflow_series(client: MlflowClient, run_id: str) -> dict[str, list[tuple[int, float]]]:
    keys = client.get_run(run_id).data.metrics
    return {key: sorted((m.step, m.value) for m in client.get_metric_history(run_id, key)) for key in keys}


def assert_same_series(got: dict, want: dict) -> None:
    assert set(got) == set(want), set(got) ^ set(want)
    for key, points in want.items():
        assert [s for s, _ in got[key]] == [s for s, _ in points], key  # every round once, at step = round
        for (_, a), (_, b) in zip(got[key], points):
            assert a == b or (math.isnan(a) and math.isnan(b)), (key, got[key], points)


def params_of(run_dir: Path) -> dict[str, str]:
    """The documented params: config.toml flattened, strings as they are, other values as JSON; no tracking keys."""
    tree = read_toml(run_dir / "config.toml", "config")
    return {
        f"{section}.{key}": value if isinstance(value, str) else json.dumps(value)
        for section, table in tree.items()
        if section != "tracking"
        for key, value in table.items()
    }


def assert_tracked(run_dir: Path, tensorboard: Path, store: Path, experiment: str = "cvfl") -> None:
    """Fail unless TensorBoard's DIR/<run dir's name> and the store's one run hold exactly metrics.jsonl."""
    assert_same_series(tensorboard_series(tensorboard / run_dir.name), expected(run_dir, float32=True))
    client, runs = mlflow_runs(store, experiment)
    assert [r.info.run_name for r in runs] == [run_dir.name]
    run = runs[0]
    assert_same_series(mlflow_series(client, run.info.run_id), expected(run_dir))
    assert run.data.params == params_of(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    config = read_toml(run_dir / "config.toml", "config")
    assert run.data.tags["status"] == summary["status"] == "complete" and run.info.status == "FINISHED"
    assert run.data.tags["algorithm"] == summary["algorithm"] and run.data.tags["seed"] == str(config["run"]["seed"])
    assert {a.path for a in client.list_artifacts(run.info.run_id)} == ARTIFACTS
    copy = Path(client.download_artifacts(run.info.run_id, "metrics.jsonl", str(run_dir.parent / "download")))
    assert copy.read_bytes() == (run_dir / "metrics.jsonl").read_bytes()


# --------------------------------------------------------------------------- #
# The three programs that run a run, and a sweep
# --------------------------------------------------------------------------- #


@pytest.mark.slow
def test_simulate_writes_every_round_to_tensorboard_and_mlflow(tmp_path):
    run_dir, tensorboard, store = tmp_path / "run", tmp_path / "tb", tmp_path / "mlruns"
    sinks = (f"tracking.tensorboard={tensorboard}", f"tracking.mlflow={store}")
    result = run_cli("simulate", *SMALL, *blobs_args(*sinks), "--out", str(run_dir), env=BLOBS_ENV, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert len(rows(run_dir)) == 3
    assert_tracked(run_dir, tensorboard, store)


@pytest.mark.slow
def test_a_tracked_run_sends_mlflow_no_usage_telemetry_and_leaves_no_installation_id(tmp_path):
    # MLflow 3 phones its makers from a thread and keeps an id in ~/.config/mlflow unless told not to; it also stays
    # quiet under CI or pytest, so the run gets an environment of a user's shell, without those markers
    home, store = tmp_path / "home", tmp_path / "mlruns"
    home.mkdir()
    env = {"PATH": os.environ["PATH"], "HOME": str(home), "PYTHONPATH": BLOBS_ENV["PYTHONPATH"], "LANG": "C.UTF-8"}
    result = run_cli(
        "simulate",
        *SMALL,
        *blobs_args(f"tracking.mlflow={store}"),
        "--out",
        str(tmp_path / "run"),
        env=env,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    assert mlflow_runs(store)[1], "the run was not tracked"
    assert not (home / ".config" / "mlflow").exists(), "MLflow's telemetry was on: it wrote its installation id"


@pytest.mark.slow
def test_launch_writes_every_round_to_tensorboard_and_mlflow_and_computes_what_simulate_does(tmp_path):
    run_dir, tensorboard, store = tmp_path / "run", tmp_path / "tb", tmp_path / "mlruns"
    sinks = (f"tracking.tensorboard={tensorboard}", f"tracking.mlflow=file:{store}")
    args = ("--vehicles", "6", "--rounds", "2", "--seed", "2", "--per-process", "3", "--quiet")
    result = run_cli("launch", *args, *blobs_args(*sinks), "--out", str(run_dir), env=BLOBS_ENV, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert_tracked(run_dir, tensorboard, store)
    simulated, _ = run_simulation(blobs_config(vehicles=6, rounds=2, seed=2))  # no tracking: the same numbers
    assert_same_metrics(rows(run_dir), simulated)


@pytest.mark.slow
def test_experiment_run_logs_one_mlflow_run_per_configuration_and_seed_and_a_rerun_keeps_them(tmp_path):
    path = write_experiment(
        tmp_path,
        "tiny",
        f"""
        [experiment]
        reproduces = "nothing (a test)"
        title = "tiny"
        algorithms = ["cvfl"]
        {BLOBS_CONFIG}
        [[variant]]
        name = "four-rbs"
        [[variant]]
        name = "two-rbs"
        config.radio.resource_blocks = 2
        """,
    )
    out, tensorboard, store = tmp_path / "out", tmp_path / "tb", tmp_path / "mlruns"
    sinks = ("--set", f"tracking.mlflow={store}", "--set", f"tracking.tensorboard={tensorboard}")
    command = ("experiment", "run", str(path), "--seeds", "2", "--out", str(out), "-q", *sinks)
    result = run_cli(*command, env=BLOBS_ENV, cwd=REPOSITORY)
    assert result.returncode == 0, result.stderr
    client, runs = mlflow_runs(store, "tiny")  # the MLflow experiment is the experiment's name
    labels = {f"tiny/{variant}/cvfl/seed{seed}" for variant in ("four-rbs", "two-rbs") for seed in (1, 2)}
    assert sorted(r.info.run_name for r in runs) == sorted(labels)
    for run in runs:
        run_dir = out / run.info.run_name  # OUT/<experiment>/<variant>/<algorithm>/seed<S>
        assert run.data.params == params_of(run_dir)
        assert run.data.params["run.seed"] == run.data.tags["seed"] == run_dir.name.removeprefix("seed")
        assert run.data.params["radio.resource_blocks"] == ("2" if "two-rbs" in run_dir.parts else "4")
        assert_same_series(mlflow_series(client, run.info.run_id), expected(run_dir))
        assert_same_series(tensorboard_series(tensorboard / run.info.run_name), expected(run_dir, float32=True))
    # where the metrics also go is no part of a run: a rerun to another store finds every run done
    again = run_cli(*command[:-4], "--set", f"tracking.mlflow={tmp_path / 'other'}", env=BLOBS_ENV, cwd=REPOSITORY)
    assert again.returncode == 0 and "4 already done" in again.stdout, again.stdout + again.stderr
    assert len(mlflow_runs(store, "tiny")[1]) == 4


def test_experiment_run_takes_tracking_keys_only():
    line = one_line_error(run_cli("experiment", "run", "x", "--out", "o", "--set", "radio.resource_blocks=2"))
    assert "tracking.* keys only" in line and "radio.resource_blocks" in line


# --------------------------------------------------------------------------- #
# A store that cannot be written never costs the run its outputs
# --------------------------------------------------------------------------- #


@pytest.fixture
def finished(tmp_path) -> Path:
    """A finished run's directory (3 rounds, no tracking)."""
    run_simulation(blobs_config(vehicles=6, rounds=3), tmp_path / "run")
    return tmp_path / "run"


def snapshot(run_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}


BLOCK = "import sys; sys.modules['{0}'] = None; from cvfl.cli.main import main; main()"  # as if not installed


@pytest.mark.slow
@pytest.mark.parametrize(
    ("key", "value", "code", "said"),
    [
        ("tracking.tensorboard", "a-file", ExitCode.OUTPUT_DIR, "is a file, not a directory"),
        ("tracking.mlflow", "a-file", ExitCode.OUTPUT_DIR, "is a file, not a directory"),
        ("tracking.tensorboard", "a-file/below", ExitCode.OUTPUT_DIR, "cannot write to"),
        ("tracking.mlflow", "http://127.0.0.1:9", ExitCode.UNREACHABLE, "the MLflow store cannot be used"),
        ("tracking.mlflow", "http://me:secret@127.0.0.1:9", ExitCode.CONFIG, "MLFLOW_TRACKING_PASSWORD"),
        ("tracking.tensorboard", "tb", ExitCode.CONFIG, "pip install 'cvfl[tracking]'"),  # tensorboard missing
        ("tracking.mlflow", "mlruns", ExitCode.CONFIG, "pip install 'cvfl[tracking]'"),  # mlflow missing
    ],
)
def test_a_store_that_cannot_be_written_refuses_the_run_in_one_line_and_loses_nothing(finished, key, value, code, said):
    (finished.parent / "a-file").write_text("not a directory\n")
    before = snapshot(finished)
    missing = {"tb": "tensorboard", "mlruns": "mlflow"}.get(value)  # its package as if it were not installed
    args = ("simulate", "--out", str(finished), "--resume", "--quiet", "--set", f"{key}={value}")
    program = [sys.executable, "-c", BLOCK.format(missing)] if missing else program_command("cvfl.cli.main")
    result = subprocess.run(
        [*program, *args], capture_output=True, text=True, timeout=CLI_TIMEOUT_S, env=BLOBS_ENV, cwd=finished.parent
    )
    line = one_line_error(result, code)
    assert said in line and key in line and "secret" not in line, line
    assert snapshot(finished) == before  # refused before the run started: its outputs as they were


@pytest.mark.slow
def test_a_store_that_fails_mid_run_is_warned_about_once_and_the_run_goes_on(tmp_path, caplog):
    run_dir, tensorboard, store = tmp_path / "run", tmp_path / "tb", tmp_path / "mlruns"
    config = blobs_config(f"tracking.tensorboard={tensorboard}", f"tracking.mlflow={store}", vehicles=6, rounds=3)

    def lose_the_store(metrics: dict) -> None:
        if metrics["round"] == 1:
            store.rename(tmp_path / "elsewhere")  # at once, under the writer: MLflow's store is gone from now on

    with caplog.at_level(logging.WARNING, logger="cvfl.tracking"):
        _, summary = run_simulation(config, run_dir, lose_the_store)
    warnings = [r.getMessage() for r in caplog.records if r.name == "cvfl.tracking"]
    assert len(warnings) == 1 and "MLflow" in warnings[0] and "no longer written" in warnings[0], warnings
    assert summary["status"] == "complete" and len(rows(run_dir)) == 3  # the run's own outputs are whole
    assert_same_series(tensorboard_series(tensorboard / "run"), expected(run_dir, float32=True))
    # --resume of the finished run (a new process) writes what the store missed: here, a new store, all of it
    result = run_cli("simulate", "--out", str(run_dir), "--resume", "--quiet", env=BLOBS_ENV, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    client, runs = mlflow_runs(store)
    assert len(runs) == 1
    assert_same_series(mlflow_series(client, runs[0].info.run_id), expected(run_dir))


def test_a_resumed_run_continues_its_mlflow_run_and_may_add_a_store(tmp_path):
    run_dir, tensorboard, store = tmp_path / "run", tmp_path / "tb", tmp_path / "mlruns"
    first = blobs_config(f"tracking.mlflow={store}", vehicles=6, rounds=3)

    def stop_after_round_2(metrics: dict) -> None:
        if metrics["round"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_simulation(first, run_dir, stop_after_round_2)
    client, runs = mlflow_runs(store)
    assert [(r.info.status, r.data.tags["status"]) for r in runs] == [("KILLED", "stopped")]
    assert [s for s, _ in mlflow_series(client, runs[0].info.run_id)["test_accuracy"]] == [1, 2]

    both = load_config(run_dir / "config.toml", [f"tracking.tensorboard={tensorboard}"])
    assert config_differences(load_config(run_dir / "config.toml"), both, run_dir) == []  # a sink is no difference
    run_simulation(both, run_dir, mode="resume")
    assert len(rows(run_dir)) == 3
    client, again = mlflow_runs(store)
    assert [r.info.run_id for r in again] == [runs[0].info.run_id]  # the same MLflow run went on
    assert again[0].info.status == "FINISHED" and again[0].data.tags["status"] == "complete"
    assert_same_series(mlflow_series(client, runs[0].info.run_id), expected(run_dir))  # round 1 and 2 once
    # the store added on --resume holds the rounds before it too
    assert_same_series(tensorboard_series(tensorboard / "run"), expected(run_dir, float32=True))


def test_a_run_name_and_a_password_in_the_uri_are_refused_in_one_line():
    with pytest.raises(ConfigError, match="relative name without"):
        load_config(None, ["tracking.run_name=../elsewhere"])
    with pytest.raises(ConfigError, match="MLFLOW_TRACKING_PASSWORD") as error:
        load_config(None, ["tracking.mlflow=https://me:secret@mlflow.example:5000"])
    assert "secret" not in str(error.value)


def test_tensorboard_names_each_run_by_its_directory_and_a_forced_run_replaces_its_own(tmp_path):
    tensorboard = tmp_path / "tb"
    sink = f"tracking.tensorboard={tensorboard}"
    first, second = tmp_path / "a" / "run", tmp_path / "b" / "run"
    run_simulation(blobs_config(sink, vehicles=6, rounds=2, seed=1), first)
    run_simulation(blobs_config(sink, vehicles=6, rounds=2, seed=2), second)  # the same name: the next free one
    assert sorted(p.name for p in tensorboard.iterdir()) == ["run", "run-2"]
    assert_same_series(tensorboard_series(tensorboard / "run"), expected(first, float32=True))
    assert_same_series(tensorboard_series(tensorboard / "run-2"), expected(second, float32=True))
    # --force starts the first run over, with other numbers: its directory holds the new run's rounds only
    run_simulation(blobs_config(sink, vehicles=6, rounds=3, seed=3), first, mode="force")
    assert sorted(p.name for p in tensorboard.iterdir()) == ["run", "run-2"]
    assert_same_series(tensorboard_series(tensorboard / "run"), expected(first, float32=True))


def test_a_tracking_json_pointing_outside_the_store_is_not_followed(tmp_path):
    """tracking.json is read back from disk: a directory it names outside tracking.tensorboard is not written."""
    tensorboard, run_dir, elsewhere = tmp_path / "tb", tmp_path / "run", tmp_path / "elsewhere"
    config = blobs_config(f"tracking.tensorboard={tensorboard}", vehicles=6, rounds=2)
    run_simulation(config, run_dir)
    state = json.loads((run_dir / "tracking.json").read_text())
    state["tensorboard"]["dir"] = str(elsewhere)
    (run_dir / "tracking.json").write_text(json.dumps(state))
    run_simulation(config, run_dir, mode="resume")
    assert not elsewhere.exists()
    assert_same_series(tensorboard_series(tensorboard / "run-2"), expected(run_dir, float32=True))
