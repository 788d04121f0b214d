"""Running run specs: resumably, each failure isolated, over a backend that executes them.

A run whose ``summary.json`` exists for the same configuration is skipped; any
other run (new, half-written, or finished with a different configuration) is
(re)done. ``OUT/runs-log.jsonl`` records each invocation's wall and CPU time.

A *backend* is the one seam between deciding what to run and running it: a
callable that executes each given spec with :func:`execute_run` and hands every
outcome to ``finish`` as it arrives. :func:`process_backend` runs them in this
process or a pool of worker processes; :mod:`cvfl.experiments.ray_backend` as
Ray tasks.
"""

from __future__ import annotations

import datetime as _dt
import json
import multiprocessing
import os
import resource
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cvfl.core.config import load_config, without_tracking
from cvfl.core.errors import ConfigError
from cvfl.experiments.expansion import RunSpec


def run_status(run: RunSpec) -> str:
    """Return ``"done"`` (finished with this configuration), ``"stale"`` (finished with another) or ``"todo"``."""
    summary = run.out_dir / "summary.json"
    try:
        json.loads(summary.read_text())
    except (OSError, ValueError):
        return "todo"
    try:
        if run.kind == "matching-bench":
            same = json.loads((run.out_dir / "params.json").read_text()) == json.loads(json.dumps(run.bench_params()))
        else:
            # where the metrics also went (tracking) is no part of what the run computed
            same = without_tracking(load_config(run.out_dir / "config.toml")) == without_tracking(run.config())
    except (OSError, ValueError, ConfigError):
        same = False
    return "done" if same else "stale"


@dataclass(frozen=True)
class RunOutcome:
    """How one run ended: ``ok`` or ``failed`` (with the error and where its details are)."""

    run: RunSpec
    status: str
    seconds: float
    error: str = ""
    summary: dict[str, Any] = field(default_factory=dict)


def write_error(run: RunSpec, text: str) -> None:
    """Write ``text`` to the run's ``error.txt`` (best effort: a failure to write is not a second failure)."""
    try:
        run.out_dir.mkdir(parents=True, exist_ok=True)
        (run.out_dir / "error.txt").write_text(text)
    except OSError:
        pass


def execute_run(run: RunSpec) -> RunOutcome:
    """Return the outcome of running ``run`` into its directory (cleared first); never raises.

    A simulation run clears its directory only once it holds the directory's lock, so a
    second sweep on the same ``--out`` fails that run instead of destroying a live one.
    """
    started = time.perf_counter()
    try:
        if run.kind == "matching-bench":
            if run.out_dir.exists():
                shutil.rmtree(run.out_dir)
            run.out_dir.mkdir(parents=True)
            summary = _execute_bench(run)
        else:
            from cvfl.report.run_plot import plot_run
            from cvfl.simulation import run_simulation

            _, summary = run_simulation(run.config(), run.out_dir, mode="force", plot=plot_run)
            (run.out_dir / "error.txt").unlink(missing_ok=True)  # an earlier attempt's
    except Exception as exc:  # noqa: BLE001 - one failed run must not stop the others
        error = f"{type(exc).__name__}: {exc}"
        write_error(
            run,
            f"{run.label}\n{error}\n\noverrides:\n"
            + "\n".join(run.overrides or [f"{k}={v}" for k, v in run.bench])
            + "\n\n"
            + traceback.format_exc(),
        )
        return RunOutcome(run, "failed", time.perf_counter() - started, error)
    return RunOutcome(run, "ok", time.perf_counter() - started, summary=summary)


def check_tracking_of(runs: Sequence[RunSpec]) -> None:
    """Return None if every tracking store the runs name can be written, else raise the one-line error of
    :func:`cvfl.server.tracking.check_tracking`: before any run starts."""
    from cvfl.server.tracking import check_tracking

    checked = set()
    for run in runs:
        if run.kind == "matching-bench":
            continue
        config = run.config()
        stores = (config.tracking.tensorboard, config.tracking.mlflow, config.tracking.mlflow_experiment)
        if (stores[0] or stores[1]) and stores not in checked:
            checked.add(stores)
            check_tracking(config)


def _execute_bench(run: RunSpec) -> dict[str, Any]:
    from cvfl.experiments.matching_time import run_matching_bench

    params = run.bench_params()
    (run.out_dir / "params.json").write_text(json.dumps(params, indent=2) + "\n")
    started = time.perf_counter()
    rows = run_matching_bench(**params)
    (run.out_dir / "rows.json").write_text(json.dumps(rows, indent=1) + "\n")
    summary = {
        "kind": "matching-bench",
        "rows": len(rows),
        "all_agree": all(r.get("agree") is not False for r in rows),
        "wall_seconds": time.perf_counter() - started,
    }
    (run.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def init_worker(threads: int = 1) -> None:
    """Make a worker process use ``threads`` CPU threads (J one-thread workers share J cores)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)


def _cost(run: RunSpec) -> float:
    """Return a rough relative cost, to start the longest runs first."""
    if run.kind == "matching-bench":
        return 1e6
    config = run.config()
    return config.run.rounds * config.run.vehicles * (8.0 if config.run.model == "cnn" else 1.0)


@dataclass
class RunnerReport:
    """What an invocation did: runs finished, skipped as done, redone as stale, failed."""

    ran: list[RunOutcome] = field(default_factory=list)
    already_done: list[RunSpec] = field(default_factory=list)
    stale: list[RunSpec] = field(default_factory=list)
    wall_seconds: float = 0.0
    cpu_seconds: float = 0.0  # this process and its worker processes, user + system

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.ran if o.status != "ok"]


Backend = Callable[[Sequence[RunSpec], Callable[[RunOutcome], None]], None]
"""Executes every given run (each with :func:`execute_run`) and calls ``finish`` with each outcome as it arrives."""


def process_backend(jobs: int) -> Backend:
    """Return the backend that runs in this process (``jobs`` = 1) or over ``jobs`` worker processes."""
    if jobs < 1:
        raise ConfigError(f"--jobs must be ≥ 1, got {jobs}")

    def execute(todo: Sequence[RunSpec], finish: Callable[[RunOutcome], None]) -> None:
        if jobs == 1 or len(todo) <= 1:
            if todo:
                _init_torch_threads()
            for run in todo:
                finish(execute_run(run))
        else:
            _run_pool(todo, jobs, finish)

    return execute


def run_experiments(
    runs: Sequence[RunSpec],
    jobs: int = 1,
    on_start: Callable[[int], None] | None = None,
    on_done: Callable[[RunOutcome], None] | None = None,
    backend: Backend | None = None,
) -> RunnerReport:
    """Run every run not yet done, over ``backend`` or ``jobs`` worker processes; return what happened.

    Parameters
    ----------
    runs
        From :func:`cvfl.experiments.expand`.
    jobs
        Worker processes (``spawn``ed, one torch thread each); 1 runs in this process.
        Ignored when ``backend`` is given.
    on_start
        Called once with the number of runs that will execute.
    on_done
        Called after each run with its outcome (in completion order).
    backend
        Where the runs execute; default :func:`process_backend` of ``jobs``
        (a Ray cluster: :func:`cvfl.experiments.ray_backend.ray_backend`).

    A run that raises is recorded as failed (its traceback in ``error.txt`` of
    its directory) and the others go on; a crashed worker fails its pending runs.
    """
    if backend is None:
        backend = process_backend(jobs)
    started = time.perf_counter()
    cpu_started = _cpu_seconds()
    report = RunnerReport()
    todo = []
    for run in runs:
        status = run_status(run)
        if status == "done":
            report.already_done.append(run)
        else:
            if status == "stale":
                report.stale.append(run)
            todo.append(run)
    todo.sort(key=_cost, reverse=True)
    if on_start is not None:
        on_start(len(todo))

    def finish(outcome: RunOutcome) -> None:
        report.ran.append(outcome)
        if on_done is not None:
            on_done(outcome)

    backend(todo, finish)
    report.wall_seconds = time.perf_counter() - started
    report.cpu_seconds = _cpu_seconds() - cpu_started
    return report


def _cpu_seconds() -> float:
    """Return the CPU time (user + system) of this process and its finished children."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _init_torch_threads() -> None:
    import torch

    torch.set_num_threads(1)


def _run_pool(todo: Sequence[RunSpec], jobs: int, finish: Callable[[RunOutcome], None]) -> None:
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=context, initializer=init_worker) as pool:
        pending: dict[Future, RunSpec] = {pool.submit(execute_run, run): run for run in todo}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    run = pending.pop(future)
                    try:
                        finish(future.result())
                    except BrokenProcessPool as exc:
                        message = f"worker process died: {exc or 'killed (out of memory?)'}"
                        write_error(run, f"{run.label}\n{message}\n")
                        finish(RunOutcome(run, "failed", 0.0, message))
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def log_invocation(
    out: str | Path,
    command: str,
    report: RunnerReport,
    experiments: Sequence[str],
    seeds: Sequence[int],
    jobs: int | None,
    backend: str = "processes",
) -> None:
    """Append one line about this invocation to ``out/runs-log.jsonl`` (``backend``: ``processes`` or ``ray:ADDRESS``).

    ``jobs`` is None for a Ray sweep whose CPUs Ray chose.

    Its ``cpu_seconds`` are this process's and its worker processes'; a Ray sweep's line has none,
    since the CPU time of Ray's workers is not this process's to count.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    line = {
        "finished": _dt.datetime.now().isoformat(timespec="seconds"),
        "command": command,
        "experiments": list(experiments),
        "seeds": list(seeds),
        "jobs": jobs,
        "backend": backend,
        "wall_seconds": round(report.wall_seconds, 1),
        "cpu_seconds": round(report.cpu_seconds, 1),
        "ran": len(report.ran),
        "already_done": len(report.already_done),
        "stale_redone": len(report.stale),
        "failed": len(report.failed),
        "cpu_count": os.cpu_count(),
    }
    if backend != "processes":
        del line["cpu_seconds"]
    with open(out / "runs-log.jsonl", "a") as log:
        log.write(json.dumps(line) + "\n")
