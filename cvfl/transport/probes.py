"""What an operator's tools may ask a cvfl gRPC server: the standard health service and server reflection.

Both speak the standard protocols — ``grpc.health.v1.Health`` (Check, Watch; the
messages of ``grpcio-health-checking``) and ``grpc.reflection.v1alpha.ServerReflection``
(``grpcio-reflection``'s servicer), so ``grpc_health_probe``, Kubernetes' ``grpc:`` probe
and ``grpcurl`` work — but pass a :class:`ProbeGate` of their own, not the fleet's
:class:`~cvfl.transport.guard.Gate`: over mTLS any certificate of the run's CA that is not
revoked may probe (the server's, an operator's, any vehicle's: a stranger cannot complete
the handshake), without being a fleet member and without spending a vehicle's budget; all
probes together hold at most :data:`PROBE_CALLS` calls, so a flood of them is refused
(RESOURCE_EXHAUSTED) and never takes the fleet's calls (docs/ops.md).

:func:`serve_health` opens the opt-in plaintext port of ``--health-listen``: health's
Check only, nothing else, for probes that speak no TLS (the kubelet's).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import threading
from collections import Counter
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass

import grpc
from google.protobuf.message import DecodeError, Message
from grpc_health.v1 import health as grpc_health
from grpc_health.v1 import health_pb2
from grpc_reflection.v1alpha import reflection, reflection_pb2

from cvfl.transport import aio
from cvfl.transport.aio import AsyncServer, Signal
from cvfl.transport.pki import serial_of
from cvfl.transport.wire import FIRST_CHUNK_S, Rejected, server_stream, unary
from cvfl.transport.wire import bidi_stream as wire_bidi_stream

log = logging.getLogger("cvfl.probes")

HEALTH = grpc_health.SERVICE_NAME  # "grpc.health.v1.Health"
REFLECTION = reflection.SERVICE_NAME  # "grpc.reflection.v1alpha.ServerReflection"
SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING

PROBE_CALLS = 8
"""Probe calls (health, reflection) a server holds at once, of all callers together; more are refused."""

PROBE_CALLS_PER_CALLER = 4
"""Probe calls one caller (one certificate; without TLS one connection) may hold at once."""

PROBE_CALL_S = 300.0
"""Seconds a probe call may last (a Watch, a reflection stream): it is cancelled then, and a client watches again."""

PROBE_REQUEST_BYTES = 4096
"""The largest probe request read (a service or symbol name): a larger one is refused before it is decoded."""

HEALTH_PORT_CONNECTIONS = 16
"""Connections the plaintext health port admits at once (a kubelet uses one per probe)."""


@dataclass(frozen=True)
class Prober:
    """An admitted probe's caller: its certificate's serial (None without TLS) and what its budget is counted by."""

    serial: int | None
    key: str


class ProbeGate:
    """Admission of health and reflection calls: a certificate of the CA (when ``tls``) not in ``revoked()``, within
    :data:`PROBE_CALLS_PER_CALLER` and :data:`PROBE_CALLS`; each call cancelled after :data:`PROBE_CALL_S`."""

    def __init__(
        self,
        tls: bool,
        revoked: Callable[[], frozenset[int]] = frozenset,
        first_message_s: float = FIRST_CHUNK_S,
        max_calls: int = PROBE_CALLS,
    ) -> None:
        self.tls = tls
        self.revoked = revoked  # read at each call: the fleet gate's list, which grows when the CRL does
        self.first_message_s = first_message_s
        self.max_calls = max_calls
        self._lock = threading.Lock()
        self._calls: Counter[str] = Counter()

    def open_calls(self) -> int:
        """Return how many probe calls are admitted now."""
        with self._lock:
            return sum(self._calls.values())

    def prober(self, context: grpc.aio.ServicerContext) -> Prober:
        """Return who probes; Rejected when, over TLS, it has no certificate or a revoked one."""
        if not self.tls:
            return Prober(None, context.peer())
        certificates = context.auth_context().get("x509_pem_cert")
        if not certificates:
            raise Rejected(grpc.StatusCode.UNAUTHENTICATED, "a client certificate is required")
        serial = _serial(certificates[0])
        if serial in self.revoked():
            raise Rejected(grpc.StatusCode.PERMISSION_DENIED, "not authorized: the certificate is revoked")
        return Prober(serial, f"certificate {serial:x}")

    @asynccontextmanager
    async def admit(self, context: grpc.aio.ServicerContext, method: str) -> AsyncIterator[Prober]:
        """Admit one probe call for as long as the block runs; Rejected when the caller may not make it now."""
        prober = self.prober(context)
        with self._lock:
            if self._calls[prober.key] >= PROBE_CALLS_PER_CALLER or sum(self._calls.values()) >= self.max_calls:
                log.info("refused %s from %s: too many probe calls", method, prober.key)
                raise Rejected(grpc.StatusCode.RESOURCE_EXHAUSTED, "too many probe calls: try again")
            self._calls[prober.key] += 1
        task = asyncio.current_task()
        deadline = asyncio.get_running_loop().call_later(PROBE_CALL_S, task.cancel) if task is not None else None
        try:
            yield prober
        finally:
            if deadline is not None:
                deadline.cancel()
            with self._lock:
                self._calls[prober.key] -= 1
                if not self._calls[prober.key]:
                    del self._calls[prober.key]


@functools.lru_cache(maxsize=256)
def _serial(cert_pem: bytes) -> int:
    """Return a certificate's serial, parsed once however often it probes (a flood of checks)."""
    return serial_of(cert_pem)


def _parse(message_type: type[Message], raw: bytes) -> Message:
    if len(raw) > PROBE_REQUEST_BYTES:
        raise Rejected(grpc.StatusCode.INVALID_ARGUMENT, f"request is {len(raw)} bytes; at most {PROBE_REQUEST_BYTES}")
    try:
        return message_type.FromString(raw)
    except DecodeError:
        raise Rejected(grpc.StatusCode.INVALID_ARGUMENT, "request is not a valid message of its method") from None


class Health:
    """The serving status of each service name this server answers for (``""``: the server as a whole).

    Its own small implementation of ``grpc.health.v1`` on the library's messages: the
    library's servicer reads its request before any gate could judge the caller, and
    writes Watch's replies through ``context.write``, which a gated stream cannot carry.
    :meth:`set` may be called from any thread; watchers hear every change.
    """

    def __init__(self, names: Sequence[str], status: int = NOT_SERVING) -> None:
        self._lock = threading.Lock()
        self._status = dict.fromkeys(("", *names), status)
        self._changed = Signal()

    def set(self, status: int, names: Sequence[str] | None = None) -> None:
        """Set ``names`` (default: every name) to ``status`` (SERVING or NOT_SERVING)."""
        with self._lock:
            for name in self._status if names is None else names:
                self._status[name] = status
        self._changed.notify()

    def status(self, name: str) -> int | None:
        """Return the status of ``name``; None when this server does not answer for it."""
        with self._lock:
            return self._status.get(name)

    def handlers(self, gate: ProbeGate) -> list[grpc.GenericRpcHandler]:
        """Return the gated handlers of ``grpc.health.v1.Health``."""
        reply = health_pb2.HealthCheckResponse
        return [
            grpc.method_handlers_generic_handler(
                HEALTH,
                {
                    "Check": unary(self._check, reply, gate, "Check"),
                    "Watch": server_stream(self._watch, reply, gate, "Watch"),
                },
            )
        ]

    def _check(self, raw: bytes, context, caller: Prober) -> health_pb2.HealthCheckResponse:
        status = self.status(_parse(health_pb2.HealthCheckRequest, raw).service)
        if status is None:
            raise Rejected(grpc.StatusCode.NOT_FOUND, "unknown service")  # the name is not echoed
        return health_pb2.HealthCheckResponse(status=status)

    async def _watch(self, raw: bytes, context, caller: Prober) -> AsyncIterator[health_pb2.HealthCheckResponse]:
        name = _parse(health_pb2.HealthCheckRequest, raw).service
        unknown = health_pb2.HealthCheckResponse.SERVICE_UNKNOWN
        last = None
        while True:  # ends when the call is cancelled: the client's, the server's stop, or PROBE_CALL_S
            now = self.status(name)
            current = unknown if now is None else now
            if current != last:
                last = current
                yield health_pb2.HealthCheckResponse(status=current)
            await self._changed.wait_for(lambda: self.status(name) not in (last, None), PROBE_CALL_S)


def reflection_handlers(service_names: Sequence[str], gate: ProbeGate) -> list[grpc.GenericRpcHandler]:
    """Return the gated handler of server reflection, listing ``service_names`` (and health's and its own)."""
    servicer = reflection.aio.ReflectionServicer((*service_names, HEALTH, REFLECTION))

    async def info(raw_messages, context, caller: Prober) -> AsyncIterator[reflection_pb2.ServerReflectionResponse]:
        async def requests() -> AsyncIterator[reflection_pb2.ServerReflectionRequest]:
            async for raw in raw_messages:
                yield _parse(reflection_pb2.ServerReflectionRequest, raw)

        async for response in servicer.ServerReflectionInfo(requests(), context):
            yield response

    reply = reflection_pb2.ServerReflectionResponse
    return [
        grpc.method_handlers_generic_handler(
            REFLECTION, {"ServerReflectionInfo": wire_bidi_stream(info, reply, gate, "ServerReflectionInfo")}
        )
    ]


def probe_handlers(
    health: Health, service_names: Sequence[str], gate: ProbeGate, reflection: bool = True
) -> list[grpc.GenericRpcHandler]:
    """Return the handlers of health and (``reflection``) server reflection for a server of ``service_names``."""
    return health.handlers(gate) + (reflection_handlers(service_names, gate) if reflection else [])


def serve_health(health: Health, listen: str) -> tuple[AsyncServer, int]:
    """Start the plaintext health port on ``listen``: ``grpc.health.v1.Health/Check`` only (no Watch, no cvfl
    service, no reflection), at most :data:`HEALTH_PORT_CONNECTIONS` connections; return it and its port."""
    gate = ProbeGate(tls=False)
    handlers = [
        grpc.method_handlers_generic_handler(
            HEALTH, {"Check": unary(health._check, health_pb2.HealthCheckResponse, gate, "Check")}
        )
    ]
    options = [
        ("grpc.so_reuseport", 0),
        ("grpc.max_allowed_incoming_connections", HEALTH_PORT_CONNECTIONS),
        ("grpc.max_concurrent_streams", PROBE_CALLS_PER_CALLER),
        ("grpc.max_receive_message_length", PROBE_REQUEST_BYTES),
        ("grpc.max_connection_idle_ms", 30_000),
    ]
    return aio.serve(handlers, listen, options)


MEC = "cvfl.v1.Mec"
"""The MEC's health name (and ``""``): SERVING while the rounds run, NOT_SERVING before the fleet joined and after."""

MEC_JOIN = "cvfl.v1.Mec/Join"
"""The MEC's health name for readiness: SERVING while vehicles may join (from listening to the run's end)."""

V2V = "cvfl.v1.V2V"
"""A vehicle's health name (and ``""``): SERVING from its join to the run's end."""
