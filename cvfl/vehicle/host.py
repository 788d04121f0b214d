"""Many vehicles in one process (``cvfl-vehicle --vehicle-ids 0-99``).

Each vehicle keeps everything that makes it a vehicle on the wire: its own id (and
certificate), its own MEC session and its own V2V endpoint. What the process
shares is what costs memory and start-up time but says nothing about identity:
the torch import, the data set and the partition every vehicle derives from the
run's seed (:class:`SharedData`). The vehicles are coroutines on the process's one event
loop (:mod:`cvfl.transport.aio`), which carries every vehicle's calls and serves every V2V
endpoint: a vehicle costs no thread of its own. They take turns computing, on one compute
thread beside the loop: vehicles computing together would only contend for the
interpreter, and a process computes on about one core either way. The global model of a
round is downloaded once per process (:class:`ModelCache`), as a host's cache would. The
server cannot tell a hosted vehicle from a vehicle process.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np
import torch

from cvfl.core.config import Config
from cvfl.core.errors import CvflError, ExitCode, error_for
from cvfl.learning.population import VehicleData, make_population
from cvfl.learning.task import Task, load_task

log = logging.getLogger("cvfl.vehicle")
T = TypeVar("T")


def parse_vehicle_ids(text: str) -> tuple[int, ...]:
    """Return the ids of ``text``: comma-separated ids and inclusive ranges, a range with an optional step,
    e.g. ``"0-99"``, ``"0,3,5-7"`` or ``"1-29/2"`` (1, 3, …, 29)."""
    ids: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        span, slash, step_text = part.partition("/")
        low, dash, high = span.partition("-")
        if not low.isdigit() or (dash and not high.isdigit()) or (slash and not (dash and step_text.isdigit())):
            raise CvflError(
                f"--vehicle-ids takes ids and ranges like 0-99, 0,3,5-7 or 1-29/2; {part!r} is none of them"
            )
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
    others await that download and share the same read-only array, all woken at once
    when it arrives. A failed fetch is not cached: the vehicle whose fetch it was hears
    why, and the others ask again (the first of them fetches for the rest). A download
    goes on when the vehicle that started it is cancelled. Used on the process's event
    loop only.
    """

    def __init__(self) -> None:
        self._models: dict[tuple[int, int], np.ndarray] = {}
        self._fetching: dict[tuple[int, int], _Download] = {}

    async def get(self, round_index: int, version: int, fetch: Callable[[], Awaitable[np.ndarray]]) -> np.ndarray:
        """Return model ``version`` of ``round_index``, awaiting ``fetch()`` unless a vehicle here already did."""
        key = (round_index, version)
        while key not in self._models:
            download = self._fetching.get(key)
            if download is None:
                download = self._fetching[key] = _Download(fetch)
                download.task = asyncio.ensure_future(self._download(key, download))
            await download.done.wait()  # each waiter waits on its own: one cancelled leaves the download be
            if download.failed is not None and (download.fetch is fetch or not isinstance(download.failed, Exception)):
                raise download.failed  # our own fetch failed (or the loop is stopping): the caller hears why
        return self._models[key]

    async def _download(self, key: tuple[int, int], download: _Download) -> None:
        try:
            params = await download.fetch()
            params.flags.writeable = False  # shared: a vehicle that wrote into it would change its neighbours'
            # a slow vehicle may still train on the previous round's model: keep two rounds
            self._models = {k: v for k, v in self._models.items() if k[0] >= key[0] - 1}
            self._models[key] = params
        except BaseException as exc:  # noqa: BLE001 — handed to the vehicles that await the download
            download.failed = exc
        finally:
            del self._fetching[key]
            download.done.set()


class _Download:
    """A model download under way: whose fetch it is, and how it ended (``failed``) once ``done`` is set."""

    def __init__(self, fetch: Callable[[], Awaitable[np.ndarray]]) -> None:
        self.fetch = fetch
        self.done = asyncio.Event()
        self.failed: BaseException | None = None
        self.task: asyncio.Task | None = None  # held here: the event loop keeps only a weak reference to it


class Compute:
    """The vehicles' computing (training, evaluation, loading the data set), one piece of work at a time on one thread
    beside the event loop that carries their calls.

    The loop learns of finished work a batch at a time: up to :data:`BATCH` short pieces
    that together took less than :data:`HOLD_S`, or what is done when the queue is empty.
    Each hand-over wakes the loop and moves the interpreter lock between the two threads,
    and in Step 1 a host has hundreds of evaluations queued (decisions #114); a piece as
    long as a training hands its result back at once. A waiter that is cancelled only
    loses its result.
    """

    BATCH = 16
    HOLD_S = 0.005  # results are held back while the work since the first of them is shorter (a training's is not)

    def __init__(self) -> None:
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cvfl-compute")
        self._lock = threading.Lock()
        self._queued: deque[tuple[Callable[[], Any], asyncio.Future]] = deque()
        self._working = False  # a drain of the queue is running on the compute thread

    async def run(self, work: Callable[[], T]) -> T:
        """Return ``work()``, computed on the compute thread after the work queued before it."""
        loop = asyncio.get_running_loop()
        result = loop.create_future()
        with self._lock:
            self._queued.append((work, result))
            start, self._working = not self._working, True
        if start:
            self._thread.submit(self._drain, loop)
        return await result

    def _drain(self, loop: asyncio.AbstractEventLoop) -> None:
        done: list[tuple[asyncio.Future, Any, BaseException | None]] = []
        held_since = 0.0
        while True:
            with self._lock:
                if not self._queued:
                    self._working = False
                    break
                work, result = self._queued.popleft()
            held_since = time.monotonic() if not done else held_since  # when the held work began
            try:
                done.append((result, work(), None))
            except BaseException as exc:  # noqa: BLE001 — it belongs to the vehicle that asked for the work
                done.append((result, None, exc))
            if len(done) >= self.BATCH or time.monotonic() - held_since >= self.HOLD_S:
                loop.call_soon_threadsafe(_settle, done)
                done = []
        if done:
            loop.call_soon_threadsafe(_settle, done)


def _settle(done: list[tuple[asyncio.Future, Any, BaseException | None]]) -> None:
    for result, value, exc in done:
        if result.cancelled():
            continue
        if exc is None:
            result.set_result(value)
        else:
            result.set_exception(exc)


class SharedData:
    """The task, the partition and the model, loaded once for the ``expected`` vehicles of this process, and the
    models they download (:class:`ModelCache`).

    Every vehicle takes its own samples; once all have, the data set itself is
    dropped (a task with ``release``), as a single vehicle process does. The vehicles
    train and evaluate one at a time (:class:`Compute`), each loading the parameters it
    needs first, so they share one model, as the vehicles of ``cvfl simulate`` do.
    """

    def __init__(self, expected: int = 1) -> None:
        self.expected = expected
        self.models = ModelCache()
        self.compute = Compute()  # training and evaluation, one vehicle at a time, beside the event loop
        self._lock = threading.Lock()
        self._key: str | None = None
        self._task: Task | None = None
        self._model: torch.nn.Module | None = None
        self._vehicles: tuple[VehicleData, ...] = ()
        self._taken: set[int] = set()

    def take(self, config: Config, key: str, vehicle_id: int, make: Callable):
        """Return (model, ``make(task, data)``) for vehicle ``vehicle_id`` of the run whose resolved
        configuration is ``key``; ``make`` copies the vehicle's samples out of the data set (it runs before the set is
        dropped). The model is this process's one, used on the compute thread only."""
        with self._lock:
            if key != self._key:  # the first vehicle (or another run): load what the config names
                self._task = load_task(config)
                self._vehicles = make_population(config, self._task).vehicles
                self._model = self._task.build_model()
                self._key, self._taken = key, set()
            task, model = self._task, self._model
            if task is None or model is None:  # loaded above for the run's key: never None once a key is set
                raise RuntimeError(f"the shared data of run {key} holds no task or model")
            made = make(task, self._vehicles[vehicle_id])
            self._taken.add(vehicle_id)
            if len(self._taken) >= self.expected and hasattr(task, "release"):
                task.release()  # the agents hold their own samples; the whole data set need not stay in memory
            return model, made


async def run_all(vehicles: Sequence[int], run_one: Callable[[int], Awaitable[None]]) -> dict[int, BaseException]:
    """Run ``run_one(id)`` for every id at once on this event loop; return the failures by vehicle id, in the order
    they happened (the first failure first: the host's exit code is its, docs/exit-codes.md).

    One vehicle failing (its server refused it, its certificate was revoked) stops only that vehicle.
    """
    order: list[int] = []

    async def one(k: int) -> None:
        try:
            await run_one(k)
        except BaseException:
            order.append(k)
            raise

    results = await asyncio.gather(*(one(k) for k in vehicles), return_exceptions=True)
    failed = {k: r for k, r in zip(vehicles, results) if isinstance(r, BaseException)}
    return {k: failed[k] for k in order if k in failed}


def host_failure(failures: dict[int, BaseException], vehicles: int) -> CvflError:
    """Return the one-line error of a host whose ``failures`` (by vehicle id, the first to fail first) ended some of
    its ``vehicles``, with the exit code of the first failure: the cause, where it brought the others down (a server
    gone ends them all), and the code that vehicle would have ended with in a process of its own (a bug: INTERNAL)."""
    first, cause = next(iter(failures.items()))
    return error_for(
        cause.exit_code if isinstance(cause, CvflError) else ExitCode.INTERNAL,
        f"{len(failures)} of {vehicles} vehicles failed (vehicle {first}: {cause}); the others ran to the end",
    )
