"""The live view's app (`--dashboard`, `cvfl view`): read-only, fixed routes, whole lines only, bounded streams.

The app is served for real (uvicorn in a thread on 127.0.0.1, as a run serves it) and asked over plain sockets,
so a request's path reaches it byte for byte (`/../config.toml` is not tidied by a client first). The run
directory is written by hand: the view reads only files, so a run written so is a run to it.
"""

from __future__ import annotations

import http.client
import json
import socket
import ssl
import sys
import time
from pathlib import Path

import pytest

from cvfl.core.config import dump_config
from cvfl.core.errors import ConfigError, CvflError, PortBusy
from cvfl.transport import pki
from cvfl.view.app import MAX_ROUNDS_PER_ANSWER
from cvfl.view.files import JsonLines, RunReader, check_state, split_lines
from cvfl.view.scene import scene_json
from cvfl.view.serve import Dashboard, access, parse_address, require_view
from tests.conftest import blobs_config

K = 4
SECRET = "do-not-serve-this"  # a line of the run's config.toml no answer may carry


def state(round_number: int, **columns) -> dict:
    """Return a round's record of rounds.jsonl (docs/outputs.md): vehicle 0 heads 1, 2 uploads direct, 3 idle."""
    record = {
        "round": round_number,
        "clustering_round": False,
        "n_model_versions": 1,
        "emulated_start_s": 4.0 * (round_number - 1),
        "emulated_seconds": 4.0,
        "x_m": [100.0, 120.0, 900.0, 1500.0],
        "y_m": [2.0, 6.0, 18.0, 22.0],
        "role": ["head", "member", "direct", "idle"],
        "head": [-1, 0, -1, -1],
        "version": [0, 0, 0, -1],
        "preferred": [0, 0, 0, 0],
        "rbs": [[0, 1], [], [2], []],
        "outcome": ["received", "lost", "received", ""],
        "cause": ["", "link", "", ""],
        "arrival_s": [2.0, None, 1.5, None],
        "deadline_s": [3.0, 2.5, 3.0, None],
    }
    record.update(columns)
    return record


def metrics(round_number: int) -> dict:
    return {"round": round_number, "test_accuracy": 0.1 * round_number, "n_participants": 2, "n_lost": 1}


def write_run(directory: Path, rounds: int = 3, finished: bool = True) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    dump_config(blobs_config(rounds=rounds, vehicles=K), directory / "config.toml")
    with open(directory / "config.toml", "a") as handle:
        handle.write(f"# {SECRET}\n")
    append(directory / "rounds.jsonl", *(state(r) for r in range(1, rounds + 1)))
    append(directory / "metrics.jsonl", *(metrics(r) for r in range(1, rounds + 1)))
    if finished:
        (directory / "summary.json").write_text(json.dumps({"final_test_accuracy": 0.1 * rounds, "status": "complete"}))
    return directory


def append(path: Path, *records: dict, partial: str = "") -> None:
    with open(path, "a") as handle:
        handle.write("".join(json.dumps(r) + "\n" for r in records) + partial)


@pytest.fixture
def served(tmp_path):
    """Serve a run directory's view on 127.0.0.1 (any free port); yield (directory, dashboard)."""
    dashboards = []

    def start(directory: Path, **options) -> Dashboard:
        options.setdefault("say", lambda line: None)
        dashboard = Dashboard(directory, "127.0.0.1:0", **options)
        dashboard.start()
        dashboards.append(dashboard)
        return dashboard

    yield start
    for dashboard in dashboards:
        dashboard.stop()


def port_of(dashboard: Dashboard) -> int:
    return int(dashboard.url.split("://", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])


def ask(dashboard: Dashboard, method: str, path: str, headers: dict | None = None, context=None):
    """Return (status, headers, body) of one request sent with ``path`` exactly as given."""
    if context is None:
        connection = http.client.HTTPConnection("127.0.0.1", port_of(dashboard), timeout=10)
    else:
        connection = http.client.HTTPSConnection("127.0.0.1", port_of(dashboard), timeout=10, context=context)
    try:
        connection.request(method, path, headers=headers or {})
        answer = connection.getresponse()
        return answer.status, dict(answer.getheaders()), answer.read()
    finally:
        connection.close()


def get_json(dashboard: Dashboard, path: str):
    status, _, body = ask(dashboard, "GET", path)
    assert status == 200, (path, status, body)
    return json.loads(body)


# --- reading the files ------------------------------------------------------------------------------------------


def test_a_partial_last_line_is_no_record_until_its_newline_is_written(tmp_path):
    path = tmp_path / "rounds.jsonl"
    line = json.dumps(state(2))
    append(path, state(1), partial=line[:40])
    lines = JsonLines(path)
    assert lines.refresh() == (False, True)
    assert [r["round"] for r in lines.records] == [1]
    with open(path, "a") as handle:
        handle.write(line[40:])  # the rest of the line, still without its newline
    lines.refresh()
    assert [r["round"] for r in lines.records] == [1]
    with open(path, "a") as handle:
        handle.write("\n")
    lines.refresh()
    assert [r["round"] for r in lines.records] == [1, 2]
    assert split_lines(b"", b'{"a": 1}\n{"b"') == ([b'{"a": 1}'], b'{"b"')


def test_a_file_replaced_or_shrunk_is_read_again_from_its_start(tmp_path):
    path = tmp_path / "metrics.jsonl"
    append(path, metrics(1), metrics(2))
    lines = JsonLines(path)
    lines.refresh()
    replacement = tmp_path / "new.jsonl"
    append(replacement, metrics(1))
    replacement.replace(path)  # `--force`: the run starts over
    assert lines.refresh() == (True, True)
    assert [r["round"] for r in lines.records] == [1]
    path.write_text("")  # truncated in place
    assert lines.refresh()[0] is True and lines.records == []


def test_lines_that_are_no_rounds_are_left_out_and_the_rest_is_read(tmp_path):
    path = tmp_path / "rounds.jsonl"
    path.write_text('not json\n{"round": 0}\n[1, 2]\n{"round": "3"}\n' + json.dumps(state(1)) + "\n")
    lines = JsonLines(path)
    lines.refresh()
    assert [r["round"] for r in lines.records] == [1]
    assert check_state(state(1)) is None
    assert check_state(state(1, role=["head"])) == "its columns differ in length"
    assert check_state(state(1, x_m="everywhere")) == "x_m is not a list"
    assert check_state(state(1, y_m=[0.0, "1", 2.0, 3.0])) is not None


def test_rounds_and_metrics_are_joined_by_round_number(tmp_path):
    directory = tmp_path / "run"
    directory.mkdir()
    append(directory / "rounds.jsonl", state(1), state(2), state(3, role=["head"]))  # round 3's columns differ
    append(directory / "metrics.jsonl", metrics(1))
    reader = RunReader(directory)
    reader.refresh(force=True)
    items = reader.items()
    assert [(i["round"], i["state"] is not None, i["metrics"] is not None) for i in items] == [
        (1, True, True),
        (2, True, False),
    ]
    assert reader.summary is None


# --- the app ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH", "OPTIONS"])
@pytest.mark.parametrize("path", ["/", "/api/rounds", "/api/events", "/nowhere"])
def test_only_get_and_head_are_answered(tmp_path, served, method, path):
    dashboard = served(write_run(tmp_path / "run"))
    status, headers, _ = ask(dashboard, method, path)
    assert status == 405 and headers["allow"] == "GET, HEAD"
    assert (tmp_path / "run" / "summary.json").is_file()


@pytest.mark.parametrize(
    "path",
    [
        "/../config.toml",
        "/%2e%2e/config.toml",
        "/..%2fconfig.toml",
        "/config.toml",
        "/static/../config.toml",
        "/api/../config.toml",
        "/api/rounds/../../config.toml",
        "//config.toml",
        "/view.js/../../config.toml",
        "/" + str(Path.cwd() / "pyproject.toml"),
    ],
)
def test_no_path_of_a_request_reaches_the_files(tmp_path, served, path):
    dashboard = served(write_run(tmp_path / "run"))
    status, _, body = ask(dashboard, "GET", path)
    assert status == 404
    assert SECRET.encode() not in body and b"[run]" not in body


@pytest.mark.parametrize("value", ["-1", "0", "99999999999", "1e3", "x", "", "%201", "1.5", "0x10", "%00", "%EF%BC%91"])
def test_a_round_number_that_is_none_is_refused(tmp_path, served, value):
    dashboard = served(write_run(tmp_path / "run"))
    for route in ("/api/rounds", "/api/events"):
        status, _, body = ask(dashboard, "GET", f"{route}?from={value}")
        assert status == 400 and b"from must be a round number" in body


def test_a_finished_run_is_replayed_from_its_files(tmp_path, served):
    directory = write_run(tmp_path / "run")
    dashboard = served(directory)
    answer = get_json(dashboard, "/api/rounds?from=1")
    on_disk = [json.loads(line) for line in (directory / "rounds.jsonl").read_text().splitlines()]
    assert [i["state"] for i in answer["rounds"]] == on_disk
    assert [i["metrics"]["test_accuracy"] for i in answer["rounds"]] == [0.1, 0.2, 0.30000000000000004]
    assert answer["next"] is None
    assert get_json(dashboard, "/api/rounds?from=3")["rounds"][0]["round"] == 3
    assert get_json(dashboard, "/api/summary") == json.loads((directory / "summary.json").read_text())
    scene = get_json(dashboard, "/api/scene")
    assert len(scene["lanes"]) == 6 and scene["run"]["vehicles"] == K and scene["run"]["rounds"] == 3
    status, headers, body = ask(dashboard, "GET", "/")
    assert status == 200 and headers["content-type"].startswith("text/html") and b'id="final-accuracy"' in body
    assert "default-src 'self'" in headers["content-security-policy"]
    status, headers, body = ask(dashboard, "HEAD", "/view.js")
    assert status == 200 and body == b""


def test_a_long_run_comes_in_pages(tmp_path, served):
    directory = tmp_path / "run"
    write_run(directory, rounds=1)
    append(directory / "metrics.jsonl", *(metrics(r) for r in range(2, MAX_ROUNDS_PER_ANSWER + 11)))
    dashboard = served(directory)
    first = get_json(dashboard, "/api/rounds?from=1")
    assert len(first["rounds"]) == MAX_ROUNDS_PER_ANSWER and first["next"] == MAX_ROUNDS_PER_ANSWER + 1
    rest = get_json(dashboard, f"/api/rounds?from={first['next']}")
    assert len(rest["rounds"]) == 10 and rest["next"] is None


def test_the_partial_last_line_of_a_live_run_is_not_served(tmp_path, served):
    directory = write_run(tmp_path / "run", rounds=2, finished=False)
    append(directory / "rounds.jsonl", partial=json.dumps(state(3))[:-5])
    dashboard = served(directory)
    assert [i["round"] for i in get_json(dashboard, "/api/rounds")["rounds"]] == [1, 2]
    assert get_json(dashboard, "/api/summary") is None


def test_a_page_elsewhere_cannot_read_a_loopback_view(tmp_path, served):
    # DNS rebinding: evil.example resolving to 127.0.0.1 sends its own name as Host
    dashboard = served(write_run(tmp_path / "run"))
    assert ask(dashboard, "GET", "/api/summary", {"Host": "evil.example"})[0] == 421
    assert ask(dashboard, "GET", "/api/summary", {"Host": "127.0.0.1.evil.example"})[0] == 421
    for host in (f"localhost:{port_of(dashboard)}", "127.0.0.2", f"[::1]:{port_of(dashboard)}"):
        assert ask(dashboard, "GET", "/api/summary", {"Host": host})[0] == 200, host


def test_an_access_token_once_in_the_url_then_as_a_cookie(tmp_path, served):
    said: list[str] = []
    dashboard = served(write_run(tmp_path / "run"), token="s3cret-token", say=said.append)
    assert dashboard.url.endswith("/?token=s3cret-token")
    assert said[0] == f"live view of {tmp_path / 'run'}: {dashboard.url}"
    assert said[1].startswith("warning: the live view serves plain HTTP off loopback")
    assert ask(dashboard, "GET", "/api/summary")[0] == 401
    assert ask(dashboard, "GET", "/api/summary?token=wrong")[0] == 401
    assert ask(dashboard, "GET", "/api/summary", {"Cookie": "cvfl_view_token=wrong"})[0] == 401
    status, headers, _ = ask(dashboard, "GET", "/?token=s3cret-token")
    assert status == 303 and headers["location"] == "/"  # the token leaves the address bar
    cookie = headers["set-cookie"]
    assert cookie.startswith("cvfl_view_token=s3cret-token;") and "HttpOnly" in cookie and "SameSite=strict" in cookie
    assert ask(dashboard, "GET", "/api/summary", {"Cookie": "cvfl_view_token=s3cret-token"})[0] == 200
    assert ask(dashboard, "POST", "/api/summary", {"Cookie": "cvfl_view_token=s3cret-token"})[0] == 405


def test_https_with_the_programs_certificate(tmp_path, served):
    pki.create(tmp_path / "pki", 1)
    files = pki.server_files(tmp_path / "pki")
    said: list[str] = []
    tls = (files.cert.read_bytes(), files.key.read_bytes())
    dashboard = served(write_run(tmp_path / "run"), https=True, token="t", tls=tls, say=said.append)
    assert dashboard.url.startswith("https://127.0.0.1:") and len(said) == 1  # no warning
    trusting = ssl.create_default_context(cafile=str(files.ca))
    status, headers, _ = ask(dashboard, "GET", "/?token=t", context=trusting)
    assert status == 303 and "Secure" in headers["set-cookie"]
    with pytest.raises(ssl.SSLError):  # a client that trusts another CA does not complete the handshake
        ask(dashboard, "GET", "/", context=ssl.create_default_context())


def test_who_may_look_depends_on_the_address():
    # (token required, HTTPS served)
    assert access("127.0.0.1", has_tls=True) == (False, False)
    assert access("::1", has_tls=False) == (False, False)
    assert access("localhost", has_tls=False) == (False, False)
    assert access("0.0.0.0", has_tls=False) == (True, False)
    assert access("192.168.1.5", has_tls=True) == (True, True)
    assert access("mec.example", has_tls=True) == (True, True)  # a name may resolve anywhere
    assert parse_address("[::1]:8080") == ("::1", 8080)
    assert parse_address("127.0.0.1:0") == ("127.0.0.1", 0)
    for bad in ("8080", "127.0.0.1", "127.0.0.1:http", ":8080", "127.0.0.1:70000"):
        with pytest.raises(ConfigError, match="--dashboard takes HOST:PORT"):
            parse_address(bad)


def test_a_busy_address_is_one_line(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(PortBusy, match=f"cannot listen on 127.0.0.1:{port}: Address already in use"):
            Dashboard(write_run(tmp_path / "run"), f"127.0.0.1:{port}", say=lambda line: None).start()


def test_a_missing_extra_is_one_line_naming_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "uvicorn", None)  # import uvicorn: ImportError
    with pytest.raises(CvflError, match=r"pip install 'cvfl\[view\]'"):
        require_view()


def test_the_scene_of_a_parking_lot_is_its_lot(tmp_path):
    directory = tmp_path / "run"
    directory.mkdir()
    dump_config(blobs_config(scenario="parking-lot", vehicles=K), directory / "config.toml")
    scene = scene_json(directory)
    assert scene["lanes"] == [] and scene["lot_m"] == [900.0, 25.0, 1100.0, 125.0] and scene["cell_radius_m"] is None


@pytest.mark.slow  # builds the bundled SUMO freeway at first use (cached)
def test_the_scene_of_a_sumo_run_comes_from_its_config_without_starting_sumo(tmp_path, monkeypatch):
    from cvfl.world.sumo import trace

    def refuse(*args, **kwargs):
        raise AssertionError("SUMO was started to draw a road")

    monkeypatch.setattr(trace.LiveSumo, "__init__", refuse)
    directory = tmp_path / "run"
    directory.mkdir()
    overrides = ("world.gnodebs=500,0; 1500,0", "world.cell_radius_m=600")
    dump_config(blobs_config(*overrides, scenario="sumo-freeway", vehicles=K), directory / "config.toml")
    scene = scene_json(directory)
    assert scene["gnodebs_m"] == [[500.0, 0.0], [1500.0, 0.0]] and scene["cell_radius_m"] == 600.0
    assert len(scene["lanes"]) == 6  # the bundled freeway's 2 × 3 lanes, read from its network
    assert scene["road_m"][2] - scene["road_m"][0] == pytest.approx(2000.0)


# --- the event stream -------------------------------------------------------------------------------------------


class Stream:
    """An open ``/api/events`` stream read event by event (a raw socket: what a browser's EventSource reads)."""

    def __init__(self, dashboard: Dashboard, path: str = "/api/events") -> None:
        self.sock = socket.create_connection(("127.0.0.1", port_of(dashboard)), timeout=10)
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
        self.buffer = b""
        head = self._until(b"\r\n\r\n")
        self.status = int(head.split()[1])

    def _until(self, marker: bytes) -> bytes:
        while marker not in self.buffer:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise EOFError("the stream ended")
            self.buffer += chunk
        found, self.buffer = self.buffer.split(marker, 1)
        return found

    def event(self) -> tuple[str, dict]:
        """Return the next (event name, data); chunked framing and comments skipped."""
        while True:
            block = self._until(b"\n\n").decode()
            lines = [line for line in block.splitlines() if line.startswith(("event:", "data:"))]
            if lines:
                fields = dict(line.split(": ", 1) for line in lines)
                return fields["event"], json.loads(fields["data"])

    def close(self) -> None:
        self.sock.close()


def test_the_stream_pushes_each_new_round_once_it_is_whole(tmp_path, served):
    directory = write_run(tmp_path / "run", rounds=1, finished=False)
    dashboard = served(directory)
    stream = Stream(dashboard)
    try:
        assert stream.status == 200
        assert stream.event() == ("round", {"round": 1, "state": state(1), "metrics": metrics(1)})
        line = json.dumps(state(2)) + "\n"
        append(directory / "rounds.jsonl", partial=line[:30])
        time.sleep(1.2)  # two polls: the partial line must not come
        append(directory / "rounds.jsonl", partial=line[30:])
        name, item = stream.event()
        assert (name, item["round"], item["state"], item["metrics"]) == ("round", 2, state(2), None)
        append(directory / "metrics.jsonl", metrics(2))
        assert stream.event() == ("round", {"round": 2, "state": state(2), "metrics": metrics(2)})
        (directory / "summary.json").write_text(json.dumps({"final_test_accuracy": 0.2}))
        assert stream.event() == ("summary", {"final_test_accuracy": 0.2})
    finally:
        stream.close()


def test_the_streams_are_capped_and_a_closed_one_frees_its_slot(tmp_path, served):
    dashboard = served(write_run(tmp_path / "run"), max_streams=3)
    streams = [Stream(dashboard) for _ in range(3)]
    try:
        assert [s.status for s in streams] == [200, 200, 200]
        refused = Stream(dashboard)
        assert refused.status == 503
        refused.close()
        streams.pop().close()
        deadline = time.monotonic() + 10
        while (s := Stream(dashboard)).status != 200:  # the server sees the close at its next write
            s.close()
            assert time.monotonic() < deadline, "a closed stream kept its slot"
            time.sleep(0.3)
        streams.append(s)
    finally:
        for s in streams:
            s.close()


def test_a_stalled_browser_stalls_nobody(tmp_path, served):
    directory = write_run(tmp_path / "run", rounds=1, finished=False)
    dashboard = served(directory)
    stalled = socket.create_connection(("127.0.0.1", port_of(dashboard)), timeout=10)
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")  # and never reads
    try:
        big = state(1, x_m=[1.0] * 20_000, y_m=[1.0] * 20_000)
        for column in ("role", "head", "version", "preferred", "rbs", "outcome", "cause", "arrival_s", "deadline_s"):
            big[column] = [big[column][0]] * 20_000
        started = time.monotonic()
        for r in range(2, 12):  # about 4 MB of rounds the stalled stream cannot take
            append(directory / "rounds.jsonl", {**big, "round": r})
        appended_s = time.monotonic() - started
        time.sleep(1.5)
        started = time.monotonic()
        answer = get_json(dashboard, "/api/rounds?from=11")
        assert answer["rounds"][0]["round"] == 11 and time.monotonic() - started < 5
        assert appended_s < 5  # the run's writes never wait for the view
    finally:
        stalled.close()


def test_a_run_started_over_resets_the_stream(tmp_path, served):
    directory = write_run(tmp_path / "run", rounds=2, finished=False)
    dashboard = served(directory)
    stream = Stream(dashboard, "/api/events?from=2")
    try:
        assert stream.event()[1]["round"] == 2
        fresh = tmp_path / "fresh.jsonl"
        append(fresh, state(1, role=["idle"] * K))
        fresh.replace(directory / "rounds.jsonl")
        name, _ = stream.event()
        assert name == "reset"
        name, item = stream.event()
        assert name == "round" and item["round"] == 1
    finally:
        stream.close()


def test_a_view_that_stops_ends_its_streams_whole(tmp_path, served):
    dashboard = served(write_run(tmp_path / "run", rounds=1, finished=False))
    stream = Stream(dashboard)
    try:
        assert stream.event()[0] == "round"
        started = time.monotonic()
        dashboard.stop()  # the run's process ends
        assert stream.event() == ("end", {"summary": False})  # the page stops reconnecting
        assert b"0\r\n\r\n" in stream.buffer + stream.sock.recv(1024)  # the chunked body's end: a whole response
        assert time.monotonic() - started < 5
    finally:
        stream.close()


def test_the_page_is_packaged():
    # a wheel holds only the package data pyproject.toml names: the page must be among it
    from cvfl.core.config import tomllib  # tomli where Python is 3.10

    root = Path(__file__).resolve().parents[1]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["cvfl.view"]
    static = root / "cvfl" / "view" / "static"
    packaged = {p for pattern in patterns for p in (root / "cvfl" / "view").glob(pattern)}
    assert {"index.html", "view.js", "view.css"} <= {p.name for p in static.iterdir()} and set(
        static.iterdir()
    ) <= packaged
