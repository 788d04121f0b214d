"""The world a run's configuration describes: the analytic freeway or parking lot, or SUMO's traffic."""

from __future__ import annotations

from cvfl.core.config import Config
from cvfl.world.analytic import AnalyticWorld, WorldParams
from cvfl.world.base import World
from cvfl.world.channel import RadioParams
from cvfl.world.mobility import FreewayParams
from cvfl.world.sumo.setup import make_sumo_world, uses_sumo


def make_world(config: Config) -> World:
    """Return the emulated world the config describes (a SUMO-driven one for SUMO mobility)."""
    params = world_params(config)
    if uses_sumo(config):
        return make_sumo_world(config, params)
    return AnalyticWorld(params, config.run.vehicles, config.run.seed)


def world_params(config: Config) -> WorldParams:
    """Return the radio and geometry of the world the config describes (no world is built)."""
    sumo = uses_sumo(config)
    return WorldParams(
        scenario="freeway" if sumo else config.run.scenario,
        mobility="resample" if sumo else config.world.mobility,
        resource_blocks=config.radio.resource_blocks,
        v2v_bandwidth_hz=config.radio.rb_bandwidth_hz,
        radio=RadioParams(
            noise_dbm=config.radio.noise_dbm,
            tx_power_dbm=config.radio.tx_power_dbm,
            rb_bandwidth_hz=config.radio.rb_bandwidth_hz,
            v2v_range_m=config.world.v2v_range_m,
        ),
        freeway=FreewayParams(road_length_m=config.world.road_length_m, bs_position_m=config.world.road_length_m / 2),
    )
