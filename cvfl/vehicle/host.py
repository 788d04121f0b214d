"""Many vehicles in one process (``cvfl-vehicle --vehicle-ids 0-99``).

Each vehicle keeps everything that makes it a vehicle on the wire: its own id (and
certificate), its own MEC session and its own V2V endpoint. What the process
shares is what costs memory and start-up time but says nothing about identity:
the torch import, the data set and the partition every vehicle derives from the
run's seed (:class:`SharedData`). They also take turns computing: the vehicles of one
process train and evaluate one at a time. Threads computing together would only contend
for the interpreter; a process computes on about one core either way. The global model of a round is downloaded once per process
(:class:`ModelCache`), as a host's cache would. The server cannot tell a hosted vehicle from a
vehicle process.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence

import numpy as np

from cvfl.common.config import Config
from cvfl.common.errors import CvflError
from cvfl.common.population import VehicleData, make_population
from cvfl.common.task import load_task

log = logging.getLogger("cvfl.vehicle")


def parse_vehicle_ids(text: str) -> tuple[int, ...]:
    """Return the ids of ``text``: comma-separated ids and inclusive ranges, a range with an optional step,
    e.g. ``"0-99"``, ``"0,3,5-7"`` or ``"1-29/2"`` (1, 3, …, 29)."""
    ids: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        span, slash, step_text = part.partition("/")
        low, dash, high = span.partition("-")
        if not low.isdigit() or (dash and not high.isdigit()) or (slash and not (dash and step_text.isdigit())):
            raise CvflError(f"--vehicle-ids takes ids and ranges like 0-99, 0,3,5-7 or 1-29/2; {part!r} is none of them")
        first, last, step = int(low), int(high) if dash else int(low), int(step_text) if slash else 1
        if last < first:
            raise CvflError(f"--vehicle-ids range {part!r} runs backwards")
        if step < 1:
            raise CvflError(f"--vehicle-ids range {part!r} needs a step of at least 1")
        ids.extend(range(first, last + 1, step))
    if len(set(ids)) != len(ids):
        raise CvflError(f"--vehicle-ids {text!r} names a vehicle twice")
    return tuple(ids)


class ModelCache:
    """The global models of the current rounds, downloaded once for all the vehicles of this process.

    The first vehicle to need (round, version) fetches it over its own session; the
    others wait for it and share the same read-only array. A failed fetch is not
    cached: the next vehicle fetches for itself.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._models: dict[tuple[int, int], np.ndarray] = {}
        self._fetching: dict[tuple[int, int], threading.Lock] = {}

    def get(self, round_index: int, version: int, fetch: Callable[[], np.ndarray]) -> np.ndarray:
        """Return model ``version`` of ``round_index``, calling ``fetch()`` unless a vehicle here already did."""
        key = (round_index, version)
        with self._lock:
            if key in self._models:
                return self._models[key]
            gate = self._fetching.setdefault(key, threading.Lock())
        with gate:  # one vehicle downloads; the others of this round wait for it
            with self._lock:
                if key in self._models:
                    return self._models[key]
            params = fetch()
            params.flags.writeable = False  # shared: a vehicle that wrote into it would change its neighbours'
            with self._lock:
                # a slow vehicle may still train on the previous round's model: keep two rounds
                self._models = {k: v for k, v in self._models.items() if k[0] >= round_index - 1}
                self._fetching = {k: v for k, v in self._fetching.items() if k[0] >= round_index - 1}
                self._models[key] = params
            return params


class SharedData:
    """The task and the partition, loaded once for the ``expected`` vehicles of this process, and the models
    they download (:class:`ModelCache`).

    Every vehicle takes its own samples; once all have, the data set itself is
    dropped (a task with ``release``), as a single vehicle process does.
    """

    def __init__(self, expected: int = 1) -> None:
        self.expected = expected
        self.models = ModelCache()
        self.compute = threading.Lock()  # training and evaluation, one vehicle at a time
        self._lock = threading.Lock()
        self._key: str | None = None
        self._task = None
        self._vehicles: tuple[VehicleData, ...] = ()
        self._taken: set[int] = set()

    def take(self, config: Config, key: str, vehicle_id: int, make: Callable):
        """Return (task, ``make(task, data)``) for vehicle ``vehicle_id`` of the run whose resolved configuration
        is ``key``; ``make`` copies the vehicle's samples out of the data set (it runs before the set is dropped)."""
        with self._lock:
            if key != self._key:  # the first vehicle (or another run): load what the config names
                self._task = load_task(config)
                self._vehicles = make_population(config, self._task).vehicles
                self._key, self._taken = key, set()
            made = make(self._task, self._vehicles[vehicle_id])
            self._taken.add(vehicle_id)
            if len(self._taken) >= self.expected and hasattr(self._task, "release"):
                self._task.release()  # the agents hold their own samples; the whole data set need not stay in memory
            return self._task, made


def run_all(vehicles: Sequence[int], run_one: Callable[[int], None]) -> dict[int, BaseException]:
    """Run ``run_one(id)`` for every id in a thread of its own; return the failures by vehicle id.

    One vehicle failing (its server refused it, its certificate was revoked) stops only that vehicle.
    """
    failures: dict[int, BaseException] = {}

    def target(vehicle_id: int) -> None:
        try:
            run_one(vehicle_id)
        except BaseException as exc:  # noqa: BLE001 — reported per vehicle below, never lost in a thread
            failures[vehicle_id] = exc

    threads = [threading.Thread(target=target, args=(k,), name=f"vehicle-{k}", daemon=True) for k in vehicles]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return failures
