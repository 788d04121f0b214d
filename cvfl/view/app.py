"""The live view's ASGI app: one page, the road's scene, the rounds, the summary, and a stream of new rounds.

Read-only and closed: GET and HEAD on fixed routes only (any other method is 405, any other path 404), no path
of a request ever reaches the file system, every answer comes from the run directory through
:class:`~cvfl.view.files.RunReader`. The event stream is capped (``max_streams``; more get 503) and each stream
only reads: a slow browser slows its own stream, never the run.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import secrets
import threading
from collections.abc import AsyncIterator
from pathlib import Path

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, PlainTextResponse, RedirectResponse, Response, StreamingResponse
from starlette.routing import Route
from starlette.types import ASGIApp, Receive, Scope, Send

from cvfl.view.files import RunReader
from cvfl.view.scene import scene_json
from cvfl.view.serve import is_loopback

log = logging.getLogger("cvfl.view")

STATIC = Path(__file__).parent / "static"
PAGES = {
    "/": ("index.html", "text/html"),
    "/view.js": ("view.js", "text/javascript"),
    "/view.css": ("view.css", "text/css"),
}
MAX_STREAMS = 32
MAX_ROUNDS_PER_ANSWER = 200
MAX_ROUND = 10_000_000
POLL_S = 0.5
KEEPALIVE_S = 15.0
COOKIE = "cvfl_view_token"
NUMBER = re.compile(r"[0-9]{1,8}")
HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'; "
    "form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # the token of a first visit is in its URL
    "Cache-Control": "no-store",
    "X-Frame-Options": "DENY",
}


class Guard:
    """The app's door: GET/HEAD only (405), the Host a loopback view answers to, the access token (401).

    ``token`` None: no token (a loopback view). Else a first visit brings ``?token=`` and gets it as a cookie;
    later requests show the cookie. ``loopback``: only Host headers naming loopback are answered (a web page
    elsewhere cannot read the view through DNS rebinding).
    """

    def __init__(self, app: ASGIApp, token: str | None, loopback: bool, https: bool) -> None:
        self.app, self.token, self.loopback, self.https = app, token, loopback, https

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        if scope["method"] not in ("GET", "HEAD"):
            answer: Response = PlainTextResponse("read-only: GET and HEAD only\n", 405, {"Allow": "GET, HEAD"})
        elif self.loopback and not is_loopback(_host(request.headers.get("host", "")).strip("[]")):
            answer = PlainTextResponse("this view answers on loopback names only\n", 421)
        elif self.token is not None and not self._admitted(request):
            given = request.query_params.get("token")
            if given is not None and secrets.compare_digest(given.encode(), self.token.encode()):
                answer = RedirectResponse(request.url.path, 303)  # the token leaves the address bar
                answer.set_cookie(COOKIE, self.token, httponly=True, samesite="strict", secure=self.https)
            else:
                answer = PlainTextResponse("this view needs its access token: open the URL printed at its start\n", 401)
        else:
            await self.app(scope, receive, _with_headers(send))
            return
        await answer(scope, receive, _with_headers(send))

    def _admitted(self, request: Request) -> bool:
        cookie = request.cookies.get(COOKIE)
        return cookie is not None and secrets.compare_digest(
            cookie.encode(), self.token.encode() if self.token else b""
        )


def _host(header: str) -> str:
    """Return the host of a Host header, without its port."""
    if header.startswith("["):
        return header.split("]", 1)[0] + "]"
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


def _with_headers(send: Send) -> Send:
    async def sending(message) -> None:
        if message["type"] == "http.response.start":
            headers = list(message.get("headers", []))
            headers += [(k.lower().encode(), v.encode()) for k, v in HEADERS.items()]
            message = {**message, "headers": headers}
        await send(message)

    return sending


def _first(request: Request) -> int:
    """Return the ``from`` of a request (default 1); ValueError unless a whole number in 1..MAX_ROUND."""
    text = request.query_params.get("from", "1")
    if not NUMBER.fullmatch(text) or not 1 <= int(text) <= MAX_ROUND:
        raise ValueError(f"from must be a round number in 1..{MAX_ROUND}")
    return int(text)


def _event(name: str, data: object) -> bytes:
    return f"event: {name}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


class _Stream(StreamingResponse):
    """An event stream that gives its slot back however it ends."""

    def __init__(self, streams: dict[str, int], content: AsyncIterator[bytes], **kwargs) -> None:
        super().__init__(content, **kwargs)
        self.streams = streams

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self.streams["open"] -= 1


def create_app(
    directory: str | Path,
    *,
    token: str | None = None,
    loopback: bool = True,
    https: bool = False,
    max_streams: int = MAX_STREAMS,
    poll_s: float = POLL_S,
    closing: threading.Event | None = None,
) -> ASGIApp:
    """Return the view of the run in ``directory`` as an ASGI app (see the module's docstring).

    Once ``closing`` is set, every open stream sends an ``end`` event and ends (the page then stops
    reconnecting): the server can stop with every response complete.
    """
    closing = closing or threading.Event()
    reader = RunReader(directory, min_interval_s=poll_s * 0.8)
    pages = {path: ((STATIC / name).read_bytes(), kind) for path, (name, kind) in PAGES.items()}
    streams = {"open": 0}
    scene_cache: dict[str, object] = {}

    async def page(request: Request) -> Response:
        body, kind = pages[request.url.path]
        return Response(body, media_type=kind)

    async def scene(request: Request) -> Response:
        text = reader.config_text()
        if text is None:
            return JSONResponse({"error": "the run has no config.toml yet"}, 503, {"Retry-After": "1"})
        if scene_cache.get("text") != text:
            try:
                scene_cache["json"] = await run_in_threadpool(scene_json, reader.directory, text)
            except Exception as exc:  # the config is the run's and may be anything: the page says so, the log why
                log.warning("the scene of %s: %s", reader.directory, exc)
                return JSONResponse({"error": "the run's config.toml gives no scene"}, 503, {"Retry-After": "5"})
            scene_cache["text"] = text
        return JSONResponse(scene_cache["json"])

    async def rounds(request: Request) -> Response:
        try:
            first = _first(request)
        except ValueError as exc:
            return JSONResponse({"error": str(exc)}, 400)
        reader.refresh()
        items = reader.items(first)
        page_items = items[:MAX_ROUNDS_PER_ANSWER]
        more = len(items) > len(page_items)
        return JSONResponse(
            {
                "generation": reader.generation,
                "rounds": page_items,
                "next": page_items[-1]["round"] + 1 if more else None,
                "summary": reader.summary,
            }
        )

    async def summary(request: Request) -> Response:
        reader.refresh()
        return JSONResponse(reader.summary)

    async def events(request: Request) -> Response:
        try:
            first = _first(request)
        except ValueError as exc:
            return JSONResponse({"error": str(exc)}, 400)
        if streams["open"] >= max_streams:
            return PlainTextResponse(f"at most {max_streams} live streams at once\n", 503, {"Retry-After": "5"})
        streams["open"] += 1
        return _Stream(streams, _stream(first), media_type="text/event-stream", headers={"X-Accel-Buffering": "no"})

    async def _stream(first: int) -> AsyncIterator[bytes]:
        # ends when the browser goes: the response is cancelled, or its next write fails (a keep-alive at latest)
        sent: dict[int, tuple[bool, bool]] = {}
        generation, version, summary_sent, quiet_s = reader.generation, -1, None, 0.0
        yield b"retry: 2000\n\n"
        while not closing.is_set():
            reader.refresh()
            if reader.generation != generation:  # a file started over: the page reads everything again
                generation, sent, version, summary_sent, first = reader.generation, {}, -1, None, 1
                yield _event("reset", {"generation": generation})
            if reader.version != version:
                version = reader.version
                for item in reader.items(first):
                    shape = (item["state"] is not None, item["metrics"] is not None)
                    if sent.get(item["round"]) != shape:
                        sent[item["round"]] = shape
                        quiet_s = 0.0
                        yield _event("round", item)
                if reader.summary is not None and reader.summary != summary_sent:
                    summary_sent = reader.summary
                    yield _event("summary", reader.summary)
            if quiet_s >= KEEPALIVE_S:  # a comment: a browser gone is seen at the next write
                quiet_s = 0.0
                yield b": keep-alive\n\n"
            await asyncio.sleep(poll_s)
            quiet_s += poll_s
        yield _event("end", {"summary": reader.summary is not None})

    app = Starlette(
        routes=[
            *(Route(path, page, methods=["GET"]) for path in PAGES),
            Route("/api/scene", scene, methods=["GET"]),
            Route("/api/rounds", rounds, methods=["GET"]),
            Route("/api/summary", summary, methods=["GET"]),
            Route("/api/events", events, methods=["GET"]),
        ]
    )
    return Guard(app, token, loopback, https)
