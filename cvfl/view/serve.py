"""Serve a run's view with uvicorn in a daemon thread of the run's own process (``--dashboard``, ``cvfl view``).

The thread only reads the run directory; the round loop never waits for it. Who may look (docs/view.md,
decisions): a loopback address serves plain HTTP to loopback names only; any other address requires an access
token, printed with the URL at start (``?token=`` once, then a cookie), and serves HTTPS when the program holds
TLS material of its own (``cvfl-server --tls-*``) so that the token and the run never cross a network in clear.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from cvfl.core.errors import ConfigError, CvflError, PortBusy

if TYPE_CHECKING:
    import ssl

    import uvicorn

EXTRA = "pip install 'cvfl[view]'"
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0


def require_view() -> None:
    """Raise one line naming the ``view`` extra when Starlette or uvicorn is missing."""
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        raise CvflError(f"the live view needs Starlette and uvicorn ({exc.name} is missing): {EXTRA}") from None


def parse_address(text: str) -> tuple[str, int]:
    """Return (host, port) of ``HOST:PORT`` (``[::1]:8080`` for IPv6; port 0: any free one)."""
    host, sep, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--dashboard takes HOST:PORT, e.g. 127.0.0.1:8080, got {text!r}")
    return host, int(port)


def is_loopback(host: str) -> bool:
    """Return whether ``host`` is a loopback address (or ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve anywhere


def access(host: str, has_tls: bool) -> tuple[bool, bool]:
    """Return (a token is required, HTTPS is served) for a view bound to ``host``; see the module's docstring."""
    loopback = is_loopback(host)
    return not loopback, has_tls and not loopback


class Dashboard:
    """The view of ``directory`` served on ``address`` while the ``with`` block runs (or until :meth:`stop`).

    ``tls``: the program's certificate and key (PEM bytes), served over HTTPS off loopback. ``token``: force an
    access token (tests; by default only off loopback). ``say`` prints the URL at start. ``max_streams``: the
    cap of open event streams (default :data:`~cvfl.view.app.MAX_STREAMS`).
    """

    def __init__(
        self,
        directory: str | Path,
        address: str,
        *,
        tls: tuple[bytes, bytes] | None = None,
        token: str | None = None,
        https: bool | None = None,
        say: Callable[[str], None] | None = None,
        max_streams: int | None = None,
    ) -> None:
        require_view()
        self.directory = Path(directory)
        self.host, self.port = parse_address(address)
        needs_token, wants_https = access(self.host, tls is not None)
        self.token = token if token is not None else secrets.token_urlsafe(24) if needs_token else None
        self.https = wants_https if https is None else https
        if self.https and tls is None:
            raise ConfigError("an HTTPS view needs the program's certificate and key")
        self.tls = tls
        self.max_streams = max_streams
        self.say = say or (lambda line: print(line, file=sys.stderr, flush=True))
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self.url = ""

    def __enter__(self) -> Dashboard:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> str:
        """Start serving; return the page's URL (with its token, if one is required), printed too."""
        import uvicorn

        from cvfl.view.app import create_app

        streams = {} if self.max_streams is None else {"max_streams": self.max_streams}
        self._closing = threading.Event()
        app = create_app(
            self.directory,
            token=self.token,
            loopback=is_loopback(self.host),
            https=self.https,
            closing=self._closing,
            **streams,
        )
        config = uvicorn.Config(
            app,
            host=self.host,
            port=self.port,
            log_level="warning",
            access_log=False,
            lifespan="off",
            limit_concurrency=64,  # the streams' cap is 32: the rest is room for the page and its API calls
            timeout_keep_alive=5,
            timeout_graceful_shutdown=3,  # the streams end within a poll of closing; a stuck client is cut
        )
        config.load()
        if self.https and self.tls is not None:
            config.ssl = _ssl_context(*self.tls)
        listening = self._bind()  # here, not in uvicorn's thread: a busy address is one line, before the run
        port = listening.getsockname()[1]
        server = uvicorn.Server(config)
        self._server = server
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": [listening]}, name="cvfl-view", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise PortBusy(f"the live view did not start on {self.host}:{port}")
            time.sleep(0.02)
        shown = f"[{self.host}]" if ":" in self.host else self.host
        self.url = f"{'https' if self.https else 'http'}://{shown}:{port}/" + (
            f"?token={self.token}" if self.token else ""
        )
        self.say(f"live view of {self.directory}: {self.url}")
        if self.token and not self.https:
            self.say(
                "warning: the live view serves plain HTTP off loopback: its token and the run cross the network in "
                "clear (trusted networks only, or keep it on loopback behind an SSH tunnel; docs/view.md)"
            )
        return self.url

    def _bind(self) -> socket.socket:
        """Return a socket bound to the view's address; PortBusy in one line if it cannot be."""
        try:
            family = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)[0][0]
            listening = socket.socket(family, socket.SOCK_STREAM)
        except OSError as exc:
            raise PortBusy(f"the live view cannot listen on {self.host}:{self.port}: {exc.strerror or exc}") from None
        try:
            listening.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listening.bind((self.host, self.port))
        except OSError as exc:
            listening.close()
            raise PortBusy(
                f"the live view cannot listen on {self.host}:{self.port}: {exc.strerror or exc} (another --dashboard "
                "or cvfl view there? port 0 takes any free one)"
            ) from None
        return listening

    def stop(self) -> None:
        """Stop serving (open streams are closed); wait for the thread a bounded time."""
        if self._server is not None:
            self._closing.set()  # the open streams send "end" and finish: browsers do not reconnect
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(STOP_TIMEOUT_S)
        self._server = self._thread = None


def _ssl_context(cert_pem: bytes, key_pem: bytes) -> ssl.SSLContext:
    """Return a server TLS context of ``cert_pem`` and ``key_pem`` (ssl reads files: a private temporary one)."""
    import ssl

    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    fd, name = tempfile.mkstemp(prefix="cvfl-view-", suffix=".pem")  # mode 0600
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(cert_pem.rstrip(b"\n") + b"\n" + key_pem)
        context.load_cert_chain(name)
    finally:
        os.unlink(name)
    return context


def serve_until_interrupted(dashboard: Dashboard) -> None:
    """Serve ``dashboard`` until Ctrl-C or SIGTERM (``cvfl view``)."""
    with dashboard:
        try:
            while dashboard._thread is not None and dashboard._thread.is_alive():
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
