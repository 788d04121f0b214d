"""``cvfl plot-round RUN_DIR --round R``: one round of a run as a picture: vehicles, heads, clusters, cells.

The world is rebuilt from the run's ``config.toml`` and moved through the
emulated lengths of its rounds (``metrics.jsonl``), so the picture shows the
positions the round was planned on; the roles come from that round's metrics.
SUMO worlds also show their background traffic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cvfl.common.config import load_config
from cvfl.common.errors import CvflError
from cvfl.run_plot import _metrics


def plot_round(directory: str | Path, round_number: int, out: str | Path) -> Path:
    """Draw round ``round_number`` (from 1) of the run in ``directory``; return the PNG's path."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    from cvfl.server.runner import make_world

    directory = Path(directory)
    rows = _metrics(directory)
    if not 1 <= round_number <= len(rows):
        raise CvflError(f"{directory} has rounds 1..{len(rows)}, not {round_number}")
    config = load_config(directory / "config.toml")
    world = make_world(config)
    try:
        for index in range(round_number):  # the world counts rounds from 0 and moves by the previous round's length
            placement = world.placement(index, rows[index - 1]["emulated_seconds"] if index else 0.0)
        traffic = world.traffic(round_number - 1) if hasattr(world, "traffic") else None
        cells = getattr(world, "gnodebs_m", None)
        radius = getattr(world, "cell_radius_m", None)
    finally:
        world.close()
    if cells is None:
        freeway = world.params.freeway
        cells, radius = np.array([[freeway.bs_position_m, freeway.bs_offset_m]]), freeway.road_length_m / 2
    metrics = rows[round_number - 1]
    x, y = placement.x_m, placement.y_m
    figure = Figure(figsize=(8, 6), layout="constrained")
    ax = figure.subplots()
    if traffic is not None:
        ax.scatter(*traffic, s=4, color="0.8", label="background traffic")
    for cx, cy in cells:
        ax.add_patch(Circle((cx, cy), radius, fill=False, linestyle="--", color="tab:purple"))
    ax.scatter(cells[:, 0], cells[:, 1], marker="^", s=90, color="tab:purple", label="gNodeB")
    delivered = {c for _, contributors in metrics["uploads"] for c in contributors}
    for member, head in metrics["members"]:
        ax.plot([x[member], x[head]], [y[member], y[head]], color="tab:green", linewidth=1.2)
    fleet = np.arange(len(x))
    ax.scatter(x, y, s=18, color="tab:blue", label="FL vehicle")
    lost = [k for k in fleet if k not in delivered and (k in metrics["cluster_heads"]
                                                        or any(k == m for m, _ in metrics["members"]))]
    if lost:
        ax.scatter(x[lost], y[lost], s=60, facecolors="none", edgecolors="tab:red", label="planned, lost")
    heads = metrics["cluster_heads"]
    if heads:
        ax.scatter(x[heads], y[heads], marker="*", s=160, color="tab:orange", label="cluster-head")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize="small", loc="upper right")
    ax.set_title(f"{directory.name}: round {round_number} of {config.run.scenario} ({metrics['algorithm']}), "
                 f"{metrics['n_participants']} participants, {metrics['n_lost']} lost")
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(target, dpi=110)
    return target
