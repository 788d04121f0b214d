"""Vehicle placement and mobility of the emulated world (pure numpy, no I/O).

Two scenarios of the paper (§V):

- ``freeway``: 6 lanes, 3 per direction, over the gNodeB's coverage D = 2 km;
  positions by a spatial Poisson process per lane (3GPP TR 36.885: mean gap
  2.5 s × lane speed), speeds truncated Gaussian within (60, 80), (80, 100),
  (100, 120) km/h per lane;
- ``parking-lot``: every vehicle parked (velocity 0) in a lot beside the gNodeB.

Coordinates: x runs along the road on [0, road_length_m]; y across it, measured
from the outer edge of the +x carriageway. Lanes ``0 .. P-1`` drive towards +x,
lanes ``P .. 2P-1`` towards -x (P = ``lanes_per_direction``); lane ``l`` has the
speed bounds ``lane_speed_bounds_kmh[l % P]``. Lanes are laid out slow to fast
from each outer edge towards the median, so with the defaults the lane centres
are y = 2, 6, 10 m (lanes 0, 1, 2) and y = 22, 18, 14 m (lanes 3, 4, 5), as in
the authors' code. The gNodeB stands at (bs_position_m, bs_offset_m) = (1000, 25).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "FreewayParams",
    "ParkingLotParams",
    "Placement",
    "PARKED_LANE",
    "kmh_to_mps",
    "lane_mean_speed_mps",
    "lane_intensity_per_m",
    "freeway_density_per_m",
    "lane_y_m",
    "drop_freeway",
    "drop_parking_lot",
    "advance",
]

KMH_PER_MPS = 3.6
# Lane index given to parked vehicles.
PARKED_LANE = -1


def kmh_to_mps(speed_kmh: ArrayLike) -> np.ndarray:
    """Return a speed in m/s from a speed in km/h."""
    return np.asarray(speed_kmh, dtype=float) / KMH_PER_MPS


def _require_finite(owner: str, name: str, value: object) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{owner}.{name} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class FreewayParams:
    """Geometry and traffic of the freeway scenario; defaults are the paper's values.

    Attributes
    ----------
    road_length_m : float
        Length D of the road inside the gNodeB's coverage (coverage diameter).
        Paper §V and authors' code: 2000 m.
    bs_position_m : float
        x of the gNodeB. Authors' code: 1000 m (mid-road).
    bs_offset_m : float
        y of the gNodeB, measured like the lanes from the outer edge of the +x
        carriageway. Authors' code: 25 m, i.e. 1 m beyond the far edge of the
        24 m wide road.
    lane_width_m : float
        Lane width. Liang 2017 / TR 36.885: 4 m.
    lanes_per_direction : int
        Lanes per direction. Paper: 3 (6 in total).
    lane_speed_bounds_kmh : tuple of (float, float)
        Truncation bounds of the speed per lane, slow lane first. Paper §V:
        (60, 80), (80, 100), (100, 120) km/h.
    speed_std_kmh : float
        Standard deviation of the Gaussian before truncation; its mean is the
        middle of the lane's bounds. The paper does not give it: 5 km/h puts the
        bounds at ±2σ for the paper's 20 km/h wide bands (cvfl's choice).
    mean_gap_s : float
        Mean time gap between consecutive vehicles of a lane, so the mean
        spacing is mean_gap_s × lane mean speed. TR 36.885 freeway: 2.5 s.
    """

    road_length_m: float = 2000.0  # paper §V, authors' code
    bs_position_m: float = 1000.0  # authors' code
    bs_offset_m: float = 25.0  # authors' code: gNodeB at y = 25 m
    lane_width_m: float = 4.0  # Liang 2017, TR 36.885
    lanes_per_direction: int = 3  # paper §V
    lane_speed_bounds_kmh: tuple[tuple[float, float], ...] = ((60.0, 80.0), (80.0, 100.0), (100.0, 120.0))  # paper §V
    speed_std_kmh: float = 5.0  # cvfl's choice; the paper is silent
    mean_gap_s: float = 2.5  # TR 36.885 freeway

    def __post_init__(self) -> None:
        owner = "FreewayParams"
        for name in ("road_length_m", "lane_width_m", "speed_std_kmh", "mean_gap_s"):
            if _require_finite(owner, name, getattr(self, name)) <= 0:
                raise ValueError(f"{owner}.{name} must be > 0, got {getattr(self, name)!r}")
        _require_finite(owner, "bs_offset_m", self.bs_offset_m)
        position = _require_finite(owner, "bs_position_m", self.bs_position_m)
        if not 0.0 <= position <= self.road_length_m:
            raise ValueError(f"{owner}.bs_position_m must lie on the road [0, {self.road_length_m}], got {position!r}")
        lanes = self.lanes_per_direction
        if not isinstance(lanes, int) or isinstance(lanes, bool) or lanes < 1:
            raise ValueError(f"{owner}.lanes_per_direction must be an integer >= 1, got {lanes!r}")
        if len(self.lane_speed_bounds_kmh) != lanes:
            raise ValueError(
                f"{owner}.lane_speed_bounds_kmh needs one (low, high) pair per lane "
                f"({lanes}), got {self.lane_speed_bounds_kmh!r}"
            )
        for bounds in self.lane_speed_bounds_kmh:
            if len(bounds) != 2:
                raise ValueError(f"{owner}.lane_speed_bounds_kmh entries must be (low, high), got {bounds!r}")
            low = _require_finite(owner, "lane_speed_bounds_kmh", bounds[0])
            high = _require_finite(owner, "lane_speed_bounds_kmh", bounds[1])
            if not 0.0 < low < high:
                raise ValueError(f"{owner}.lane_speed_bounds_kmh entries need 0 < low < high, got {bounds!r}")

    @property
    def n_lanes(self) -> int:
        """Total number of lanes, both directions."""
        return 2 * self.lanes_per_direction


@dataclass(frozen=True)
class ParkingLotParams:
    """Geometry of the parking-lot scenario: a rectangle beside the gNodeB.

    The paper's parking lot sets every velocity to 0 and ignores the LLT; it
    gives no geometry. cvfl's choice: a 200 m × 100 m lot whose long side runs
    along the road, centred on the gNodeB's x (1000 m) with its near long edge
    at the gNodeB's y (25 m), so the gNodeB stands at the middle of that edge.
    Its diagonal, 223.6 m, is below the 300 m V2V range, so every pair of parked
    vehicles can talk (``WorldParams`` checks this) and V2I distances stay
    below 142 m.

    Attributes
    ----------
    lot_length_m : float
        Extent along x.
    lot_width_m : float
        Extent along y.
    centre_x_m, centre_y_m : float
        Centre of the lot in the freeway's coordinates.
    """

    lot_length_m: float = 200.0  # cvfl's choice; the paper is silent
    lot_width_m: float = 100.0  # cvfl's choice; the paper is silent
    centre_x_m: float = 1000.0  # the gNodeB's x (FreewayParams.bs_position_m)
    centre_y_m: float = 75.0  # the gNodeB's y (25 m) + half the lot's width

    def __post_init__(self) -> None:
        owner = "ParkingLotParams"
        for name in ("lot_length_m", "lot_width_m"):
            if _require_finite(owner, name, getattr(self, name)) <= 0:
                raise ValueError(f"{owner}.{name} must be > 0, got {getattr(self, name)!r}")
        _require_finite(owner, "centre_x_m", self.centre_x_m)
        _require_finite(owner, "centre_y_m", self.centre_y_m)

    @property
    def diagonal_m(self) -> float:
        """Largest distance between two points of the lot."""
        return math.hypot(self.lot_length_m, self.lot_width_m)


def _read_only(values: ArrayLike, dtype: type) -> np.ndarray:
    array: np.ndarray = np.array(values, dtype=dtype, copy=True)
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class Placement:
    """Positions, lanes and velocities of K vehicles at one instant (read-only arrays).

    Attributes
    ----------
    x_m : numpy.ndarray, shape (K,)
        Position along the road.
    y_m : numpy.ndarray, shape (K,)
        Position across the road (lane centre, or inside the parking lot).
    lane : numpy.ndarray of int, shape (K,)
        Lane index; ``PARKED_LANE`` (-1) for parked vehicles.
    velocity_mps : numpy.ndarray, shape (K,)
        Velocity along x, signed: > 0 on lanes 0..P-1, < 0 on lanes P..2P-1.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    lane: np.ndarray
    velocity_mps: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_m", _read_only(self.x_m, float))
        object.__setattr__(self, "y_m", _read_only(self.y_m, float))
        object.__setattr__(self, "lane", _read_only(self.lane, np.int64))
        object.__setattr__(self, "velocity_mps", _read_only(self.velocity_mps, float))
        if self.x_m.ndim != 1:
            raise ValueError(f"Placement.x_m must be 1-D, got shape {self.x_m.shape}")
        for name in ("y_m", "lane", "velocity_mps"):
            shape = getattr(self, name).shape
            if shape != self.x_m.shape:
                raise ValueError(f"Placement.{name} has shape {shape}, x_m has {self.x_m.shape}")

    @property
    def n_vehicles(self) -> int:
        """Number of vehicles K."""
        return int(self.x_m.shape[0])


def lane_mean_speed_mps(params: FreewayParams) -> np.ndarray:
    """Return the mean speed of each of the 2P lanes in m/s, shape (2P,).

    The Gaussian is centred between the lane's bounds and truncated
    symmetrically, so its mean is the middle of the bounds.
    """
    bounds_kmh = np.asarray(params.lane_speed_bounds_kmh, dtype=float)
    per_direction_mps = kmh_to_mps(bounds_kmh.mean(axis=1))
    return np.concatenate([per_direction_mps, per_direction_mps])


def lane_intensity_per_m(params: FreewayParams) -> np.ndarray:
    """Return the Poisson intensity of each lane in vehicles per metre, shape (2P,).

    TR 36.885 freeway: mean spacing = mean gap (2.5 s) × lane mean speed.
    """
    # TR 36.885, spatial Poisson intensity = 1 / (mean gap × mean speed)
    return 1.0 / (params.mean_gap_s * lane_mean_speed_mps(params))


def freeway_density_per_m(params: FreewayParams) -> float:
    """Return the vehicle density of the freeway in vehicles per metre, all lanes summed.

    With the defaults 0.0993 /m, i.e. about 199 vehicles expected on 2 km; a
    benchmark with K vehicles keeps this density on a road of K / density metres.
    """
    return float(lane_intensity_per_m(params).sum())


def lane_y_m(lane: ArrayLike, params: FreewayParams) -> np.ndarray:
    """Return the y of each lane's centre in metres (slow lanes at the outer edges)."""
    lane_index = np.asarray(lane, dtype=np.int64)
    per_direction = params.lanes_per_direction
    if np.any((lane_index < 0) | (lane_index >= 2 * per_direction)):
        bad = lane_index[(lane_index < 0) | (lane_index >= 2 * per_direction)].ravel()[0]
        raise ValueError(f"lane must be in [0, {2 * per_direction}), got {bad!r}")
    # -x lanes are mirrored: lane P sits at the far outer edge, lane 2P-1 at the median
    slot = np.where(lane_index < per_direction, lane_index, 3 * per_direction - 1 - lane_index)
    return params.lane_width_m * (slot + 0.5)


def _check_count(n_vehicles: int) -> int:
    if isinstance(n_vehicles, bool) or not isinstance(n_vehicles, (int, np.integer)) or n_vehicles < 0:
        raise ValueError(f"n_vehicles must be an integer >= 0, got {n_vehicles!r}")
    return int(n_vehicles)


def drop_freeway(rng: np.random.Generator, n_vehicles: int, params: FreewayParams) -> Placement:
    """Return n_vehicles dropped on the freeway.

    A spatial Poisson process per lane conditioned on its total count: each
    vehicle picks a lane with probability proportional to the lane's intensity
    (:func:`lane_intensity_per_m`) and a position uniform on [0, road_length_m).
    Speeds follow a Gaussian centred between the lane's bounds with standard
    deviation ``speed_std_kmh``, truly truncated to the bounds (not clipped);
    the sign of the velocity is the lane's direction.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness; the result depends only on its state.
    n_vehicles : int
        Number K of vehicles to drop.
    params : FreewayParams
        Road geometry and traffic.
    """
    count = _check_count(n_vehicles)
    if count == 0:
        empty = np.zeros(0)
        return Placement(x_m=empty, y_m=empty, lane=np.zeros(0, dtype=np.int64), velocity_mps=empty)
    intensity_per_m = lane_intensity_per_m(params)
    lane = rng.choice(params.n_lanes, size=count, p=intensity_per_m / intensity_per_m.sum())
    x_m = rng.uniform(0.0, params.road_length_m, size=count)

    per_direction = params.lanes_per_direction
    bounds_mps = kmh_to_mps(np.asarray(params.lane_speed_bounds_kmh, dtype=float))[lane % per_direction]
    low_mps, high_mps = bounds_mps[:, 0], bounds_mps[:, 1]
    mean_mps = 0.5 * (low_mps + high_mps)
    std_mps = float(kmh_to_mps(params.speed_std_kmh))
    # truncated Gaussian speed (paper §V), bounds in standard units; scipy.stats imported here, not with the module
    # (about a second): a vehicle that loads an algorithm's head tier reads these types and never draws a speed
    from scipy.stats import truncnorm

    speed_mps = truncnorm.rvs(
        (low_mps - mean_mps) / std_mps,
        (high_mps - mean_mps) / std_mps,
        loc=mean_mps,
        scale=std_mps,
        size=count,
        random_state=rng,
    )
    # Guard the float round-off of the standardisation, never a clip of real mass.
    speed_mps = np.minimum(np.maximum(speed_mps, low_mps), high_mps)
    direction = np.where(lane < per_direction, 1.0, -1.0)
    return Placement(
        x_m=x_m,
        y_m=lane_y_m(lane, params),
        lane=lane,
        velocity_mps=direction * speed_mps,
    )


def drop_parking_lot(rng: np.random.Generator, n_vehicles: int, params: ParkingLotParams) -> Placement:
    """Return n_vehicles parked uniformly at random in the lot, all velocities 0."""
    count = _check_count(n_vehicles)
    x_m = params.centre_x_m + rng.uniform(-0.5, 0.5, size=count) * params.lot_length_m
    y_m = params.centre_y_m + rng.uniform(-0.5, 0.5, size=count) * params.lot_width_m
    return Placement(
        x_m=x_m,
        y_m=y_m,
        lane=np.full(count, PARKED_LANE, dtype=np.int64),
        velocity_mps=np.zeros(count),
    )


def advance(placement: Placement, elapsed_s: float, road_length_m: float) -> Placement:
    """Return the placement after ``elapsed_s`` seconds of constant-velocity driving.

    A vehicle leaving the coverage [0, road_length_m) re-enters at the other end
    (the road wraps around), keeping its lane and velocity; this holds the
    number of vehicles in the cell constant. Parked vehicles do not move.
    """
    if not (isinstance(elapsed_s, (int, float, np.floating)) and math.isfinite(elapsed_s) and elapsed_s >= 0):
        raise ValueError(f"elapsed_s must be a finite number >= 0, got {elapsed_s!r}")
    if not road_length_m > 0:
        raise ValueError(f"road_length_m must be > 0, got {road_length_m!r}")
    moving = placement.velocity_mps != 0
    wrapped_m = np.mod(placement.x_m + placement.velocity_mps * elapsed_s, road_length_m)
    # np.mod of a tiny negative number can round up to road_length_m itself
    wrapped_m = np.where(wrapped_m >= road_length_m, 0.0, wrapped_m)
    return Placement(
        x_m=np.where(moving, wrapped_m, placement.x_m),
        y_m=placement.y_m,
        lane=placement.lane,
        velocity_mps=placement.velocity_mps,
    )
