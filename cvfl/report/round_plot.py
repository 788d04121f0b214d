"""``cvfl plot-round RUN_DIR --round R``: one round of a run as a picture: road, vehicles, clusters, cells.

The world is rebuilt from the run's ``config.toml`` and moved through the
emulated lengths of its rounds (``metrics.jsonl``), so the picture shows the
positions the round was planned on; the roles come from that round's metrics.
SUMO worlds also show their network's lanes and their background traffic.

The axes are fitted to the road: the freeway (2 km × 24 m) is a wide strip
whose lateral axis is stretched, and says by how much, so its six lanes can be
told apart; a square town is square.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from cvfl.core.config import Config, load_config
from cvfl.core.errors import ConfigError, CvflError
from cvfl.report.run_plot import _metrics
from cvfl.world.build import world_params
from cvfl.world.mobility import FreewayParams, ParkingLotParams, lane_y_m
from cvfl.world.sumo.setup import uses_sumo

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from matplotlib.typing import ColorType

MAX_AXES_IN = (12.0, 7.5)  # the largest plot area (width, height) a road is fitted into
MIN_AXES_IN = (4.0, 2.8)  # below these the thin side is stretched: vehicles in adjacent lanes stay apart
PAD_IN = 0.22  # room around the road for a marker's half-width
MIN_LANE_PT = 1.2  # a town's 3 m lanes are thinner than this on paper: still drawn


@dataclass(frozen=True)
class Scene:
    """What a round is drawn on: the road, the gNodeBs and their coverage, the SUMO traffic.

    Attributes
    ----------
    road_m : tuple of float
        (x0, y0, x1, y1), the road's bounding box: the axes are fitted to it
        and to the vehicles and gNodeBs.
    lanes_m : list of (numpy.ndarray, float)
        Each lane's centre line, shape (P, 2), and its width in metres.
    road_label : str
        The road's legend entry.
    gnodebs_m : numpy.ndarray, shape (C, 2)
        gNodeB positions.
    cell_radius_m : float or None
        Coverage radius of every gNodeB; None to draw no coverage (a parking lot deep inside its cell).
    traffic_m : tuple of numpy.ndarray or None
        (x, y) of every SUMO vehicle, fleet or not.
    lot_m : tuple of float or None
        (x0, y0, x1, y1) of a parking lot, drawn instead of lanes.
    """

    road_m: tuple[float, float, float, float]
    lanes_m: list[tuple[np.ndarray, float]]
    road_label: str
    gnodebs_m: np.ndarray
    cell_radius_m: float | None
    traffic_m: tuple[np.ndarray, np.ndarray] | None = None
    lot_m: tuple[float, float, float, float] | None = None


def plot_round(directory: str | Path, round_number: int, out: str | Path) -> Path:
    """Draw round ``round_number`` (from 1) of the run in ``directory``; return the PNG's path."""
    figure = round_figure(directory, round_number)
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(target, dpi=110)
    return target


def round_figure(directory: str | Path, round_number: int) -> Figure:
    """Return the figure of :func:`plot_round`: the fleet where the round's record (``rounds.jsonl``) puts it, and
    its roles; a run from before ``rounds.jsonl`` has its world rebuilt to that round instead."""
    directory = Path(directory)
    rows = _metrics(directory)
    if not 1 <= round_number <= len(rows):
        raise CvflError(f"{directory} has rounds 1..{len(rows)}, not {round_number}")
    config = load_config(directory / "config.toml")
    record = round_records(directory).get(round_number)
    if record is not None and not uses_sumo(config):  # a SUMO scene draws the round's background traffic too
        scene = run_scene(config)
        x_m, y_m = (
            np.array([np.nan if v is None else v for v in record[axis]], dtype=float) for axis in ("x_m", "y_m")
        )
    else:
        scene, x_m, y_m = _rebuilt(config, rows, round_number)
    metrics = rows[round_number - 1]
    step5 = "; Step 5: raw updates" if metrics.get("clustering_round") else ""
    title = (
        f"{directory.name}: round {round_number} of {config.run.scenario} ({metrics['algorithm']}{step5}), "
        f"{metrics['n_participants']} participants, {metrics['n_lost']} lost"
    )
    return draw_round(scene, x_m, y_m, metrics, title)


def round_records(directory: Path) -> dict[int, dict]:
    """Return the whole lines of the run's ``rounds.jsonl`` by round (none for a run from before it)."""
    path = directory / "rounds.jsonl"
    records: dict[int, dict] = {}
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            break  # a line cut by a crash
        records[int(record["round"])] = record
    return records


def _rebuilt(config: Config, rows: list[dict], round_number: int) -> tuple[Scene, np.ndarray, np.ndarray]:
    """Return the scene and the fleet's positions of round ``round_number``, the world rebuilt and moved to it."""
    from cvfl.world.build import make_world

    world = make_world(config)
    try:
        for index in range(round_number):  # the world counts rounds from 0 and moves by the previous round's length
            placement = world.placement(index, rows[index - 1]["emulated_seconds"] if index else 0.0)
        if hasattr(world, "traffic"):
            scene = _sumo_scene(config, world, world.traffic(round_number - 1))
        else:
            scene = _emulated_scene(config, world.params.freeway, world.params.parking_lot)
    finally:
        world.close()
    return scene, placement.x_m, placement.y_m


def draw_round(scene: Scene, x_m: np.ndarray, y_m: np.ndarray, metrics: dict, title: str) -> Figure:
    """Return the picture of one round: ``scene``, the fleet at (``x_m``, ``y_m``) and the roles of ``metrics``.

    ``metrics`` is the round's row of ``metrics.jsonl`` (``cluster_heads``,
    ``members``, ``uploads``); an FL vehicle absent from a SUMO round has NaN
    coordinates and is not drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Patch, Rectangle

    x, y = np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float)
    box = _view_box(scene, x, y)
    size_in, stretch = _layout(box[2] - box[0], box[3] - box[1])
    figure = Figure(figsize=(size_in[0] + 1.1, size_in[1] + 1.6), layout="constrained")
    ax = figure.subplots()
    # the thin side gets PAD_IN of room each way, at the scale the layout gives it
    pad_x = PAD_IN * (box[2] - box[0]) / (size_in[0] - 2 * PAD_IN)
    pad_y = PAD_IN * (box[3] - box[1]) / (size_in[1] - 2 * PAD_IN)
    ax.set_xlim(box[0] - pad_x, box[2] + pad_x)
    ax.set_ylim(box[1] - pad_y, box[3] + pad_y)
    ax.set_aspect(stretch, adjustable="box")

    lanes = None
    if scene.lot_m is not None:
        x0, y0, x1, y1 = scene.lot_m
        ax.add_patch(
            Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="0.92", edgecolor="0.6", zorder=0.5, label=scene.road_label)
        )
    if scene.lanes_m:
        lanes = LineCollection(
            [line for line, _ in scene.lanes_m], colors="0.86", capstyle="butt", zorder=0.5, label=scene.road_label
        )
        ax.add_collection(lanes)
    if scene.traffic_m is not None:
        ax.scatter(*scene.traffic_m, s=5, color="0.62", linewidths=0, zorder=1, label="other SUMO vehicles")
    if scene.cell_radius_m is not None:
        for index, (cx, cy) in enumerate(scene.gnodebs_m):
            ax.add_patch(
                Circle(
                    (cx, cy),
                    scene.cell_radius_m,
                    fill=False,
                    linestyle="--",
                    linewidth=1.2,
                    color="tab:purple",
                    zorder=1.5,
                    label=f"gNodeB coverage (r = {scene.cell_radius_m:.0f} m)" if index == 0 else "_cell",
                )
            )
    ax.scatter(
        scene.gnodebs_m[:, 0],
        scene.gnodebs_m[:, 1],
        marker="^",
        s=110,
        color="tab:purple",
        edgecolors="k",
        linewidths=0.6,
        zorder=6,
        clip_on=False,
        label="gNodeB",
    )

    heads = [int(k) for k in metrics["cluster_heads"]]
    members = [(int(m), int(h)) for m, h in metrics["members"]]
    delivered = {int(c) for _, contributors in metrics["uploads"] for c in contributors}
    direct = sorted({int(sender) for sender, _ in metrics["uploads"]} - set(heads))
    busy = set(heads) | {m for m, _ in members} | set(direct)
    named = busy | {h for _, h in members} | delivered
    if named and not (min(named) >= 0 and max(named) < len(x)):  # metrics.jsonl is read back from disk
        raise ConfigError(
            f"the round's metrics name vehicle {max(named) if max(named) >= len(x) else min(named)}, "
            f"but the run has vehicles 0..{len(x) - 1}: metrics.jsonl and config.toml disagree"
        )
    idle = [k for k in range(len(x)) if k not in busy]
    lost = sorted((set(heads) | {m for m, _ in members}) - delivered)
    if members:
        ax.add_collection(
            LineCollection(
                [[(x[m], y[m]), (x[h], y[h])] for m, h in members],
                colors="tab:green",
                linewidths=2.2,
                alpha=0.9,
                capstyle="round",
                zorder=3,
                label="member → cluster-head link",
            )
        )
    if idle:
        ax.scatter(
            x[idle],
            y[idle],
            s=24,
            facecolors="white",
            edgecolors="tab:blue",
            linewidths=1.0,
            zorder=4,
            label="FL vehicle, no role this round",
        )
    if members:
        ax.scatter(
            x[[m for m, _ in members]],
            y[[m for m, _ in members]],
            s=34,
            color="tab:blue",
            edgecolors="white",
            linewidths=0.5,
            zorder=5,
            label="member",
        )
    if direct:
        kind = "raw update to the MEC (Step 5)" if metrics.get("clustering_round") else "direct upload to the MEC"
        ax.scatter(
            x[direct],
            y[direct],
            marker="D",
            s=38,
            color="tab:cyan",
            edgecolors="k",
            linewidths=0.5,
            zorder=5,
            label=kind,
        )
    if heads:
        ax.scatter(
            x[heads],
            y[heads],
            marker="*",
            s=190,
            color="tab:orange",
            edgecolors="k",
            linewidths=0.5,
            zorder=6,
            label="cluster-head",
        )
    if lost:
        ax.scatter(
            x[lost],
            y[lost],
            s=150,
            facecolors="none",
            edgecolors="tab:red",
            linewidths=1.6,
            zorder=7,
            label="planned, update lost",
        )

    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)" if abs(stretch - 1) < 0.01 else f"y (m), stretched ×{stretch:.0f} against x")
    ax.set_title(title, fontsize="medium")
    handles, labels = ax.get_legend_handles_labels()
    if lanes is not None:  # the lanes' legend key: a patch of road, not a hairline
        road = cast("ColorType", lanes.get_edgecolor()[0])  # the first row of the lanes' (N, 4) RGBA edge colours
        handles[labels.index(scene.road_label)] = Patch(color=road, label=scene.road_label)
    columns = max(1, min(len(labels), int(figure.get_size_inches()[0] // 2.7)))  # the longest labels fit
    figure.legend(handles, labels, loc="outside lower center", ncols=columns, fontsize="small", frameon=False)
    if lanes is not None:
        figure.draw_without_rendering()  # the lanes' widths in points follow the laid-out axes
        lanes.set_linewidth([_width_pt(ax, line, width_m) for line, width_m in scene.lanes_m])
    return figure


def run_scene(config: Config) -> Scene:
    """Return the scene of a run from its config alone, without matplotlib and without starting SUMO.

    What ``cvfl view`` draws the rounds on. A SUMO world's scene has no traffic: that moves with the rounds.
    """
    from types import SimpleNamespace

    from cvfl.world.sumo.setup import sumo_cells, sumo_scenario

    if not uses_sumo(config):
        params = world_params(config)
        return _emulated_scene(config, params.freeway, params.parking_lot)
    bounds_m = None
    if config.world.fcd:
        from cvfl.world.sumo.trace import FcdTrace

        bounds_m = FcdTrace(Path(config.world.fcd), config.world.sumo_warmup_s).bounds_m
    cells, radius_m = sumo_cells(config, sumo_scenario(config, bounds_m))
    # the attributes of a SumoWorld that _sumo_scene reads
    cell_world = SimpleNamespace(gnodebs_m=cells, cell_radius_m=radius_m, trace=SimpleNamespace(bounds_m=bounds_m))
    return _sumo_scene(config, cell_world, None)


def _emulated_scene(config: Config, freeway: FreewayParams, lot: ParkingLotParams) -> Scene:
    """Return the scene of the emulated worlds: the freeway's lanes, or the parking lot beside the gNodeB."""
    gnodeb = np.array([[freeway.bs_position_m, freeway.bs_offset_m]])
    if config.run.scenario == "parking-lot":
        box = (
            lot.centre_x_m - lot.lot_length_m / 2,
            lot.centre_y_m - lot.lot_width_m / 2,
            lot.centre_x_m + lot.lot_length_m / 2,
            lot.centre_y_m + lot.lot_width_m / 2,
        )
        # the lot lies deep inside a cell of radius road_length_m / 2: coverage is not drawn
        return Scene(
            box, [], f"parking lot ({lot.lot_length_m:.0f} m × {lot.lot_width_m:.0f} m)", gnodeb, None, lot_m=box
        )
    length = freeway.road_length_m
    lanes = [
        (np.array([[0.0, y], [length, y]]), freeway.lane_width_m) for y in lane_y_m(np.arange(freeway.n_lanes), freeway)
    ]
    width = freeway.n_lanes * freeway.lane_width_m
    return Scene(
        (0.0, 0.0, length, width),
        lanes,
        f"freeway, {freeway.lanes_per_direction} + {freeway.lanes_per_direction} lanes "
        f"({length:.0f} m × {width:.0f} m)",
        gnodeb,
        length / 2,
    )


def _sumo_scene(config: Config, world, traffic: tuple[np.ndarray, np.ndarray] | None) -> Scene:
    """Return the scene of a SUMO world: its network's lanes and bounding box (an FCD trace: the trace's box)."""
    net = _sumo_net_path(config)
    lanes: list[tuple[np.ndarray, float]] = []
    box: tuple[float, float, float, float]
    if net is None:
        x0, y0, x1, y1 = (float(v) for v in world.trace.bounds_m)
        box = (x0, y0, x1, y1)
        label = "road (FCD trace's extent)"
    else:
        import sumolib

        for edge in sumolib.net.readNet(str(net)).getEdges(withInternal=False):
            lanes += [(np.asarray(lane.getShape(), dtype=float), float(lane.getWidth())) for lane in edge.getLanes()]
        if not lanes:
            raise ConfigError(f"the SUMO network {str(net)!r} of this run has no lanes")
        edges = np.concatenate([_lane_edges(line, width) for line, width in lanes])
        low, high = edges.min(axis=0), edges.max(axis=0)
        box = (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
        label = f"SUMO road network ({box[2] - box[0]:.0f} m × {box[3] - box[1]:.0f} m)"
    return Scene(box, lanes, label, world.gnodebs_m, world.cell_radius_m, traffic_m=traffic)


def _lane_edges(line: np.ndarray, width_m: float) -> np.ndarray:
    """Return the corners of a lane's surface, ``width_m`` wide about its centre ``line`` (SUMO gives centres)."""
    step = np.diff(line, axis=0)
    normal = np.stack([-step[:, 1], step[:, 0]], axis=1) / np.maximum(np.hypot(*step.T), 1e-9)[:, None]
    half = normal * width_m / 2
    return np.concatenate([line[:-1] + half, line[:-1] - half, line[1:] + half, line[1:] - half])


def _sumo_net_path(config: Config) -> Path | None:
    """Return the ``.net.xml`` the run's SUMO world drives on, None for an FCD trace (it has no network).

    The precedence is :func:`cvfl.world.sumo.setup.make_sumo_world`'s; the
    bundled scenarios come from its cache, built when the world was.
    """
    import sumolib

    from cvfl.world.sumo.scenarios import city_scenario, freeway_scenario

    w, run = config.world, config.run
    if w.fcd:
        return None
    if w.sumo_config:
        sumocfg = Path(w.sumo_config)
    elif run.scenario == "sumo-city":
        sumocfg = city_scenario(seed=run.seed).config_path
    else:
        sumocfg = freeway_scenario(
            FreewayParams(road_length_m=w.road_length_m, bs_position_m=w.road_length_m / 2)
        ).config_path
    nets = [item.value for item in sumolib.xml.parse_fast(str(sumocfg), "net-file", ["value"])]
    if not nets:
        raise ConfigError(f"{str(sumocfg)!r} names no <net-file>: no road to draw")
    return sumocfg.parent / nets[0]


def _view_box(scene: Scene, x: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float]:
    """Return (x0, y0, x1, y1) holding the road, the drawn FL vehicles and the gNodeBs (at least 1 m each way)."""
    xs = np.concatenate([[scene.road_m[0], scene.road_m[2]], x[np.isfinite(x)], scene.gnodebs_m[:, 0]])
    ys = np.concatenate([[scene.road_m[1], scene.road_m[3]], y[np.isfinite(y)], scene.gnodebs_m[:, 1]])
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half_x, half_y = max((x1 - x0) / 2, 0.5), max((y1 - y0) / 2, 0.5)
    return float(cx - half_x), float(cy - half_y), float(cx + half_x), float(cy + half_y)


def _layout(width_m: float, height_m: float) -> tuple[tuple[float, float], float]:
    """Return the plot area (width, height) in inches for a view of ``width_m`` × ``height_m``, and its stretch.

    The view is fitted into ``MAX_AXES_IN`` at its true aspect; a side shorter
    than ``MIN_AXES_IN`` is lengthened, which stretches it: ``stretch`` is how
    many times a metre of y is drawn longer than a metre of x (1: true aspect).
    """
    room_in = 2 * PAD_IN  # kept free around the view, at each axis' own scale
    scale = min((MAX_AXES_IN[0] - room_in) / width_m, (MAX_AXES_IN[1] - room_in) / height_m)  # inches per metre
    width_in = max(width_m * scale + room_in, MIN_AXES_IN[0])
    height_in = max(height_m * scale + room_in, MIN_AXES_IN[1])
    stretch = ((height_in - room_in) / height_m) / ((width_in - room_in) / width_m)
    return (width_in, height_in), float(stretch)


def _width_pt(ax, line: np.ndarray, width_m: float) -> float:
    """Return 90 % of ``width_m`` across ``line`` in points on ``ax`` (its surface, the gaps its markings), ≥ 1.2."""
    a, b = ax.transData.transform(line[[0, -1]])
    along_x = abs(b[0] - a[0]) >= abs(b[1] - a[1])
    origin, step = ax.transData.transform([(0.0, 0.0), (0.0, width_m) if along_x else (width_m, 0.0)])
    pixels = abs((step - origin)[1 if along_x else 0])
    return max(0.9 * pixels * 72.0 / ax.figure.dpi, MIN_LANE_PT)
