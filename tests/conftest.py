"""What the test modules share: markers, the CLI runner, a tiny IDX data set, servers to test against.

Markers (registered in ``pyproject.toml``):

- ``slow``: the test starts processes (the CLI, servers, vehicles, builds), network
  namespaces or takes many seconds; ``make test-fast`` (``pytest -m "not slow"``)
  leaves it out, ``make test`` runs it.
- ``waits``: the test's time is a clock's (a keepalive, a reconnect window, rounds of emulated seconds),
  not computing; ``make test`` (``scripts/test.sh``) runs these in a pytest of their own beside the
  others. Such a test is ``slow`` too, and shares no module fixture or machine-wide group (checked).
- ``fmnist``: the test needs the real Fashion-MNIST; where ``cvfl`` cannot find it
  the test is skipped with the reason ``locate_dataset`` gives (where it looked,
  how to get it). Tests that only need *a* task use :data:`BLOBS` instead.

What starts something the test must stop is a fixture (``http_mirror``,
``grpc_loopback``, ``cvfl_server``: stopped when the test ends, also when it
failed); plain functions are imported (``from tests.conftest import run_cli``):
:func:`run_cli`, :func:`one_line_error`, :func:`write_tiny_dataset`, :func:`blobs_args`,
:func:`blobs_config`.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest

from cvfl.core.config import Config, dump_config, load_config
from cvfl.core.errors import DataError, ExitCode
from cvfl.launch import program_command, run_pki, stop_all
from cvfl.learning.datasets import locate_dataset, write_idx
from cvfl.transport.pki import vehicle_files

CLI_TIMEOUT_S = 120  # a hung program fails its test instead of hanging the suite
SERVER_TIMEOUT_S = 300  # the same for a whole networked run (they take well under a minute)

BLOBS = ("run.task=tests.blobs:make_blobs", "data.num_shards=40", "data.max_shards=8")
"""Overrides that run the tiny task of ``tests/blobs.py``: at most 4 of its 6 shards per class are
dealt (≤ 8 a vehicle), so ≥ 100 training images per class are left for local evaluation data,
whatever the seed and the number of vehicles (≤ 40)."""
BLOBS_ENV = os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])}
"""The environment of a program in a fresh interpreter that runs the tiny task, from any working directory."""


def blobs_args(*overrides: str) -> list[str]:
    """Return the ``--set`` options of :data:`BLOBS` and ``overrides``, for a program's command line."""
    return [arg for override in (*BLOBS, *overrides) for arg in ("--set", override)]


# --- markers ---------------------------------------------------------------------------


@functools.cache
def fashion_mnist_missing() -> str | None:
    """Return why Fashion-MNIST cannot be used here (where cvfl looked, how to get it), or None."""
    try:
        locate_dataset("fmnist")
    except DataError as exc:
        return f"needs Fashion-MNIST: {exc}"
    return None


HOST_WIDE = {"test_docker_demo.py": "docker", "test_netns.py": "netns"}
"""Test files that use something of the whole machine (our dockerd; network namespaces it lists by name): under
``pytest -n`` (``make test``) each file's tests run on one worker, one after another (``--dist loadgroup``)."""


def _shares_a_fixture(item: pytest.Item) -> str | None:
    """Return ``item``'s file name if it uses a module- or class-scoped fixture of that file, else None."""
    info = getattr(item, "_fixtureinfo", None)
    for name in info.names_closure if info else ():
        for definition in info.name2fixturedefs.get(name, ()):
            if (
                definition.scope in ("module", "class")
                and Path(definition.baseid.split("::")[0]).name == item.path.name
            ):
                return item.path.name
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        # a module's expensive fixture (a launched run, a PKI) is made once: under `pytest -n` its tests go to one
        # worker, or every worker that runs one of them makes it again (two 11-process launches instead of one)
        if group := HOST_WIDE.get(item.path.name) or _shares_a_fixture(item):
            item.add_marker(pytest.mark.xdist_group(group))
            if item.get_closest_marker("waits"):  # scripts/test.sh runs these in a pytest of their own, at once
                raise pytest.UsageError(f"{item.nodeid} is marked waits, but shares {group!r} with other tests")
        if item.get_closest_marker("waits") and not item.get_closest_marker("slow"):
            raise pytest.UsageError(f"{item.nodeid} is marked waits: it is slow too (`make test-fast` leaves it out)")
    wanting = [item for item in items if item.get_closest_marker("fmnist")]
    if wanting and (reason := fashion_mnist_missing()):
        for item in wanting:
            item.add_marker(pytest.mark.skip(reason=reason))


# --- the command line --------------------------------------------------------------------


def run_cli(
    *args: str, module: str = "cvfl.cli.main", timeout_s: float = CLI_TIMEOUT_S, **kwargs
) -> subprocess.CompletedProcess:
    """Return the finished run of ``module``'s ``main()`` with ``args`` in a fresh interpreter (text output)."""
    return subprocess.run(
        [*program_command(module), *args], capture_output=True, text=True, timeout=timeout_s, **kwargs
    )


def one_line_error(result: subprocess.CompletedProcess, code: ExitCode | None = None) -> str:
    """Return the one line a failed program printed on stderr; fail unless it failed so, without a traceback (and,
    given ``code``, with that exit code)."""
    assert result.returncode != 0, f"exit 0; stdout: {result.stdout}"
    assert code is None or result.returncode == code, (result.returncode, code, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


# --- a tiny data set in IDX files --------------------------------------------------------


def write_tiny_dataset(directory: Path, n_train: int = 40, n_test: int = 20, gz: bool = True, seed: int = 0) -> Path:
    """Return ``directory`` after writing into it the four IDX files of a small random 28x28 data set.

    Labels cycle through 0–9; pixels are random. ``gz`` writes the ``.gz`` names (as mirrors serve them).
    """
    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {
        "train-images-idx3-ubyte": rng.integers(0, 256, (n_train, 28, 28), dtype=np.uint8),
        "train-labels-idx1-ubyte": (np.arange(n_train) % 10).astype(np.uint8),
        "t10k-images-idx3-ubyte": rng.integers(0, 256, (n_test, 28, 28), dtype=np.uint8),
        "t10k-labels-idx1-ubyte": (np.arange(n_test) % 10).astype(np.uint8),
    }
    for stem, array in arrays.items():
        write_idx(directory / f"{stem}{'.gz' if gz else ''}", array)
    return directory


# --- the tiny task ---------------------------------------------------------------------


def blobs_config(*overrides: str, **options) -> Config:
    """Return the config of a run on the tiny task of ``tests/blobs.py`` (12 vehicles, 3 rounds unless given)."""
    options.setdefault("rounds", 3)
    options.setdefault("vehicles", 12)
    return load_config(None, [*BLOBS, *overrides], **options)


# --- an HTTP mirror on loopback ------------------------------------------------------------


class HttpMirror:
    """A ThreadingHTTPServer on 127.0.0.1 serving one directory; ``requests`` records the paths asked for."""

    def __init__(self, root: Path) -> None:
        self.requests: list[str] = []
        record = self.requests

        class Handler(http.server.SimpleHTTPRequestHandler):
            def do_GET(self):
                record.append(self.path)
                super().do_GET()

            def log_message(self, *args):  # keep test output quiet
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(root)))
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=5)


@pytest.fixture
def http_mirror() -> Iterator[Callable[[Path], HttpMirror]]:
    """``http_mirror(root)``: serve ``root`` over HTTP on loopback until the test ends."""
    mirrors: list[HttpMirror] = []

    def start(root: Path) -> HttpMirror:
        mirrors.append(HttpMirror(root))
        return mirrors[-1]

    yield start
    for mirror in mirrors:
        mirror.close()


# --- a round's context, drawn ----------------------------------------------------------------


def drawn_context(
    config: Config,
    round_index: int = 1,
    deadline_s: np.ndarray | None = None,
    stream: str = "test-context",
    jitter: float = 0.0,
    deadline_cap_s: float | None = None,
):
    """Return a ``RoundContext`` of round ``round_index`` over the whole fleet of ``config``'s world, with sample
    counts, label histograms and training times drawn from ``stream`` of the seed; the real times are the
    estimates × U(1, 1 + ``jitter``), the deadlines the standing times (capped at ``deadline_cap_s``)."""
    from cvfl.core.seeding import rng
    from cvfl.rounds.algorithm import RoundContext
    from cvfl.rounds.messages import Feedback
    from cvfl.rounds.timeline import capped_deadline_s
    from cvfl.world.build import make_world

    world = make_world(config).round_state(round_index - 1)
    draw = rng(config.run.seed, stream, round_index)
    k = config.run.vehicles
    samples = draw.integers(50, 1500, size=k)
    feedback = tuple(
        Feedback(
            v, int(samples[v]), np.bincount(draw.integers(0, 10, int(samples[v])), minlength=10), 0.001, np.ones(1)
        )
        for v in range(k)
    )
    estimate_s = draw.uniform(0.01, 0.25, size=k)  # 1–30 shards at 5 ms a batch
    return RoundContext(
        round_index=round_index,
        config=config,
        world=world,
        ids=np.arange(k),
        feedback=feedback,
        estimate_s=estimate_s,
        actual_s=estimate_s * draw.uniform(1.0, 1.0 + jitter, size=k) if jitter else estimate_s,
        deadline_s=capped_deadline_s(world.standing_time_s, deadline_cap_s) if deadline_s is None else deadline_s,
        age_rounds=np.zeros(k),
        model_bits=160000,
    )


# --- gRPC services on loopback -------------------------------------------------------------


class GrpcLoopback:
    """Starts cvfl's gRPC services on free loopback ports; :meth:`close` stops them and their channels.

    Each method returns a channel whose client limit is ten times the server's, so what a
    server refuses for size is refused by the server, not by the client.
    """

    def __init__(self) -> None:
        self._opened: list[tuple[object, object]] = []

    def _connect(self, server, port: int, max_message_bytes: int):
        import grpc

        from cvfl.transport.wire import channel_options

        channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=channel_options(10 * max_message_bytes))
        self._opened.append((server, channel))
        return channel

    def mec(self, fleet, max_message_bytes: int):
        """Return a channel to the MEC service of ``fleet`` (a ``RemoteFleet``), served with that message limit."""
        from cvfl.server.service import serve

        server, port = serve(fleet, "127.0.0.1:0", max_message_bytes)
        return self._connect(server, port, max_message_bytes)

    def head(self, service, max_message_bytes: int):
        """Return a channel to a cluster-head's V2V ``service`` (a ``HeadService``), served with that limit."""
        from cvfl.transport import aio
        from cvfl.transport.wire import server_options

        server, port = aio.serve(service.handlers(), "127.0.0.1:0", server_options(max_message_bytes, 64))
        return self._connect(server, port, max_message_bytes)

    def close(self) -> None:
        for server, channel in reversed(self._opened):
            channel.close()
            server.stop(None)
        self._opened.clear()


@pytest.fixture
def grpc_loopback() -> Iterator[GrpcLoopback]:
    """cvfl's gRPC services on loopback (``grpc_loopback.mec(fleet, limit)``, ``.head(service, limit)``)."""
    loopback = GrpcLoopback()
    yield loopback
    loopback.close()


# --- cvfl-server and cvfl-vehicle processes ------------------------------------------------


class CvflServer:
    """A ``cvfl-server --events`` process, read one event at a time, and the vehicles started for it.

    ``popen`` starts a process (default :class:`subprocess.Popen`; a network-namespace
    test bed passes its own). The server's log is ``directory / "server.log"``, its
    outputs go to ``directory / "out"``; :meth:`stop` ends every process started here.
    After ``timeout_s`` the server is killed: a hung run fails its test (the event
    stream ends) instead of hanging the suite.
    """

    def __init__(
        self,
        config: Config,
        directory: Path,
        listen: str = "127.0.0.1:0",
        popen: Callable[..., subprocess.Popen] = subprocess.Popen,
        timeout_s: float = SERVER_TIMEOUT_S,
        server_args: Sequence[str] = (),
        tls: bool = True,
    ) -> None:
        self.directory, self.out, self.log = directory, directory / "out", directory / "server.log"
        self.vehicles: list[subprocess.Popen] = []
        self._logs = [open(self.log, "w")]
        dump_config(config, directory / "config.toml")
        # mutual TLS, as the programs run by default: a PKI in DIR/tls (kept for a resumed server in the same DIR)
        host = listen.rsplit(":", 1)[0]
        self.tls_dir = (
            run_pki(
                directory / "tls",
                config.run.vehicles,
                reuse=True,
                server_names=(host,) if host not in ("127.0.0.1", "localhost", "0.0.0.0") else (),
            )
            if tls
            else None
        )
        self._tls = ["--tls-dir", str(self.tls_dir)] if tls else ["--insecure"]
        self._next_auto = 0  # with TLS, 'auto' vehicles get certificates 0, 1, … in start order
        self._allowed = [
            *(["--allow-task", config.run.task] if config.run.task else []),
            *(["--allow-algorithm", config.run.algorithm] if ":" in config.run.algorithm else []),
        ]
        self.process = popen(
            [
                *program_command("cvfl.cli.server"),
                "--listen",
                listen,
                "--config",
                str(directory / "config.toml"),
                "--out",
                str(self.out),
                "--events",
                "--log-level",
                "INFO",
                *self._tls,
                *server_args,
            ],
            stdout=subprocess.PIPE,
            stderr=self._logs[0],
            text=True,
        )
        self._watchdog = threading.Timer(timeout_s, self.process.kill)
        self._watchdog.daemon = True
        self._watchdog.start()
        try:
            self.address = self.next("listening")["address"]
        except BaseException:
            self.stop()
            raise

    def next(self, kind: str) -> dict:
        """Return the server's next event of ``kind``; fail when the run ends (or the server exits) first."""
        for line in self.process.stdout:
            event = json.loads(line)
            if event["event"] == kind:
                return event
            if event["event"] == "done":
                break
        raise AssertionError(f"the server ended before a {kind!r} event; see {self.log}")

    def start_vehicle(
        self,
        *options: str,
        vehicle_id: int | str = "auto",
        log_name: str | None = None,
        popen: Callable[..., subprocess.Popen] | None = None,
        vehicle_ids: str | None = None,
    ) -> subprocess.Popen:
        """Return a started ``cvfl-vehicle`` of this server (``--vehicle-id``, then ``options``), logging to a file.

        With TLS, vehicle ``k`` gets ``--tls-dir`` (its ``vehicle-k.*``); an 'auto' one gets the
        next certificate's three files and finds its id in the certificate. ``vehicle_ids``
        (e.g. ``"0-2"``) starts one process hosting those vehicles instead (``--vehicle-ids``).
        """
        name = log_name or f"vehicle-{vehicle_id}-{time.monotonic_ns()}.log"  # a restarted vehicle: a new log
        self._logs.append(open(self.directory / name, "w"))
        tls = self._tls
        identity = ["--vehicle-ids", vehicle_ids] if vehicle_ids is not None else ["--vehicle-id", str(vehicle_id)]
        if self.tls_dir is not None and vehicle_id == "auto" and vehicle_ids is None:
            files = vehicle_files(self.tls_dir, self._next_auto)
            self._next_auto += 1
            tls = ["--tls-ca", str(files.ca), "--tls-cert", str(files.cert), "--tls-key", str(files.key)]
        vehicle = (popen or subprocess.Popen)(
            [
                *program_command("cvfl.cli.vehicle"),
                "--server",
                self.address,
                *identity,
                "--log-level",
                "INFO",
                *tls,
                *self._allowed,
                *options,
            ],
            stdout=subprocess.DEVNULL,
            stderr=self._logs[-1],
        )
        self.vehicles.append(vehicle)
        return vehicle

    def metrics(self) -> list[dict]:
        """Return the rounds the server wrote to ``out/metrics.jsonl``."""
        return [json.loads(line) for line in (self.out / "metrics.jsonl").read_text().splitlines()]

    def stop(self) -> None:
        """Stop the server and every vehicle started here (those still running); close their logs."""
        self._watchdog.cancel()
        stop_all([self.process, *self.vehicles])
        for handle in self._logs:
            handle.close()

    def __enter__(self) -> CvflServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def revoke_mid_run(server: CvflServer, vehicle_id: int, after_round: int = 2) -> dict:
    """Revoke ``vehicle_id``'s certificate once round ``after_round`` is done, reload the server (SIGHUP), and
    return the run's summary; fail unless the server ends well and never schedules it again two rounds on."""
    from cvfl.transport import pki

    while server.next("round")["metrics"]["round"] < after_round:
        pass
    pki.revoke(server.tls_dir, vehicle_id)
    server.process.send_signal(signal.SIGHUP)
    return run_goes_on_without(server, vehicle_id, after_round)


def run_goes_on_without(server: CvflServer, vehicle_id: int, after_round: int) -> dict:
    """Return the run's summary once it is done; fail unless the server ends well and never schedules revoked
    ``vehicle_id`` two rounds after ``after_round``, and the vehicle counts as lost."""
    summary = server.next("done")["summary"]
    assert server.process.wait(timeout=60) == 0
    later = [m for m in server.metrics() if m["round"] >= after_round + 2]
    assert later and all(vehicle_id not in {v for v, _ in m["members"]} | set(m["cluster_heads"]) for m in later)
    assert summary["vehicles_lost"] == 1
    return summary


@pytest.fixture
def cvfl_server(tmp_path) -> Iterator[Callable[..., CvflServer]]:
    """``cvfl_server(config, directory=tmp_path, listen=..., popen=...)``: a listening :class:`CvflServer`.

    Every server started (and its vehicles) is stopped when the test ends, also when it failed.
    """
    servers: list[CvflServer] = []

    def start(config: Config, directory: Path | None = None, **kwargs) -> CvflServer:
        servers.append(CvflServer(config, directory or tmp_path, **kwargs))
        return servers[-1]

    yield start
    for server in servers:
        server.stop()


# --- label sets of the real data sets' sizes (partition tests) --------------------------------

MNIST_TRAIN_COUNTS = [5923, 6742, 5958, 6131, 5842, 5421, 5918, 6265, 5851, 5949]  # MNIST's real class counts
MNIST_TEST_COUNTS = [980, 1135, 1032, 1010, 982, 892, 958, 1028, 974, 1009]


def shuffled_labels(counts, seed: int = 0) -> np.ndarray:
    """Return a shuffled label array with ``counts[c]`` labels of class ``c``."""
    return np.random.default_rng(seed).permutation(np.repeat(np.arange(len(counts)), counts))


# --- launch ≡ simulate ---------------------------------------------------------------------

RANDOM_HEADS = f"{Path(__file__).resolve().parents[1] / 'examples' / 'random_heads.py'}:make_algorithm"
"""``run.algorithm`` of the worked plug-in example, by absolute file path."""


def assert_same_metrics(networked: list[dict], simulated: list[dict]) -> None:
    """Fail unless both runs have the same rounds with equal values in every field but the wall-clock timings."""
    from cvfl.server.engine import metric_differences

    assert len(networked) == len(simulated)
    differences = metric_differences(networked, simulated)
    assert not differences, differences[:5]  # (round, field, networked, simulated)
