"""From a run's configuration to its SUMO world: which trace, which gNodeBs, which cell radius.

``world.mobility = "sumo"`` or a ``sumo-*`` scenario selects SUMO mobility. The
trace is, in order of precedence: ``world.fcd`` (a recorded FCD trace replayed
with sumolib), ``world.sumo_config`` (the user's own network and demand), else
the bundled scenario (``sumo-city``, or ``sumo-freeway`` for any other
scenario), generated at first use (:mod:`cvfl.world.sumo.scenarios`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cvfl.core.config import Config
from cvfl.core.errors import ConfigError
from cvfl.world.analytic import WorldParams
from cvfl.world.mobility import FreewayParams
from cvfl.world.sumo.scenarios import SUMO_SCENARIOS, Scenario, city_scenario, freeway_scenario, sumo_home

__all__ = ["uses_sumo", "parse_gnodebs", "sumo_scenario", "sumo_cells", "make_sumo_world"]


def uses_sumo(config: Config) -> bool:
    """Return whether the run's vehicles move on a SUMO trace."""
    w = config.world
    return w.mobility == "sumo" or config.run.scenario in SUMO_SCENARIOS or bool(w.sumo_config or w.fcd)


def parse_gnodebs(text: str) -> np.ndarray:
    """Return the (C, 2) gNodeB positions of ``world.gnodebs`` ("x,y; x,y"); ConfigError if malformed."""
    cells = []
    for item in filter(None, (part.strip() for part in text.split(";"))):
        try:
            x, y = (float(v) for v in item.split(","))
        except ValueError:
            raise ConfigError(
                f"world.gnodebs = {text!r}: expected 'x,y; x,y' in metres, e.g. '500,500; 1500,500'"
            ) from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise ConfigError(f"world.gnodebs = {text!r}: positions must be finite")
        cells.append((x, y))
    return np.asarray(cells, dtype=float).reshape(-1, 2)


def _user_scenario(path: str) -> Scenario:
    """Return the user's .sumocfg with one gNodeB at its network's centre, covering its bounding box."""
    import sumolib

    config_path = Path(path)
    if not config_path.is_file():
        raise ConfigError(f"world.sumo_config {path!r} does not exist")
    nets = [value for value in sumolib.xml.parse_fast(str(config_path), "net-file", ["value"])]
    if not nets:
        raise ConfigError(f"world.sumo_config {path!r} names no <net-file>")
    net_path = config_path.parent / nets[0].value
    try:
        x0, y0, x1, y1 = sumolib.net.readNet(str(net_path)).getBoundary()
    except Exception as exc:  # sumolib's parse errors: one line
        raise ConfigError(f"world.sumo_config {path!r}: cannot read its network {str(net_path)!r}: {exc}") from None
    return Scenario(
        "sumo-config", config_path, (((x0 + x1) / 2, (y0 + y1) / 2),), float(np.hypot(x1 - x0, y1 - y0) / 2), 0.0
    )


def sumo_scenario(config: Config, fcd_bounds_m: tuple[float, float, float, float] | None = None) -> Scenario:
    """Return the SUMO scenario of ``config``: its ``.sumocfg`` (or FCD trace), default gNodeBs and cell radius.

    SUMO is not started; a bundled scenario is generated at first use. An FCD trace's scenario is its bounding
    box ``fcd_bounds_m`` (x0, y0, x1, y1): read from the trace when not given.
    """
    w, run = config.world, config.run
    if w.fcd:
        if fcd_bounds_m is None:
            from cvfl.world.sumo.trace import FcdTrace

            fcd_bounds_m = FcdTrace(Path(w.fcd), w.sumo_warmup_s).bounds_m
        x0, y0, x1, y1 = fcd_bounds_m
        return Scenario(
            "fcd", Path(w.fcd), (((x0 + x1) / 2, (y0 + y1) / 2),), float(np.hypot(x1 - x0, y1 - y0) / 2) or 1.0, 0.0
        )
    if w.sumo_config:
        return _user_scenario(w.sumo_config)
    if run.scenario == "sumo-city":
        return city_scenario(seed=run.seed)
    return freeway_scenario(FreewayParams(road_length_m=w.road_length_m, bs_position_m=w.road_length_m / 2))


def sumo_cells(config: Config, scenario: Scenario) -> tuple[np.ndarray, float]:
    """Return the (C, 2) gNodeB positions and the cell radius of a SUMO run: ``world.gnodebs`` and
    ``world.cell_radius_m`` where given, else ``scenario``'s."""
    w = config.world
    cells = parse_gnodebs(w.gnodebs) if w.gnodebs else np.asarray(scenario.gnodebs_m, dtype=float)
    if len(cells) == 0:
        raise ConfigError(f"world.gnodebs = {w.gnodebs!r} names no gNodeB")
    return cells, float(w.cell_radius_m or scenario.cell_radius_m)


def make_sumo_world(config: Config, params: WorldParams):
    """Return the :class:`~cvfl.world.sumo.world.SumoWorld` of ``config`` (SUMO started, warm-up done)."""
    from cvfl.world.sumo.trace import FcdTrace, LiveSumo, Trace
    from cvfl.world.sumo.world import SumoWorld

    w, run = config.world, config.run
    if run.scenario == "parking-lot":
        raise ConfigError(
            "run.scenario = 'parking-lot' has no traffic: SUMO mobility needs a road "
            "(sumo-freeway, sumo-city, world.sumo_config or world.fcd)"
        )
    sumo_home()  # one line naming `pip install cvfl[sumo]` when SUMO is missing
    trace: Trace
    if w.fcd:
        trace = FcdTrace(Path(w.fcd), w.sumo_warmup_s)
        scenario = sumo_scenario(config, trace.bounds_m)
    else:
        scenario = sumo_scenario(config)
        trace = LiveSumo(scenario.config_path, run.seed, w.sumo_step_s, w.sumo_warmup_s or scenario.warmup_s)
    cells, radius_m = sumo_cells(config, scenario)
    world = SumoWorld(
        params,
        trace,
        run.vehicles,
        run.seed,
        cells,
        radius_m,
        w.sumo_horizon_s,
        handover=config.radio.handover,
        backhaul_delay_s=config.radio.backhaul_delay_s,
        round_deadline_s=config.radio.round_deadline_s or None,
    )
    try:
        world.placement(0)  # draws the fleet now: too few vehicles fails before any training
        world.look_ahead()  # start-up, like the warm-up: later rounds step SUMO only by their own length
        return world
    except ValueError as exc:
        trace.close()
        raise ConfigError(str(exc)) from None
