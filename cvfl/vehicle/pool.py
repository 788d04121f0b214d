"""Many vehicles' local work on every core: worker processes that train and evaluate vehicles in parallel.

A :class:`WorkerPool` forks ``workers`` processes from a process that holds the
vehicles' agents and a workspace model; each worker inherits them (the data
sets are shared read-only, copy-on-write) and runs one torch thread. A call
hands out vehicles in the order given, keeping the next one queued on each
worker as it works, and returns the results by vehicle id, so what the caller does with them — the aggregation's
order — is fixed by the plan, never by which worker finished first.

A vehicle's work is a pure function of its agent, the parameters sent and the
round (its batch order comes from its own seeded generator), so a round trained
here is bit for bit the round trained in one process with one thread
(``tests/test_workers.py``).
"""

from __future__ import annotations

import multiprocessing
import os
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any

import numpy as np

__all__ = ["WorkerPool", "default_workers"]

QUEUED = 2  # jobs a worker holds at once: the one it runs and the next

# what a worker runs for one job: (agent, model, versions, *arguments) -> result
Job = Callable[..., Any]


def default_workers() -> int:
    """Return the number of cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class WorkerError(RuntimeError):
    """A worker's job raised: the worker's traceback is the message."""


class WorkerPool:
    """``workers`` forked processes that run jobs on the agents they inherited (see the module docstring)."""

    def __init__(
        self, agents: Sequence[Any], model: Any, workers: int, threads: int = 1, close_in_child: Sequence[int] = ()
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers must be ≥ 1, got {workers}")
        self._connections: list[Connection] = []
        self._processes: list[multiprocessing.process.BaseProcess] = []
        context = multiprocessing.get_context("fork")  # the agents and their data sets, inherited, never pickled
        for _ in range(workers):
            ours, theirs = context.Pipe()
            # the earlier workers' parent ends go with the fork: the new worker closes them, so each worker sees
            # the end of its pipe when the parent dies
            others = list(self._connections)
            process = context.Process(
                target=_serve, args=(theirs, agents, model, threads, others, tuple(close_in_child)), daemon=True
            )
            process.start()
            theirs.close()
            self._connections.append(ours)
            self._processes.append(process)

    @property
    def workers(self) -> int:
        return len(self._processes)

    def run(self, job: Job, versions: Sequence[np.ndarray], tasks: Iterable[tuple[int, tuple]]) -> dict[int, Any]:
        """Return {vehicle id: ``job(agent, model, versions, *arguments)``} for every (vehicle id, arguments) of
        ``tasks``, run on the workers in the order given; the versions are sent to each worker once.

        Each worker holds up to ``QUEUED`` jobs: it starts its next one as it sends a result, without waiting for
        this process to be scheduled and to hand it one (on a loaded machine, that wait is longer than a job)."""
        pending = list(tasks)[::-1]
        for connection in self._connections:
            connection.send(("versions", list(versions)))
        queued: dict[Any, deque[int]] = {c: deque() for c in self._connections}  # a worker's jobs, in order
        results: dict[int, Any] = {}
        for _ in range(QUEUED):
            for connection in self._connections:
                if pending:
                    self._send(connection, job, pending.pop(), queued)
        while any(queued.values()):
            for ready in wait([c for c, jobs in queued.items() if jobs]):
                connection = next(c for c in self._connections if c is ready)
                results[queued[connection].popleft()] = self._receive(connection)
                if pending:
                    self._send(connection, job, pending.pop(), queued)
        return results

    @staticmethod
    def _send(connection: Connection, job: Job, task: tuple[int, tuple], queued: dict[Any, deque[int]]) -> None:
        vehicle_id, arguments = task
        connection.send(("job", job, vehicle_id, arguments))
        queued[connection].append(vehicle_id)

    def _receive(self, connection: Connection) -> Any:
        try:
            ok, value = connection.recv()
        except EOFError:
            self.close()
            raise WorkerError("a training worker died (killed, or out of memory)") from None
        if not ok:
            self.close()
            raise WorkerError(value)
        return value

    def close(self) -> None:
        """Stop the workers (idempotent)."""
        for connection in self._connections:
            try:
                connection.send(("stop",))
            except (BrokenPipeError, OSError):
                pass
            connection.close()
        for process in self._processes:
            process.join(timeout=5)
            if process.is_alive():
                process.kill()
                process.join()
        self._connections, self._processes = [], []

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _die_with_parent() -> None:
    """Ask Linux to kill this worker when its parent dies (prctl PR_SET_PDEATHSIG); elsewhere the pipe's end does."""
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _serve(
    connection: Connection,
    agents: Sequence[Any],
    model: Any,
    threads: int,
    others: Sequence[Connection] = (),
    close_in_child: Sequence[int] = (),
) -> None:
    """A worker's loop: keep the round's versions, run each job on its vehicle's agent, send back the result."""
    import os
    import signal

    import torch

    for other in others:
        other.close()
    for fd in close_in_child:  # the parent's run lock: a worker that kept it would hold the run after its parent
        os.close(fd)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it closes the pool
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the parent's handler: a terminated worker just ends
    _die_with_parent()
    torch.set_num_threads(threads)
    versions: list[np.ndarray] = []
    while True:
        try:
            message = connection.recv()
        except EOFError:
            return  # the parent is gone
        if message[0] == "stop":
            return
        if message[0] == "versions":
            versions = message[1]
            continue
        _, job, vehicle_id, arguments = message
        try:
            reply = (True, job(agents[vehicle_id], model, versions, *arguments))
        except BaseException:
            reply = (False, traceback.format_exc())
        connection.send(reply)
