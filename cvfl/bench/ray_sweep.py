"""Ray against worker processes as the backend of ``cvfl experiment run``: same outputs, what Ray costs.

    python -m cvfl.bench.ray_sweep fig5-freeway --seeds 2 --jobs 2 --out /tmp/ray-bench

The same runs execute twice in one invocation, back to back: over ``--jobs``
worker processes into ``OUT/processes``, then as Ray tasks on a local Ray of
``--jobs`` CPUs, started and stopped by the sweep, into ``OUT/ray``. Both trees
start empty. It prints both wall times, their ratio (Ray's overhead per run,
since both keep ``--jobs`` runs going at a time) and whether every output is the
same in every field but the wall-clock timings (:func:`output_differences`).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cvfl.server.engine import TIMING_FIELDS

SUMMARY_TIMING_FIELDS = ("wall_seconds", "round_wall_seconds")
"""A summary's wall-clock fields; a metrics row's are :data:`cvfl.server.engine.TIMING_FIELDS`."""

_SKIPPED_FILES = {".lock", "runs-log.jsonl", "error.txt"}  # a pid, timings, and tracebacks naming a directory


def _is_timing(key: str) -> bool:
    # a matching-bench row times its solvers in milliseconds; speedup is their ratio
    return key in TIMING_FIELDS or key in SUMMARY_TIMING_FIELDS or key.endswith("_ms") or key == "speedup"


def _same(a: Any, b: Any) -> bool:
    """Return whether two JSON values are equal, NaN equal to NaN, timing fields of dicts left out."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = {k for k in set(a) | set(b) if not _is_timing(k)}
        return all(k in a and k in b and _same(a[k], b[k]) for k in keys)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _file_difference(a: Path, b: Path) -> str | None:
    """Return how two output files differ outside their timing fields, or None if they do not."""
    if a.name == "metrics.jsonl":
        rows_a, rows_b = ([json.loads(line) for line in p.read_text().splitlines()] for p in (a, b))
        if len(rows_a) != len(rows_b):
            return f"{len(rows_a)} rounds against {len(rows_b)}"
        for row_a, row_b in zip(rows_a, rows_b):
            if not _same(row_a, row_b):
                keys = sorted(k for k in set(row_a) | set(row_b) if not _is_timing(k) and not _same(row_a.get(k), row_b.get(k)))
                return f"round {row_a.get('round')}: {', '.join(keys)} differ"
        return None
    if a.suffix == ".json":
        return None if _same(json.loads(a.read_text()), json.loads(b.read_text())) else "differs"
    if a.suffix == ".npz":
        with np.load(a) as arrays_a, np.load(b) as arrays_b:
            if sorted(arrays_a.files) != sorted(arrays_b.files):
                return "holds other arrays"
            differing = [k for k in arrays_a.files if not np.array_equal(arrays_a[k], arrays_b[k], equal_nan=arrays_a[k].dtype.kind in "fc")]
        return f"arrays {', '.join(differing)} differ" if differing else None
    return None if a.read_bytes() == b.read_bytes() else "differs"


def output_differences(a: str | Path, b: str | Path) -> list[str]:
    """Return every difference between two ``cvfl experiment run`` output trees outside wall-clock timings.

    Compared: which files exist (a lock, the invocation log and ``error.txt`` left
    out), ``metrics.jsonl`` row by row and ``*.json`` value by value without their
    timing fields, ``*.npz`` array by array, anything else byte for byte. Empty
    when the trees are the same.
    """
    a, b = Path(a), Path(b)

    def files(root: Path) -> set[str]:
        return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.name not in _SKIPPED_FILES}

    in_a, in_b = files(a), files(b)
    problems = [f"{name}: only in {a}" for name in sorted(in_a - in_b)]
    problems += [f"{name}: only in {b}" for name in sorted(in_b - in_a)]
    for name in sorted(in_a & in_b):
        problem = _file_difference(a / name, b / name)
        if problem is not None:
            problems.append(f"{name}: {problem}")
    return problems


def run_ray_sweep_bench(
    names: Sequence[str], seeds: int, jobs: int, out: str | Path, rounds: int | None = None,
    experiments_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Return the wall times of the same runs over ``jobs`` processes and on a local Ray of ``jobs`` CPUs, and their ratio."""
    from cvfl.experiments import expand, resolve_experiments, run_experiments, write_manifests
    from cvfl.experiments.ray_backend import ray_backend

    experiments = resolve_experiments(list(names), experiments_dir)
    backends = {"processes": None, "ray": ray_backend(num_cpus=jobs)}
    result: dict[str, Any] = {}
    for label, backend in backends.items():
        root = Path(out) / label
        if root.exists():
            shutil.rmtree(root)  # every run executes, none is resumed
        expansion = expand(experiments, list(range(1, seeds + 1)), root, rounds=rounds)
        write_manifests(experiments, expansion, root)
        report = run_experiments(expansion.runs, jobs=jobs, backend=backend)
        result |= {
            f"{label}_runs": len(report.ran),
            f"{label}_failed": len(report.failed),
            f"{label}_wall_s": report.wall_seconds,
            f"{label}_mean_run_s": float(np.mean([o.seconds for o in report.ran])) if report.ran else 0.0,
        }
    runs = result["ray_runs"]
    ratio = result["ray_wall_s"] / result["processes_wall_s"] if result["processes_wall_s"] else math.nan
    differences = output_differences(Path(out) / "processes", Path(out) / "ray")
    return result | {
        "ray_over_processes": ratio,
        "overhead_per_run_percent": 100.0 * (ratio - 1.0),
        "overhead_per_run_s": (result["ray_wall_s"] - result["processes_wall_s"]) * jobs / runs if runs else math.nan,
        "outputs_identical": not differences,
        "differences": differences[:10],
    }


def main(argv: Sequence[str] | None = None) -> None:
    """Run the benchmark from the command line; print one ``key: value`` line per measure."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="+", help="experiment names or TOML paths")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=2, help="worker processes, and CPUs of the local Ray")
    parser.add_argument("--rounds", type=int, default=None, help="override every run's rounds")
    parser.add_argument("--out", type=Path, required=True, help="scratch root: OUT/processes and OUT/ray are replaced")
    args = parser.parse_args(argv)
    from cvfl.common.errors import CvflError

    try:
        result = run_ray_sweep_bench(args.names, args.seeds, args.jobs, args.out, args.rounds)
    except CvflError as exc:
        sys.exit(f"ray_sweep: error: {exc}")
    for key, value in result.items():
        print(f"{key}: {value:.3f}" if isinstance(value, float) else f"{key}: {value}")
    if not result["outputs_identical"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
