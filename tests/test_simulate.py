"""End-to-end: ``cvfl simulate`` in-process, its outputs, determinism and bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cvfl.common.config import load_config
from cvfl.common.datasets import DEBIAN_FASHION_MNIST_DIR
from cvfl.simulation import run_simulation, strip_timing

needs_fmnist = pytest.mark.skipif(
    not DEBIAN_FASHION_MNIST_DIR.is_dir(), reason="needs Debian's dataset-fashion-mnist (apt-get install dataset-fashion-mnist)"
)

REQUIRED = {
    "round", "algorithm", "n_model_versions", "n_cluster_heads", "n_members", "n_participants", "n_lost",
    "rb_used", "matching_objective", "test_accuracy", "local_accuracy_mean", "local_accuracy_std",
    "train_loss", "schedule_seconds", "matching_seconds", "wall_seconds",
}


def _small(**options):
    overrides = options.pop("set", [])
    return load_config(None, overrides, rounds=options.pop("rounds", 3), vehicles=options.pop("vehicles", 12), **options)


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


@needs_fmnist
def test_outputs_and_fields(tmp_path):
    history, summary = run_simulation(_small(seed=3), tmp_path)
    lines = _lines(tmp_path / "metrics.jsonl")
    assert len(lines) == 3 and REQUIRED <= set(lines[0])
    assert lines == json.loads(json.dumps(history))
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["final_test_accuracy"] == lines[-1]["test_accuracy"]
    assert saved["best_test_accuracy"] == max(m["test_accuracy"] for m in lines)
    assert saved["mean_n_participants"] == pytest.approx(np.mean([m["n_participants"] for m in lines]))
    assert load_config(tmp_path / "config.toml") == _small(seed=3)
    for m in lines:
        # every participant is a head or a member delivered through its head
        assert m["n_participants"] + m["n_lost"] <= m["n_cluster_heads"] + m["n_members"]
        assert m["n_members"] <= 2 * m["n_cluster_heads"]  # N_max = 2
        assert m["rb_used"] <= 4 and m["n_cluster_heads"] <= 4  # exclusive RBs


@needs_fmnist
def test_same_seed_gives_identical_metrics_apart_from_timing(tmp_path):
    run_simulation(_small(seed=5, shift=True, set=["clustering.round=2"]), tmp_path / "a")
    run_simulation(_small(seed=5, shift=True, set=["clustering.round=2"]), tmp_path / "b")
    a, b = _lines(tmp_path / "a" / "metrics.jsonl"), _lines(tmp_path / "b" / "metrics.jsonl")
    assert [strip_timing(m) for m in a] == [strip_timing(m) for m in b]
    run_simulation(_small(seed=6, shift=True, set=["clustering.round=2"]), tmp_path / "c")
    c = _lines(tmp_path / "c" / "metrics.jsonl")
    assert [strip_timing(m) for m in a] != [strip_timing(m) for m in c]


@needs_fmnist
def test_shift_run_crosses_t_c_and_ends_with_two_versions(tmp_path):
    history, _ = run_simulation(_small(seed=1, shift=True, rounds=4, set=["clustering.round=2", "clustering.fraction=1.0"]))
    versions = [m["n_model_versions"] for m in history]
    assert versions[0] == 1 and versions[-1] == 2
    assert [m["clustering_round"] for m in history] == [False, True, False, False]
    # the Step 5 round collects raw updates straight from vehicles, no heads
    assert history[1]["n_cluster_heads"] == 0 and history[1]["n_participants"] >= 2


@needs_fmnist
def test_vanilla_uploads_directly(tmp_path):
    history, _ = run_simulation(_small(seed=2, algorithm="vanilla"))
    for m in history:
        assert m["n_cluster_heads"] == 0 and m["n_members"] == 0
        assert 1 <= m["n_participants"] <= 4


@needs_fmnist
def test_late_training_makes_members_miss_their_deadline(tmp_path):
    # Training 30× slower than each vehicle's estimate: members arrive after their head stopped collecting.
    history, _ = run_simulation(_small(seed=4, set=["training.time_jitter=30.0", "training.batch_seconds=0.05"]))
    assert sum(m["n_lost"] for m in history) > 0
    for m in history:
        assert m["n_participants"] + m["n_lost"] == m["n_cluster_heads"] + m["n_members"]


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "cvfl.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenario", "moon"], "run.scenario = 'moon' is not one of: freeway, parking-lot"),
        (["--data-dir", "/nonexistent/data"], "data directory '/nonexistent/data' does not exist"),
        (["--set", "radio.nope=3"], "unknown key 'radio.nope'"),
        (["--set", "radio.resource_blocks=four"], "radio.resource_blocks expects an integer, got 'four'"),
        (["--rounds", "many"], "Invalid value for '--rounds'"),
        (["--config", "bad.toml"], "is not valid TOML"),
    ],
)
def test_bad_input_exits_non_zero_with_one_clear_line(tmp_path, args, message):
    (tmp_path / "bad.toml").write_text("[run\nrounds=")
    result = _cli("simulate", *args, "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("cvfl: error:") and message in lines[0]
    assert "Traceback" not in result.stderr + result.stdout


def test_missing_dataset_in_data_dir_is_one_clear_line(tmp_path):
    result = _cli("simulate", "--dataset", "mnist", "--data-dir", str(tmp_path), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cvfl: error:" in lines[0] and "mnist" in lines[0], result.stderr
