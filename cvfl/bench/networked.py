"""``cvfl bench launch``: networked rounds (``cvfl launch``) against in-process rounds (``cvfl simulate``).

Both run the same config and seed back to back in this process's machine; the
per-round wall time is each run's mean ``wall_seconds`` (round 1 excluded: it
pays one-off warm-up in every process). Each process logs its peak RSS (shared
library pages counted in full in every process, so their sum is an upper bound)
and its PSS (shared pages divided among the sharers: the sum is the real use).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np

from cvfl.common.config import Config
from cvfl.launch import launch
from cvfl.simulation import run_simulation

_MEMORY = re.compile(r"peak RSS ([0-9.na]+) MiB, PSS ([0-9.na]+) MiB")


def _mean_round_s(history: list[dict]) -> float:
    times = [m["wall_seconds"] for m in history]
    return float(np.mean(times[1:] if len(times) > 1 else times))


def _memory_mib(log: Path) -> tuple[float, float] | None:
    found = _MEMORY.findall(log.read_text()) if log.is_file() else []
    return (float(found[-1][0]), float(found[-1][1])) if found else None


def _launch(config: Config, tls: bool) -> tuple[list[dict], list[tuple[float, float]], tuple[float, float]]:
    """Return (metrics, vehicles' memory, server's memory) of one ``cvfl launch`` run."""
    import json

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        launch(config, out, tls=tls)
        networked = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        vehicles = [m for k in range(config.run.vehicles) if (m := _memory_mib(out / "logs" / f"vehicle-{k}.log"))]
        server = _memory_mib(out / "logs" / "server.log") or (float("nan"), float("nan"))
    return networked, vehicles, server


def run_networked_bench(config: Config) -> dict:
    """Return per-round wall times of simulate and of launch over mTLS and in plaintext, their ratios, and peak
    memory per process (of the TLS run)."""
    simulated, _ = run_simulation(config)
    networked, vehicles, server = _launch(config, tls=True)
    plaintext, _, _ = _launch(config, tls=False)
    simulate_s, launch_s, plain_s = _mean_round_s(simulated), _mean_round_s(networked), _mean_round_s(plaintext)
    peak = [v[0] for v in vehicles]
    pss = [v[1] for v in vehicles]
    return {
        "vehicles": config.run.vehicles,
        "vehicles_reporting_memory": len(vehicles),
        "rounds": config.run.rounds,
        "simulate_s_per_round": simulate_s,
        "launch_s_per_round": launch_s,
        "ratio": launch_s / simulate_s,  # over mTLS, as cvfl launch runs by default
        "launch_insecure_s_per_round": plain_s,
        "ratio_insecure": plain_s / simulate_s,
        "vehicle_peak_rss_mib_max": max(peak, default=float("nan")),
        "vehicle_pss_mib_mean": float(np.mean(pss)) if pss else float("nan"),
        "server_peak_rss_mib": server[0],
        "total_pss_gib": (sum(pss) + server[1]) / 1024,
        "total_peak_rss_gib_upper_bound": (sum(peak) + server[0]) / 1024,
        "same_heads_every_round": all(a["cluster_heads"] == b["cluster_heads"] == c["cluster_heads"]
                                      for a, b, c in zip(simulated, networked, plaintext)),
    }
