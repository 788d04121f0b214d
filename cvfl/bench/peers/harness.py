"""``cvfl bench peers``: the same FedAvg computation in plain PyTorch, cvfl and Flower, side by side.

The workload is written once from cvfl's own run of the config (:mod:`cvfl.bench.peers.workload`);
then each row runs it as its own processes (:mod:`cvfl.bench.peers.rows`), one after another. A row
whose accuracy curve is not the reference's (the plain PyTorch loop's, else the first row's) to 1e-6,
or that lost an update, ran a different computation: it is reported as such, never as a speed, and
enters no ratio. The ratios are those issue 28's acceptance names (:data:`RATIOS`), for cvfl launch both
with a process per vehicle and grouped as ``cvfl launch`` does by default (``--per-process auto``).
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from cvfl.bench.peers.rows import ROWS, run_row
from cvfl.bench.peers.workload import peers_config, write_workload

TOLERANCE = 1e-6
SAME, DIFFERENT = "same computation", "different computation"

# (name, numerator row, denominator row, measure, the acceptance's bound, what the bound means); cvfl launch both with
# a process per vehicle (as Flower's SuperNode per client) and grouped as cvfl launch does by default
_LAUNCH = (("launch", "cvfl-launch"), ("launch --per-process auto", "cvfl-launch-auto"))
_DEPLOYMENT = (("per round", "round_median_s", 0.1), ("start-up", "startup_s", 0.1), ("peak PSS", "peak_pss_mib", 0.25))
RATIOS: tuple[tuple[str, str, str, str, float, str], ...] = tuple(
    (f"{name} / Flower deployment, {what}", row, "flower-deployment", measure, bound, "≤")
    for name, row in _LAUNCH
    for what, measure, bound in _DEPLOYMENT
) + (
    (
        "simulate --workers 2 / plain PyTorch, per round",
        "cvfl-simulate-w2",
        "plain-pytorch",
        "round_median_s",
        0.6,
        "≤",
    ),
    (
        "simulate --workers 2 / Flower simulation, per round",
        "cvfl-simulate-w2",
        "flower-simulation",
        "round_median_s",
        1,
        "<",
    ),
)


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt meanwhile, so a terminated bench still ends its rows' processes."""

    def interrupt(signum, frame):  # noqa: ANN001
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def judge(rows: list[dict], reference: str = "plain-pytorch") -> list[dict]:
    """Return ``rows`` with each ran row's verdict: the same computation as the reference row's curve, or not."""
    ran = [r for r in rows if r["status"] == "ran"]
    if not ran:
        return rows
    ref = next((r for r in ran if r["row"] == reference), ran[0])
    expected = np.asarray(ref["accuracy"], dtype=float)
    for r in ran:
        curve = np.asarray(r["accuracy"], dtype=float)
        same = curve.shape == expected.shape and bool(np.all(np.abs(curve - expected) <= TOLERANCE))
        r["verdict"] = SAME if same and r["n_lost"] == 0 else DIFFERENT
        r["reference"] = ref["row"]
        if curve.shape == expected.shape and len(curve):
            r["max_accuracy_difference"] = float(np.max(np.abs(curve - expected)))
    return rows


def _not_same(row: dict | None) -> str:
    """Return why ``row`` gives no time to a ratio."""
    if row is None:
        return "not in --rows"
    return {"skipped": "skipped", "failed": "failed"}.get(row["status"], "ran a different computation")


def ratios(rows: list[dict]) -> list[dict]:
    """Return the acceptance's ratios between rows that ran the same computation (others: why not)."""
    by_name = {r["row"]: r for r in rows}
    found = []
    for name, top, bottom, measure, bound, relation in RATIOS:
        a, b = by_name.get(top), by_name.get(bottom)
        entry = {"ratio": name, "numerator": top, "denominator": bottom, "measure": measure, "bound": bound}
        why = [f"{n} {_not_same(r)}" for n, r in ((top, a), (bottom, b)) if r is None or r.get("verdict") != SAME]
        if why or a is None or b is None:
            found.append(entry | {"value": None, "why": "; ".join(why)})
            continue
        value = float(a[measure]) / float(b[measure])
        met = value <= bound if relation == "≤" else value < bound
        found.append(entry | {"value": value, "relation": relation, "met": met})
    return found


def run_peers_bench(
    clients: int,
    per_round: int,
    rounds: int,
    seed: int,
    rows: Sequence[str],
    out: Path,
    timeout_s: float = 3600.0,
    on_row: Callable[[dict], None] | None = None,
) -> dict:
    """Write the workload to ``out``, run each of ``rows`` on it, and return (and save as ``out/peers.json``)
    every row's measurements and verdict and the ratios."""
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ValueError(f"unknown rows {unknown}; choose among {', '.join(ROWS)}")
    out.mkdir(parents=True, exist_ok=True)
    workload = write_workload(peers_config(clients, per_round, rounds, seed), out / "workload")
    results: list[dict] = []
    started = time.time()
    with _sigterm_as_interrupt():
        for row in rows:
            results.append(run_row(row, workload, out, timeout_s))
            if on_row is not None:
                on_row(results[-1])
    judge(results)
    report = {
        "workload": json.loads((workload / "workload.json").read_text()),
        "command": {"clients": clients, "per_round": per_round, "rounds": rounds, "seed": seed, "rows": list(rows)},
        "seconds": time.time() - started,
        "rows": results,
        "ratios": ratios(results),
    }
    (out / "peers.json").write_text(json.dumps(report, indent=1) + "\n")
    return report
