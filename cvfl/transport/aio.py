"""The asyncio side of a process: one event loop in a thread, the ``grpc.aio`` servers on it, and waits on it.

The MEC service and every V2V service of a process (a host of many vehicles has one
per vehicle) serve on a single event loop, and a vehicle process's vehicles run on it
as coroutines (:mod:`cvfl.vehicle.client`): an open stream costs a coroutine, not a
thread. The server's round engine stays synchronous: it calls into the service under a
lock and wakes the loop's waiters with :class:`Signal`.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Coroutine, Sequence
from typing import Any

import grpc

from cvfl.transport.tls import Tls, bind

_lock = threading.Lock()
_loop: asyncio.AbstractEventLoop | None = None


def event_loop() -> asyncio.AbstractEventLoop:
    """Return this process's service loop, started in a daemon thread on first use."""
    global _loop
    with _lock:
        if _loop is None or _loop.is_closed():
            loop = asyncio.new_event_loop()
            ready = threading.Event()

            def run() -> None:
                asyncio.set_event_loop(loop)
                loop.call_soon(ready.set)
                loop.run_forever()

            threading.Thread(target=run, name="cvfl-aio", daemon=True).start()
            ready.wait()
            _loop = loop
        return _loop


def run(coroutine: Coroutine[Any, Any, Any], timeout_s: float | None = None) -> Any:
    """Run ``coroutine`` on the service loop from another thread; return its result.

    A caller interrupted (Ctrl-C) or timed out cancels the coroutine: its ``finally`` blocks run on the loop.
    """
    future = asyncio.run_coroutine_threadsafe(coroutine, event_loop())
    try:
        return future.result(timeout_s)
    except BaseException:
        future.cancel()
        raise


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None


class Signal:
    """Wakes the loop's coroutines waiting on state that other threads change (under their own lock)."""

    def __init__(self) -> None:
        self._loop = event_loop()
        self._waiters: set[asyncio.Future] = set()

    def notify(self) -> None:
        """Wake every waiter to check its predicate again (any thread; on the loop's own, without waking it)."""
        if _running_loop() is self._loop:
            self._wake()
        else:
            self._loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        for waiter in self._waiters:
            if not waiter.done():
                waiter.set_result(None)
        self._waiters.clear()

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Return once ``predicate()`` holds (True) or ``timeout_s`` passed (its value then)."""
        deadline = self._loop.time() + timeout_s
        while not predicate():  # no await between the check and registering: a notify cannot slip through
            remaining = deadline - self._loop.time()
            if remaining <= 0:
                return False
            waiter = self._loop.create_future()
            self._waiters.add(waiter)
            try:
                await asyncio.wait_for(waiter, remaining)
            except TimeoutError:
                return predicate()
        return True


class AsyncServer:
    """A ``grpc.aio`` server on the service loop, driven from synchronous code.

    Bind first (its port may be announced before it serves), add handlers, start;
    :meth:`stop` returns once the server has stopped.
    """

    def __init__(
        self,
        options: Sequence[tuple[str, Any]],
        maximum_concurrent_rpcs: int | None = None,
        interceptors: Sequence[grpc.aio.ServerInterceptor] = (),
    ) -> None:
        async def make() -> grpc.aio.Server:
            return grpc.aio.server(
                options=list(options),
                maximum_concurrent_rpcs=maximum_concurrent_rpcs,
                interceptors=list(interceptors) or None,
            )

        self._server: grpc.aio.Server = run(make())

    def bind(self, listen: str, tls: Tls | None) -> int:
        """Bind to ``listen`` (over mTLS with ``tls``); return the port; CvflError naming it when it is taken."""
        return bind(self._server, listen, tls)

    def add_handlers(self, handlers: Sequence[grpc.GenericRpcHandler]) -> None:
        self._server.add_generic_rpc_handlers(tuple(handlers))

    def start(self) -> None:
        run(self._server.start())

    def stop(self, grace: float | None) -> None:
        """Stop serving: calls in flight get ``grace`` seconds (None: cancelled now); return when stopped."""
        run(self._server.stop(grace))


def serve(
    handlers: Sequence[grpc.GenericRpcHandler],
    listen: str,
    options: Sequence[tuple[str, Any]],
    tls: Tls | None = None,
    maximum_concurrent_rpcs: int | None = None,
    interceptors: Sequence[grpc.aio.ServerInterceptor] = (),
) -> tuple[AsyncServer, int]:
    """Start an :class:`AsyncServer` with ``handlers`` on ``listen`` (calls passing ``interceptors``); return it and
    its port."""
    server = AsyncServer(options, maximum_concurrent_rpcs, interceptors)
    port = server.bind(listen, tls)
    server.add_handlers(handlers)
    server.start()
    return server, port
