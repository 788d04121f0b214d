"""The road a run's rounds are drawn on, as JSON for the page: ``cvfl plot-round``'s scene, from ``config.toml``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cvfl.core.config import load_config
from cvfl.report.round_plot import run_scene


def _points(array: np.ndarray) -> list[list[float]]:
    return [[round(float(x), 2), round(float(y), 2)] for x, y in np.asarray(array, dtype=float).reshape(-1, 2)]


def scene_json(directory: str | Path, config_text: str | None = None) -> dict:
    """Return the scene of the run in ``directory`` and what the page says of the run (rounds, vehicles, RBs).

    ``config_text`` is the ``config.toml`` the caller read (the cache's key); the file is loaded again by
    :func:`~cvfl.core.config.load_config`, which checks it.
    """
    directory = Path(directory)
    config = load_config(directory / "config.toml")
    scene = run_scene(config)
    return {
        "road_m": [float(v) for v in scene.road_m],
        "road_label": scene.road_label,
        "lanes": [{"points": _points(line), "width_m": float(width)} for line, width in scene.lanes_m],
        "gnodebs_m": _points(scene.gnodebs_m),
        "cell_radius_m": scene.cell_radius_m,
        "lot_m": list(scene.lot_m) if scene.lot_m is not None else None,
        "run": {
            "name": directory.resolve().name,
            "rounds": config.run.rounds,
            "vehicles": config.run.vehicles,
            "algorithm": config.run.algorithm,
            "scenario": config.run.scenario,
            "dataset": config.run.dataset,
            "shift": config.run.shift,
            "resource_blocks": config.radio.resource_blocks,
            "clustering_round": config.clustering.round,
        },
    }
