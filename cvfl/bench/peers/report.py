"""The table and the figure of ``cvfl bench peers`` (docs/performance.md), from its ``peers.json``."""

from __future__ import annotations

from pathlib import Path

from cvfl.bench.peers.harness import SAME
from cvfl.bench.peers.rows import ROWS


def _number(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def table_rows(report: dict, long_names: bool = True) -> list[list[str]]:
    """Return one list of cells per row: what it is, per-round median and max, start-up, PSS, CPU, accuracy, verdict.
    A row that ran another computation shows its accuracy and verdict only: its times are no speed."""
    lines = []
    for r in report["rows"]:
        label = ROWS[r["row"]] if long_names else r["row"]
        if r["status"] != "ran":
            lines.append([label, *(["–"] * 6), f"{r['status']}: {r['reason']}"])
        elif r["verdict"] != SAME:
            lines.append([label, *(["–"] * 5), _number(r["final_accuracy"], 4), r["verdict"]])
        else:
            lines.append(
                [
                    label,
                    _number(r["round_median_s"], 3),
                    _number(r["round_max_s"], 3),
                    _number(r["startup_s"], 1),
                    _number(r["peak_pss_mib"], 0),
                    _number(r["cpu_s"], 1),
                    _number(r["final_accuracy"], 4),
                    r["verdict"],
                ]
            )
    return lines


HEADER = ["row", "round median s", "round max s", "start-up s", "peak PSS MiB", "CPU s", "final accuracy", "verdict"]


def ratio_lines(report: dict) -> list[str]:
    """Return one line per acceptance ratio: its value against its bound, or why there is none."""
    lines = []
    for q in report["ratios"]:
        if q["value"] is None:
            lines.append(f"{q['ratio']}: – ({q['why']})")
        else:
            verdict = "met" if q["met"] else "NOT met"
            lines.append(f"{q['ratio']}: {q['value']:.3f} (acceptance {q['relation']} {q['bound']}: {verdict})")
    return lines


def markdown(report: dict) -> str:
    """Return the table and the ratios as markdown."""
    lines = ["| " + " | ".join(HEADER) + " |", "| " + " | ".join(["---"] + ["---:"] * 6 + ["---"]) + " |"]
    lines += ["| " + " | ".join(cells) + " |" for cells in table_rows(report)]
    return "\n".join(lines + [""] + [f"- {line}" for line in ratio_lines(report)]) + "\n"


def figure(report: dict, path: Path) -> Path:
    """Save the figure: each same-computation row's per-round wall time (log scale) and the accuracy curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, (times, curves) = plt.subplots(1, 2, figsize=(11, 4))
    for r in report["rows"]:
        if r["status"] != "ran":
            continue
        rounds = range(1, len(r["accuracy"]) + 1)
        if r["verdict"] == SAME:
            times.plot(rounds, r["round_s"], marker=".", label=ROWS[r["row"]])
        curves.plot(rounds, r["accuracy"], marker=".", label=f"{r['row']} ({r['verdict']})")
    w = report["workload"]
    times.set(xlabel="round", ylabel="wall time of the round (s)", yscale="log")
    times.set_title(f"{w['clients']} clients, {w['per_round']} a round, {w['rounds']} rounds")
    curves.set(xlabel="round", ylabel="test accuracy", title="accuracy curves (equal: the same computation)")
    for axis in (times, curves):
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    times.legend(fontsize=7)
    curves.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
