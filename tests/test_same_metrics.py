"""scripts/same_metrics.py: the refactoring check (identical metrics but for timings)."""

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "same_metrics.py"


def _write(root: Path, rows: list[dict]) -> None:
    (root / "cvfl-seed1").mkdir(parents=True)
    (root / "cvfl-seed1" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _check(tmp_path, before, after):
    _write(tmp_path / "a", before)
    _write(tmp_path / "b", after)
    return subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "a"), str(tmp_path / "b")],
                          capture_output=True, text=True, timeout=60)


def test_runs_that_differ_only_in_timings_are_identical(tmp_path):
    result = _check(tmp_path, [{"round": 1, "train_loss": float("nan"), "wall_seconds": 1.0}],
                    [{"round": 1, "train_loss": float("nan"), "wall_seconds": 2.0}])
    assert result.returncode == 0 and "cvfl-seed1: identical" in result.stdout


def test_a_changed_metric_fails_and_is_named(tmp_path):
    result = _check(tmp_path, [{"round": 1, "n_lost": 0}, {"round": 2, "n_lost": 1}],
                    [{"round": 1, "n_lost": 0}, {"round": 2, "n_lost": 2}])
    assert result.returncode == 1 and "round 2: n_lost 1 against 2" in result.stdout
