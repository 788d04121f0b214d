"""``cvfl plot RUN_DIR ...``: test accuracy, participants, lost updates and cluster-heads per round of single runs.

Counts of vehicles get integer ticks from 0; the round of update clustering
(Step 5) is a dashed vertical line on every panel.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cvfl.core.config import load_config
from cvfl.core.errors import CvflError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# (metrics key, axis label, scale, a count of vehicles)
PANELS = (
    ("test_accuracy", "test accuracy (%)", 100.0, False),
    ("n_participants", "participants (vehicles)", 1.0, True),
    ("n_lost", "lost updates (vehicles)", 1.0, True),
    ("n_cluster_heads", "cluster-heads (vehicles)", 1.0, True),
)
CLUSTERING_LABEL = "update clustering (Step 5)"


def plot_runs(directories: Sequence[str | Path], out: str | Path) -> Path:
    """Draw every run's metrics per round, one panel per metric, one line per run; return the PNG's path."""
    figure = runs_figure(directories)
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(target, dpi=110)
    return target


def plot_run(directory: str | Path, out: str | Path) -> Path:
    """Return the PNG of one run's figure, as ``cvfl plot DIR`` draws it (the plot a tracking store keeps)."""
    return plot_runs([directory], out)


def runs_figure(directories: Sequence[str | Path]) -> Figure:
    """Return the figure of :func:`plot_runs`: one panel per metric of ``PANELS``, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    runs = [(Path(d), _metrics(Path(d))) for d in directories]
    marks = _clustering_marks([(d, rows, clustering_rounds(d, rows)) for d, rows in runs], len(runs))
    figure = Figure(figsize=(7, 2.5 * len(PANELS) + 0.6), layout="constrained")
    axes = figure.subplots(len(PANELS), 1, sharex=True)
    for ax, (key, label, scale, count) in zip(axes, PANELS):
        for directory, rows in runs:
            # clip_on=False: a count of 0 sits on the bottom spine, its marker whole
            ax.plot(
                [m["round"] for m in rows],
                [m.get(key, float("nan")) * scale for m in rows],
                marker=".",
                clip_on=not count,
                label=f"{directory.name} ({rows[0].get('algorithm', '?')})",
            )
        step5 = []  # one legend entry per mark, however many rounds it spans
        for (text, rounds), style in zip(marks, ("--", ":", "-.") * len(marks)):
            step5 += [
                ax.axvline(
                    r, color="0.35", linestyle=style, linewidth=1.2, zorder=1.5, label=text if i == 0 else "_nolegend_"
                )
                for i, r in enumerate(rounds)
            ]
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if count:
            top = max((m.get(key, 0) * scale for _, rows in runs for m in rows), default=0)
            ax.set_ylim(0, max(1.0, top) * 1.06)  # not −0.045 vehicles around an all-zero line
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        if ax is not axes[0] and step5:
            ax.legend(handles=[line for line in step5 if not line.get_label().startswith("_")], fontsize="small")
    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[-1].set_xlabel("communication round")
    axes[0].legend(fontsize="small")
    figure.suptitle("cvfl runs: " + ", ".join(d.name for d, _ in runs))
    return figure


def clustering_rounds(directory: Path, rows: list[dict]) -> list[int]:
    """Return the rounds of update clustering (Step 5) of the run in ``directory``, [] for none.

    The rounds its metrics flag ``clustering_round`` (a retry after too few raw
    updates, or a stall, flags more than one); for metrics without that flag,
    ``clustering.round`` of its ``config.toml`` when update clustering was on
    (``clustering.enabled`` on, or auto with ``run.shift``) and the round is
    among those run.
    """
    if any("clustering_round" in m for m in rows):
        return [int(m["round"]) for m in rows if m.get("clustering_round")]
    path = directory / "config.toml"
    if not path.is_file():
        return []
    config = load_config(path)
    planned = config.clustering.round
    ran = {int(m["round"]) for m in rows}
    return [planned] if config.clustering_active and planned in ran else []


def _clustering_marks(runs: Sequence[tuple[Path, list[dict], list[int]]], n_runs: int) -> list[tuple[str, list[int]]]:
    """Return (legend text, rounds) of each distinct set of clustering rounds; the runs named when not all share it."""
    by_rounds: dict[tuple[int, ...], list[str]] = {}
    for directory, _, rounds in runs:
        if rounds:
            by_rounds.setdefault(tuple(rounds), []).append(directory.name)
    marks = []
    for marked, names in by_rounds.items():
        text = f"{CLUSTERING_LABEL}, round{'s' if len(marked) > 1 else ''} {', '.join(map(str, marked))}"
        if len(names) < n_runs:
            text += f" ({', '.join(names)})"
        marks.append((text, list(marked)))
    return marks


def _metrics(directory: Path) -> list[dict]:
    path = directory / "metrics.jsonl"
    if not path.is_file():
        raise CvflError(f"{directory} holds no run (no metrics.jsonl)")
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a line cut by a crash: plot the whole rounds
    if not rows:
        raise CvflError(f"{path} has no finished round yet")
    return rows
