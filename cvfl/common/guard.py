"""Who is calling, and how much of a server each caller may hold at once.

Every RPC of the MEC and V2V services passes a :class:`Gate` before its handler
runs. With TLS the caller is the vehicle its client certificate names (the
handshake already proved the certificate is the CA's); a revoked certificate is
refused. Whoever the caller is, it may hold only a few calls at a time, one
upload stream at most, and each call is cancelled when it outlives its budget,
so that no caller — idle streams, unread replies, a first chunk never sent —
can keep the worker pool from the rest of the fleet.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections import Counter
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass

import grpc

from cvfl.common.pki import serial_of, vehicle_id_of
from cvfl.common.wire import Rejected

log = logging.getLogger("cvfl.guard")

CALLS_PER_CALLER = 4
"""Calls one caller may hold at once, besides its instruction stream (a vehicle needs one or two)."""

STREAMS_PER_CALLER = {"Upload": 1, "Submit": 1}
"""Upload streams one caller may hold at once."""

UNLIMITED = ("Subscribe", "Session")
"""Methods outside the per-caller budget and the call deadline: a session holds one stream (the service enforces it)."""


@dataclass(frozen=True)
class Caller:
    """An admitted caller: the vehicle its certificate names (None without TLS) and what its budget is counted by."""

    vehicle_id: int | None
    serial: int | None
    key: str


def authenticated_vehicle(context: grpc.ServicerContext, revoked: frozenset[int]) -> tuple[int, int]:
    """Return (vehicle id, certificate serial) of the caller's client certificate; Rejected if it has none that counts."""
    certificates = context.auth_context().get("x509_pem_cert")
    if not certificates:
        raise Rejected(grpc.StatusCode.UNAUTHENTICATED, "a client certificate is required")
    vehicle_id, serial = vehicle_id_of(certificates[0]), serial_of(certificates[0])
    if vehicle_id is None:
        raise Rejected(grpc.StatusCode.PERMISSION_DENIED, "not authorized: the certificate names no vehicle")
    if serial in revoked:
        raise Rejected(grpc.StatusCode.PERMISSION_DENIED, "not authorized: the certificate is revoked")
    return vehicle_id, serial


class Gate:
    """Admission of every call: authentication (when ``tls``), revocation, and per-caller budgets.

    ``max_call_s`` bounds the life of every call outside :data:`UNLIMITED`: it is
    cancelled then, whatever it waits for (a peer that neither sends nor reads).
    """

    def __init__(self, tls: bool, max_call_s: float, revoked: frozenset[int] = frozenset()) -> None:
        self.tls = tls
        self.max_call_s = max_call_s
        self.revoked = revoked
        self._lock = threading.Lock()
        self._calls: Counter[str] = Counter()  # open calls by caller
        self._streams: Counter[tuple[str, str]] = Counter()  # open upload streams by (caller, method)

    def revoke(self, revoked: frozenset[int]) -> None:
        """Refuse, from now on, the certificates with these serials (a reloaded revocation list)."""
        self.revoked = revoked

    @asynccontextmanager
    async def admit(self, context: grpc.aio.ServicerContext, method: str) -> AsyncIterator[Caller]:
        """Admit one call of ``method`` for as long as the block runs; Rejected when the caller may not make it."""
        if self.tls:
            vehicle_id, serial = authenticated_vehicle(context, self.revoked)
            caller = Caller(vehicle_id, serial, f"vehicle {vehicle_id}")
        else:
            caller = Caller(None, None, context.peer())  # no identity: the connection is the budget's unit
        if method in UNLIMITED:
            yield caller
            return
        stream = (caller.key, method)
        with self._lock:
            if self._calls[caller.key] >= CALLS_PER_CALLER or self._streams[stream] >= STREAMS_PER_CALLER.get(method, CALLS_PER_CALLER):
                log.warning("refused %s from %s: it holds %d calls already", method, caller.key, self._calls[caller.key])
                raise Rejected(grpc.StatusCode.RESOURCE_EXHAUSTED, "too many concurrent calls from this caller")
            self._calls[caller.key] += 1
            self._streams[stream] += 1
        # Whatever the call awaits (a peer that neither sends nor reads), it is cancelled at its budget's end.
        deadline = asyncio.get_running_loop().call_later(self.max_call_s, asyncio.current_task().cancel)
        try:
            yield caller
        finally:
            deadline.cancel()
            with self._lock:
                self._calls[caller.key] -= 1
                self._streams[stream] -= 1
                if not self._calls[caller.key]:
                    del self._calls[caller.key]
                if not self._streams[stream]:
                    del self._streams[stream]


def authorize(caller: Caller, claimed: int) -> None:
    """Refuse a call that speaks for another vehicle than its certificate's (no detail to the caller)."""
    if caller.vehicle_id is not None and claimed != caller.vehicle_id:
        log.warning("refused: vehicle %d's certificate claimed vehicle %d", caller.vehicle_id, claimed)
        raise Rejected(grpc.StatusCode.PERMISSION_DENIED, "not authorized")
