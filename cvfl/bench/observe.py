"""``cvfl bench observe``: what watching a run costs — the live view, Prometheus metrics and tracking — per round.

The same config and seed run as ``cvfl launch`` (or ``cvfl simulate``) processes, plain and *watched*: with
``--dashboard`` followed by one event-stream client, ``--metrics-listen`` scraped every second, and both
tracking stores (``tracking.tensorboard``, ``tracking.mlflow`` to a file store). The runs alternate A B B A …,
so a drift of the machine falls on both. A round's time is taken from outside the run: when its line lands in
``metrics.jsonl`` (polled every millisecond), less when the previous one did, so the work a round's end does for
the observers (tracking's hand-over, the monitor) is inside it. Round 1 (warm-up) is left out. The cost is the
watched runs' mean round time over the plain runs', pooled and paired by round; every watched run must have the
plain run's non-timing metrics.
"""

from __future__ import annotations

import json
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from cvfl.core.config import Config, dump_config
from cvfl.launch import program_command
from cvfl.server.engine import metric_differences

POLL_S = 0.001  # how often metrics.jsonl's size is looked at
SCRAPE_EVERY_S = 15.0  # Prometheus' default scrape interval


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Watchers:
    """One event-stream client of the live view and one scraper of the metrics endpoint, on threads."""

    def __init__(self, dashboard: str | None, metrics: str | None, scrape_every_s: float = SCRAPE_EVERY_S) -> None:
        self.stop = threading.Event()
        self.events = self.scrapes = 0
        self.scrape_every_s = scrape_every_s
        self.cpu_s = 0.0  # the clients' own CPU time (each thread's), not the run's
        self._cpu_lock = threading.Lock()
        self.threads = []
        if dashboard is not None:
            self.threads.append(threading.Thread(target=self._follow, args=(dashboard,), daemon=True))
        if metrics is not None:
            self.threads.append(threading.Thread(target=self._scrape, args=(metrics,), daemon=True))
        for thread in self.threads:
            thread.start()

    def _follow(self, url: str) -> None:
        try:
            self._following(url)
        finally:
            self._count_cpu()

    def _count_cpu(self) -> None:
        with self._cpu_lock:
            self.cpu_s += time.thread_time()

    def _following(self, url: str) -> None:
        while not self.stop.is_set():
            try:
                with urllib.request.urlopen(url, timeout=2) as stream:  # noqa: S310 — our own loopback view
                    for line in stream:
                        self.events += line.startswith(b"event:")
                        if self.stop.is_set():
                            return
            except OSError:
                time.sleep(0.05)  # the view is not up yet, or went with its run

    def _scrape(self, url: str) -> None:
        # the first scrape as soon as the endpoint answers, then one every interval: even a short run is scraped
        try:
            while not self.stop.is_set():
                try:
                    with urllib.request.urlopen(url, timeout=2) as page:  # noqa: S310
                        self.scrapes += bool(page.read())
                except OSError:
                    if self.stop.wait(0.05):  # the server is not listening yet
                        return
                    continue
                if self.stop.wait(self.scrape_every_s):
                    return
        finally:
            self._count_cpu()

    def close(self) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=3)


def _timed_run(command: list[str], out: Path, timeout_s: float) -> tuple[list[float], float]:
    """Run ``command``; return the times (monotonic, s) at which each line of ``out``/metrics.jsonl landed, and the
    run's whole wall time."""
    path = out / "metrics.jsonl"
    landed: list[float] = []
    seen = 0
    started = time.monotonic()
    said = out.with_suffix(".stderr")  # a file, not a pipe: a run that logs much never blocks on it
    with open(said, "w") as stderr:
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        while True:
            finished = process.poll() is not None
            size = path.stat().st_size if path.exists() else 0
            if size != seen:
                lines = path.read_bytes().count(b"\n")
                now = time.monotonic()
                landed.extend([now] * (lines - len(landed)))
                seen = size
            if finished:
                break
            if time.monotonic() - started > timeout_s:
                raise RuntimeError(f"{command[:3]} did not finish in {timeout_s:.0f} s")
            time.sleep(POLL_S)
        if process.returncode != 0:
            tail = said.read_text()[-400:]
            raise RuntimeError(f"{' '.join(command[:4])} … exited {process.returncode}: {tail}")
    finally:
        if process.poll() is None:
            process.kill()
        process.wait()
    return landed, time.monotonic() - started


def _metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


OBSERVERS = ("view", "metrics", "tracking")


def run_observe_bench(
    config: Config,
    pairs: int = 3,
    transport: str = "launch",
    observers: tuple[str, ...] | None = None,
    timeout_s: float = 900.0,
    scrape_every_s: float = SCRAPE_EVERY_S,
) -> dict:
    """Return the per-round cost of watching ``config``'s run over ``transport`` (``launch`` or ``simulate``) with
    ``observers`` (of :data:`OBSERVERS`; metrics only with launch; default: all that the transport has): ``pairs``
    plain and ``pairs`` watched runs, alternated A B B A; the metrics endpoint scraped every ``scrape_every_s``."""
    if not scrape_every_s > 0:
        raise ValueError(f"the scrape interval must be > 0 s, got {scrape_every_s:g}")
    if transport not in ("launch", "simulate"):
        raise ValueError(f"transport must be launch or simulate, got {transport!r}")
    if observers is None:
        observers = tuple(o for o in OBSERVERS if transport == "launch" or o != "metrics")
    if not observers or set(observers) - set(OBSERVERS):
        raise ValueError(f"observers are some of {', '.join(OBSERVERS)}, got {', '.join(observers) or 'none'}")
    if "metrics" in observers and transport != "launch":
        raise ValueError("--metrics-listen is the networked processes': observe metrics with transport launch")
    if config.run.rounds < 3:
        raise ValueError("observe needs at least 3 rounds: round 1 is warm-up, and a round's time is a difference")
    order = [watched for i in range(pairs) for watched in ((False, True) if i % 2 == 0 else (True, False))]
    rounds: dict[bool, list[np.ndarray]] = {False: [], True: []}
    walls: dict[bool, list[float]] = {False: [], True: []}
    seen = {"events": 0, "scrapes": 0, "client_cpu_s": 0.0}
    reference: list[dict] | None = None
    same = True
    with tempfile.TemporaryDirectory(prefix="cvfl-observe-") as tmp:
        config_path = Path(tmp) / "config.toml"
        dump_config(config, config_path)
        for index, watched in enumerate(order):
            out = Path(tmp) / f"run{index}"
            command = [*program_command("cvfl.cli.main"), transport, "--config", str(config_path)]
            command += ["--out", str(out), "--quiet"]
            watchers = None
            if watched:
                view, metrics = _free_port(), _free_port()
                if "view" in observers:
                    command += ["--dashboard", f"127.0.0.1:{view}"]
                if "tracking" in observers:
                    command += ["--set", f"tracking.tensorboard={Path(tmp) / 'tb'}"]
                    command += ["--set", f"tracking.mlflow=file:{Path(tmp) / 'mlruns'}"]
                if "metrics" in observers:
                    command += ["--metrics-listen", f"127.0.0.1:{metrics}"]
                watchers = _Watchers(
                    f"http://127.0.0.1:{view}/api/events" if "view" in observers else None,
                    f"http://127.0.0.1:{metrics}/metrics" if "metrics" in observers else None,
                    scrape_every_s,
                )
            try:
                landed, wall = _timed_run(command, out, timeout_s)
            finally:
                if watchers is not None:
                    watchers.close()
                    seen["events"] += watchers.events
                    seen["scrapes"] += watchers.scrapes
                    seen["client_cpu_s"] += watchers.cpu_s
            rounds[watched].append(np.diff(landed)[1:])  # round 2 on: round 1 is warm-up
            walls[watched].append(wall)
            history = _metrics(out)
            if reference is None:
                reference = history
            same = same and not metric_differences(history, reference)
    plain, watched_ = (np.array(rounds[w]) for w in (False, True))
    paired = watched_.mean(axis=0) / plain.mean(axis=0)  # per round, over the runs: the rounds' content cancels
    return {
        "transport": transport,
        "observers": ",".join(observers),
        "vehicles": config.run.vehicles,
        "rounds": config.run.rounds,
        "runs_each": pairs,
        "plain_s_per_round": float(plain.mean()),
        "watched_s_per_round": float(watched_.mean()),
        "cost_pooled": float(watched_.mean() / plain.mean() - 1.0),
        "cost_paired_by_round": float(np.exp(np.mean(np.log(paired))) - 1.0),
        "plain_run_wall_s": float(np.mean(walls[False])),
        "watched_run_wall_s": float(np.mean(walls[True])),
        "events_streamed": seen["events"],
        "metrics_scrapes": seen["scrapes"],
        "scrape_every_s": scrape_every_s,
        # what the bench's own clients (the event stream's reader, the scraper) used, a watched run's mean
        "client_cpu_s_per_run": seen["client_cpu_s"] / pairs,
        "same_non_timing_metrics": same,
    }
