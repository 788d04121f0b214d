"""``cvfl bench launch``: networked rounds (``cvfl launch``) against in-process rounds (``cvfl simulate``).

Both run the same config and seed back to back in this process's machine; the
per-round wall time is each run's mean ``wall_seconds`` (round 1 excluded: it
pays one-off warm-up in every process); start-up is the time from the launch to
the server's ``started`` event (every vehicle joined). ``cvfl simulate`` runs twice: with
its default workers (the machine's cores: ``ratio``) and with one (``ratio_workers1``), so
each ratio says what parallelism each side had (decisions: ``ratio`` is the target's). Vehicles run
``per_process`` to a ``cvfl-vehicle`` process, as ``cvfl launch --per-process``. Each process logs its peak RSS (shared
library pages counted in full in every process, so their sum is an upper bound)
and its PSS (shared pages divided among the sharers: the sum is the real use).
"""

from __future__ import annotations

import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from cvfl.core.config import Config
from cvfl.launch import launch
from cvfl.server.engine import metric_differences
from cvfl.simulation import run_simulation
from cvfl.vehicle.pool import default_workers

_MEMORY = re.compile(r"peak RSS ([0-9.na]+) MiB, PSS ([0-9.na]+) MiB")


def _mean_round_s(history: list[dict]) -> float:
    times = [m["wall_seconds"] for m in history]
    return float(np.mean(times[1:] if len(times) > 1 else times))


def _memory_mib(log: Path) -> tuple[float, float] | None:
    found = _MEMORY.findall(log.read_text()) if log.is_file() else []
    return (float(found[-1][0]), float(found[-1][1])) if found else None


def _launch(config: Config, tls: bool, per_process: int) -> dict:
    """Return the metrics, the start-up time and the processes' memory of one ``cvfl launch`` run."""
    started: list[float] = []
    t0 = time.monotonic()

    def on_event(event: dict) -> None:
        if event["event"] == "started" and not started:  # every vehicle joined: round 1 begins
            started.append(time.monotonic() - t0)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        launch(config, out, on_event, tls=tls, per_process=per_process)
        metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        vehicles = [m for log in sorted((out / "logs").glob("vehicle*.log")) if (m := _memory_mib(log))]
        server = _memory_mib(out / "logs" / "server.log") or (float("nan"), float("nan"))
    return {
        "metrics": metrics,
        "startup_s": started[0] if started else float("nan"),
        "vehicles": vehicles,
        "server": server,
    }


def run_networked_bench(
    config: Config, per_process: int, baseline_per_process: int | None = None, workers: int | None = None
) -> dict:
    """Return per-round wall times of simulate (on ``workers`` processes, default the machine's cores, and on one)
    and of launch over mTLS and in plaintext, their ratios, start-up times, and memory (of the TLS run); with
    ``baseline_per_process``, also a TLS launch grouped that way."""
    workers = workers or default_workers()
    simulated, _ = run_simulation(config, workers=workers)
    single = simulated if workers == 1 else run_simulation(config, workers=1)[0]
    tls = _launch(config, tls=True, per_process=per_process)
    plaintext = _launch(config, tls=False, per_process=per_process)
    runs = [simulated, tls["metrics"], plaintext["metrics"], single]
    simulate_s, launch_s, plain_s, single_s = (_mean_round_s(h) for h in runs)
    peak = [v[0] for v in tls["vehicles"]]
    pss = [v[1] for v in tls["vehicles"]]
    server = tls["server"]
    result = {
        "vehicles": config.run.vehicles,
        "rounds": config.run.rounds,
        "vehicles_per_process": per_process,
        # the parallelism of each side: simulate's worker processes; launch's vehicle processes (one compute thread
        # each) beside its server
        "simulate_workers": workers,
        "launch_vehicle_processes": -(-config.run.vehicles // per_process),
        "vehicle_processes_reporting_memory": len(tls["vehicles"]),
        "startup_s": tls["startup_s"],  # launch start → every vehicle joined (over mTLS)
        "simulate_s_per_round": simulate_s,
        "simulate_workers1_s_per_round": single_s,
        "launch_s_per_round": launch_s,
        "ratio": launch_s / simulate_s,  # over mTLS, as cvfl launch runs by default, against simulate's default
        "ratio_workers1": launch_s / single_s,  # against simulate on one process
        "launch_insecure_s_per_round": plain_s,
        "ratio_insecure": plain_s / simulate_s,
        "vehicle_process_peak_rss_mib_max": max(peak, default=float("nan")),
        "vehicle_process_pss_mib_mean": float(np.mean(pss)) if pss else float("nan"),
        "server_peak_rss_mib": server[0],
        "total_pss_gib": (sum(pss) + server[1]) / 1024,
        "total_peak_rss_gib_upper_bound": (sum(peak) + server[0]) / 1024,
    }
    if baseline_per_process is not None:
        base = _launch(config, tls=True, per_process=baseline_per_process)
        runs.append(base["metrics"])
        result |= {
            "baseline_vehicles_per_process": baseline_per_process,
            "baseline_startup_s": base["startup_s"],
            "baseline_launch_s_per_round": _mean_round_s(base["metrics"]),
            "baseline_total_pss_gib": (sum(v[1] for v in base["vehicles"]) + base["server"][1]) / 1024,
            "startup_ratio": tls["startup_s"] / base["startup_s"],
        }
    result["same_heads_every_round"] = all(
        len({json.dumps(r["cluster_heads"]) for r in rounds}) == 1 for rounds in zip(*runs)
    )
    result["same_non_timing_metrics"] = not any(metric_differences(run, simulated) for run in runs[1:])
    return result
