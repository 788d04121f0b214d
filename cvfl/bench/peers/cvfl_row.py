"""One cvfl row of ``cvfl bench peers``, run as its own process: ``python -m cvfl.bench.peers.cvfl_row``.

``simulate WORKLOAD RESULT --workers N`` runs the workload in-process (:func:`cvfl.simulation.run_simulation`);
``launch WORKLOAD RESULT`` runs it as a server and one ``cvfl-vehicle`` process per vehicle over mutual
TLS on loopback (:func:`cvfl.launch.launch`, ``per_process=1``: Flower's deployment engine runs one
SuperNode per client), or with ``--per-process auto`` as ``cvfl launch`` groups them by default.
Either writes RESULT: the accuracy curve, when round 1 began and each round ended (``time.time()``),
and the lost updates; a launch's run directory (its logs) is RESULT's name with ``-run``. The config
is the workload's own (``workload.json``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from cvfl.bench.peers.workload import peers_config


def _config(workload: Path):
    meta = json.loads((workload / "workload.json").read_text())
    return peers_config(meta["clients"], meta["per_round"], meta["rounds"], meta["seed"])


def run_simulate(workload: Path, workers: int) -> dict:
    """Return the row's result of ``cvfl simulate --workers N`` on the workload."""
    from cvfl.simulation import run_simulation

    ends: list[float] = []
    history, _ = run_simulation(_config(workload), on_round=lambda m: ends.append(time.time()), workers=workers)
    return {
        "accuracy": [m["test_accuracy"] for m in history],
        "first_round_start": ends[0] - history[0]["wall_seconds"],
        "round_ends": ends,
        "n_lost": sum(m["n_lost"] for m in history),
    }


def run_launch(workload: Path, out: Path, per_process: str = "1") -> dict:
    """Return the row's result of ``cvfl launch`` over mutual TLS, ``per_process`` vehicles to a ``cvfl-vehicle``
    process (``cvfl launch --per-process``: a number, or ``auto``); the run's directory (logs, metrics) is ``out``."""
    from cvfl.launch import launch, per_process_count

    started: list[float] = []
    ends: list[float] = []
    history: list[dict] = []

    def on_event(event: dict) -> None:
        if event["event"] == "started" and not started:
            started.append(time.time())
        elif event["event"] == "round":
            ends.append(time.time())
            history.append(event["metrics"])

    config = _config(workload)
    grouping = per_process_count(per_process, config.run.vehicles)
    launch(config, out, on_event, tls=True, per_process=grouping, mode="force")
    return {
        "accuracy": [m["test_accuracy"] for m in history],
        "first_round_start": started[0] if started else float("nan"),
        "round_ends": ends,
        "n_lost": sum(m["n_lost"] for m in history),
    }


def main(argv: list[str] | None = None) -> None:
    """Run one row and write its result."""
    parser = argparse.ArgumentParser(prog="python -m cvfl.bench.peers.cvfl_row")
    parser.add_argument("transport", choices=("simulate", "launch"))
    parser.add_argument("workload", type=Path)
    parser.add_argument("result", type=Path)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--per-process", default="1")
    args = parser.parse_args(argv)
    result = (
        run_simulate(args.workload, args.workers)
        if args.transport == "simulate"
        else run_launch(args.workload, args.result.with_name(args.result.stem + "-run"), args.per_process)
    )
    args.result.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
