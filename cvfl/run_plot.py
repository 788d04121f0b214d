"""``cvfl plot RUN_DIR ...``: test accuracy, participants and lost updates per round of single runs, as a PNG."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from cvfl.common.errors import CvflError

PANELS = (("test_accuracy", "test accuracy (%)", 100.0), ("n_participants", "participants (vehicles)", 1.0),
          ("n_lost", "lost updates (vehicles)", 1.0))


def plot_runs(directories: Sequence[str | Path], out: str | Path) -> Path:
    """Draw every run's metrics per round, one panel per metric, one line per run; return the PNG's path."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    runs = [(Path(d), _metrics(Path(d))) for d in directories]
    figure = Figure(figsize=(7, 8), layout="constrained")
    axes = figure.subplots(len(PANELS), 1, sharex=True)
    for ax, (key, label, scale) in zip(axes, PANELS):
        for directory, rows in runs:
            ax.plot([m["round"] for m in rows], [m[key] * scale for m in rows], marker=".",
                    label=f"{directory.name} ({rows[0].get('algorithm', '?')})")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if scale == 1.0:
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts of vehicles
    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[-1].set_xlabel("communication round")
    axes[0].legend(fontsize="small")
    figure.suptitle("cvfl runs: " + ", ".join(d.name for d, _ in runs))
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(target, dpi=110)
    return target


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
