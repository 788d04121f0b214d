"""A process's Prometheus metrics: its own registry, the RPCs its gRPC servers serve, and the read-only endpoint.

Each process that is asked to (``--metrics-listen HOST:PORT``) keeps one
:class:`Telemetry`: a ``prometheus_client`` registry of its own (never the library's
global one, which would carry whatever else the process imported), the RPC metrics
of every gRPC server it runs (a ``grpc.aio`` server interceptor: calls by method and
status code, their latency, message bytes in and out) and the metrics the server or
the vehicle adds (:mod:`cvfl.server.monitor`, :mod:`cvfl.vehicle.session`). The endpoint
answers GET of ``/metrics`` only, on a thread of its own, with at most
:data:`HTTP_CLIENTS` clients at once, each cut off after :data:`HTTP_CLIENT_S`; the
names are in docs/ops.md.
"""

from __future__ import annotations

import asyncio
import http
import ipaddress
import logging
import socket
import socketserver
import threading
import time
from collections.abc import Awaitable, Callable, Iterable
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

import grpc
from prometheus_client import CollectorRegistry, Counter, Histogram, make_wsgi_app

from cvfl.core.errors import CvflError, PortBusy

log = logging.getLogger("cvfl.telemetry")

HTTP_CLIENTS = 4
"""Scrapes the metrics endpoint serves at once; a connection beyond them is closed at once."""

HTTP_CLIENT_S = 5.0
"""Seconds a scrape's connection may take to send its request and read the reply."""

RPC_BUCKETS_S = (0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 300.0)
"""Buckets of ``cvfl_rpc_seconds``: from a Check (~1 ms) to a session that lasts the run."""


class Telemetry:
    """The metrics of one process: a registry of its own and the RPC metrics of its gRPC servers."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.rpcs = Counter("cvfl_rpcs", "RPCs served, by method and status code", ["method", "code"], registry=r)
        self.rpc_seconds = Histogram(
            "cvfl_rpc_seconds", "Time an RPC was served, by method", ["method"], buckets=RPC_BUCKETS_S, registry=r
        )
        self.received_bytes = Counter(
            "cvfl_rpc_received_bytes", "Request message bytes received, by method", ["method"], registry=r
        )
        self.sent_bytes = Counter("cvfl_rpc_sent_bytes", "Reply message bytes sent, by method", ["method"], registry=r)

    def interceptor(self) -> grpc.aio.ServerInterceptor:
        """Return the interceptor that counts a ``grpc.aio`` server's calls into these metrics."""
        return _RpcInterceptor(self)

    def serve(self, listen: str) -> MetricsEndpoint:
        """Serve the metrics on ``listen`` (``HOST:PORT``, ``[V6]:PORT`` or ``PORT``: loopback) until closed."""
        return MetricsEndpoint(self.registry, listen)


def _method_name(full: str) -> str:
    """Return "Service/Method" of a gRPC path ("/cvfl.v1.Mec/Upload" → "Mec/Upload")."""
    service, _, method = full.lstrip("/").partition("/")
    return f"{service.rsplit('.', 1)[-1]}/{method}"


class _RpcInterceptor(grpc.aio.ServerInterceptor):
    """Counts every call of a method the server has a handler for (an unknown method is not a label: a caller
    naming methods cannot grow the metrics)."""

    def __init__(self, telemetry: Telemetry) -> None:
        self.t = telemetry

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        if handler is None:
            return handler
        return _counted(handler, _method_name(handler_call_details.method), self.t)


def _code(context: grpc.aio.ServicerContext, raised: BaseException | None) -> str:
    code = context.code()
    if isinstance(code, grpc.StatusCode):
        return code.name
    if raised is None:
        return "OK"
    # a call the client cancelled: its coroutine is cancelled, or its reply stream closed at a yield
    return "CANCELLED" if isinstance(raised, (asyncio.CancelledError, GeneratorExit)) else "UNKNOWN"


def _counted(handler: grpc.RpcMethodHandler, method: str, t: Telemetry) -> grpc.RpcMethodHandler:
    """Return ``handler`` with its calls, latency and message bytes counted under ``method``."""
    received, sent = t.received_bytes.labels(method), t.sent_bytes.labels(method)
    deserialize = handler.request_deserializer
    serialize = handler.response_serializer

    def read(raw: bytes) -> Any:
        received.inc(len(raw))
        return deserialize(raw) if deserialize is not None else raw

    def write(message: Any) -> bytes:
        raw = serialize(message) if serialize is not None else message
        sent.inc(len(raw))
        return raw

    def done(context, started: float, raised: BaseException | None) -> None:
        t.rpcs.labels(method, _code(context, raised)).inc()
        t.rpc_seconds.labels(method).observe(time.perf_counter() - started)

    streaming = handler.response_streaming
    behaviour = handler.unary_unary or handler.unary_stream or handler.stream_unary or handler.stream_stream

    if streaming:

        async def call_stream(request, context):
            started, raised = time.perf_counter(), None
            try:
                result = behaviour(request, context)
                if hasattr(result, "__aiter__"):
                    async for reply in result:
                        yield reply
                else:  # a coroutine that writes its replies through context.write
                    await result
            except BaseException as exc:
                raised = exc
                raise
            finally:
                done(context, started, raised)

        body: Callable = call_stream
    else:

        async def call_unary(request, context):
            started, raised = time.perf_counter(), None
            try:
                return await behaviour(request, context)
            except BaseException as exc:
                raised = exc
                raise
            finally:
                done(context, started, raised)

        body = call_unary
    make = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }[(handler.request_streaming, streaming)]
    return make(body, request_deserializer=read, response_serializer=write)


# -- the endpoint ---------------------------------------------------------------------


def listen_address(listen: str) -> tuple[str, int]:
    """Return (host, port) of ``HOST:PORT``, ``[V6]:PORT`` or ``PORT`` (host 127.0.0.1); CvflError in one line."""
    host, _, port = listen.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if host != "localhost":
            raise CvflError(
                f"--metrics-listen needs HOST:PORT with an IP address or localhost, got {listen!r}"
            ) from None
    if not port.isdigit() or int(port) > 65535:
        raise CvflError(f"--metrics-listen needs HOST:PORT with a port 0–65535, got {listen!r}")
    return host, int(port)


class _Bounded(socketserver.ThreadingMixIn, WSGIServer):
    """A WSGI server with a thread per scrape, at most :data:`HTTP_CLIENTS` of them."""

    daemon_threads = True
    block_on_close = False
    allow_reuse_address = False

    def __init__(self, *args, **kwargs) -> None:
        self.slots = threading.BoundedSemaphore(HTTP_CLIENTS)
        super().__init__(*args, **kwargs)

    def process_request(self, request, client_address) -> None:
        if not self.slots.acquire(blocking=False):
            self.shutdown_request(request)  # too many scrapes at once: this one is closed unanswered
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.slots.release()
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()


class _Bounded6(_Bounded):
    address_family = socket.AF_INET6


class _Quiet(WSGIRequestHandler):
    timeout = HTTP_CLIENT_S  # a client that neither sends nor reads is cut off

    def log_message(self, format: str, *args) -> None:  # noqa: A002 — the base class's name
        log.debug("metrics: " + format, *args)


def _read_only(app: Callable) -> Callable:
    """Return ``app`` answering GET of /metrics only: 405 for any other method, 404 for any other path."""

    def guarded(environ: dict, start_response: Callable) -> Iterable[bytes]:
        method, path = environ.get("REQUEST_METHOD", ""), environ.get("PATH_INFO", "")
        if method != "GET":
            status = http.HTTPStatus.METHOD_NOT_ALLOWED
            start_response(f"{status.value} {status.phrase}", [("Allow", "GET"), ("Content-Length", "0")])
            return [b""]
        if path != "/metrics":
            status = http.HTTPStatus.NOT_FOUND
            start_response(f"{status.value} {status.phrase}", [("Content-Length", "0")])
            return [b""]
        return app(environ, start_response)

    return guarded


class MetricsEndpoint:
    """The metrics of ``registry`` served over HTTP on ``listen`` by a daemon thread; :meth:`close` stops it."""

    def __init__(self, registry: CollectorRegistry, listen: str) -> None:
        host, port = listen_address(listen)
        server_class = _Bounded6 if ":" in host else _Bounded
        try:
            self._server = make_server(
                host, port, _read_only(make_wsgi_app(registry)), server_class=server_class, handler_class=_Quiet
            )
        except OSError as exc:
            raise PortBusy(f"cannot serve metrics on {listen}: {exc.strerror or exc}") from None
        self.host, self.port = host, int(self._server.server_address[1])
        self._thread = threading.Thread(target=self._server.serve_forever, name="cvfl-metrics", daemon=True)
        self._thread.start()

    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
