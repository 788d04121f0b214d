"""The rows of ``cvfl bench peers``: the command each runs, and what its run cost.

Every row is one command, started in a session of its own (:mod:`cvfl.bench.peers.procs`), that
writes a result file: the accuracy curve, when round 1 began and when each round ended
(``time.time()``). Start-up is the spawn to round 1's start; a round's wall time is from the previous
round's end (round 1: from its start) to its own.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvfl.bench.peers.flower_env import flower_python
from cvfl.bench.peers.procs import run_measured

HERE = Path(__file__).resolve().parent
PLAIN = HERE / "plain.py"
FLOWER_APP = HERE / "flower_app"

ROWS: dict[str, str] = {
    "plain-pytorch": "plain PyTorch (the reference loop, no cvfl code)",
    "cvfl-simulate": "cvfl simulate --workers 1",
    "cvfl-simulate-w2": "cvfl simulate --workers 2",
    "cvfl-launch": "cvfl launch over mTLS (a process per vehicle)",
    "cvfl-launch-auto": "cvfl launch over mTLS (--per-process auto, its default)",
    "flower-simulation": "Flower simulation engine (Ray, a CPU per client actor)",
    "flower-deployment": "Flower deployment engine (SuperLink + a SuperNode per client)",
}
FLOWER_ROWS = ("flower-simulation", "flower-deployment")


@dataclass(frozen=True)
class Command:
    """A row's command line, its environment and working directory."""

    argv: list[str]
    env: dict[str, str]


def row_command(row: str, workload: Path, result: Path, timeout_s: float = 3600.0) -> Command | str:
    """Return the command of ``row`` writing ``result``, or why it cannot start (one line)."""
    env = dict(os.environ)
    env["PYTHONHASHSEED"] = "0"
    env["CVFL_PEERS_TIMEOUT"] = str(timeout_s)  # Flower's waits: the row's bound
    if row == "plain-pytorch":
        return Command([sys.executable, str(PLAIN), str(workload), str(result)], env)
    if row in ("cvfl-simulate", "cvfl-simulate-w2", "cvfl-launch", "cvfl-launch-auto"):
        transport = "launch" if row.startswith("cvfl-launch") else "simulate"
        workers = ["--workers", "2"] if row == "cvfl-simulate-w2" else []
        workers += ["--per-process", "auto"] if row == "cvfl-launch-auto" else []
        argv = [sys.executable, "-m", "cvfl.bench.peers.cvfl_row", transport, str(workload), str(result), *workers]
        return Command(argv, env)
    if row in FLOWER_ROWS:
        python, why = flower_python()
        if python is None:
            return why
        for name in ("PYTHONPATH", "VIRTUAL_ENV"):  # nothing of cvfl's environment reaches Flower's
            env.pop(name, None)
        env["PATH"] = f"{python.parent}:{env.get('PATH', '')}"
        env["RAY_DISABLE_USAGE_STATS"] = "1"
        script = "simulate.py" if row == "flower-simulation" else "deploy.py"
        return Command([str(python), str(FLOWER_APP / script), str(workload), str(PLAIN), str(result)], env)
    raise ValueError(f"unknown row {row!r}; choose among {', '.join(ROWS)}")


def process_bound(clients: int) -> int:
    """Return the most processes a row may run at once: a SuperLink, a SuperNode and a ClientApp per client and
    Flower's helpers fit; more is Flower restarting ClientApps on a starved machine, which would only starve it more."""
    return 3 * clients + 20


def run_row(row: str, workload: Path, directory: Path, timeout_s: float) -> dict:
    """Return one row's measurements (or why it was skipped or failed); its log is ``directory/ROW.log``."""
    result = directory / f"{row}.json"
    result.unlink(missing_ok=True)
    command = row_command(row, workload, result, timeout_s)
    if isinstance(command, str):
        return {"row": row, "status": "skipped", "reason": command}
    bound = process_bound(int(json.loads((workload / "workload.json").read_text())["clients"]))
    log = directory / f"{row}.log"
    measured = run_measured(command.argv, timeout_s=timeout_s, log=log, env=command.env, max_processes=bound)
    base = {
        "row": row,
        "peak_pss_mib": measured.peak_pss_mib,
        "cpu_s": measured.cpu_s,
        "processes": measured.processes,
        "most_processes_at_once": measured.most_processes,
        "pss_samples": measured.samples,
        "sampler_cpu_s": measured.sampler_cpu_s,
        "wall_s": None,
    }
    if measured.timed_out or measured.overrun or measured.returncode != 0 or not result.is_file():
        if measured.overrun:
            why = f"ended: more than {bound} of its processes ran at once"
        elif measured.timed_out:
            why = f"timed out after {timeout_s:.0f} s"
        else:
            why = f"exit code {measured.returncode}"
        return base | {"status": "failed", "reason": f"{why}; see {log} and {directory}"}
    found = json.loads(result.read_text())
    ends = np.asarray(found["round_ends"], dtype=float)
    rounds = np.diff(np.concatenate([[found["first_round_start"]], ends]))
    return base | {
        "status": "ran",
        "accuracy": [float(a) for a in found["accuracy"]],
        # less the harness's own work before round 1 that the framework would not do (Flower: asking each node
        # which client it is)
        "startup_s": float(found["first_round_start"] - measured.started - found.get("harness_s", 0.0)),
        "harness_s": float(found.get("harness_s", 0.0)),
        "round_s": [float(r) for r in rounds],
        "round_median_s": float(np.median(rounds)) if len(rounds) else float("nan"),
        "round_max_s": float(np.max(rounds)) if len(rounds) else float("nan"),
        "wall_s": float(ends[-1] - measured.started) if len(ends) else None,
        "n_lost": int(found.get("n_lost", 0)),
        "final_accuracy": float(found["accuracy"][-1]) if found["accuracy"] else float("nan"),
    }
