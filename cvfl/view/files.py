"""A run directory read as it grows: whole lines of ``rounds.jsonl`` and ``metrics.jsonl``, and ``summary.json``.

The files are the source of truth, live or finished: a line counts once its newline is written (a partial last
line is a round still being written), a file that shrinks or is replaced (``--force``) starts the reading over.
Everything read back is input: a line too long, not JSON, or not a round's record is left out and logged once.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("cvfl.view")

MAX_LINE_BYTES = 8 << 20  # one round's record of 10,000 vehicles is about 2 MiB
MAX_READ_BYTES = 64 << 20  # read per refresh: a long run's file catches up over several polls
MAX_JSON_BYTES = 4 << 20  # summary.json, config.toml
MAX_VEHICLES = 100_000
ROUND_FIELDS = ("x_m", "y_m", "role", "head", "version", "preferred", "rbs", "outcome", "cause")


def split_lines(pending: bytes, chunk: bytes) -> tuple[list[bytes], bytes]:
    """Return the whole lines of ``pending + chunk`` (without their newline) and the partial rest after them."""
    data = pending + chunk
    *lines, rest = data.split(b"\n")
    return lines, rest


def round_number(record: object) -> int | None:
    """Return the ``round`` (≥ 1) of a record read back from disk, None if it has none."""
    if not isinstance(record, dict):
        return None
    value = record.get("round")
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 1 else None


def check_state(record: dict) -> str | None:
    """Return why a ``rounds.jsonl`` record is not one round's state (columns of one length K), None if it is."""
    if round_number(record) is None:
        return "no round number ≥ 1"
    lengths = set()
    for name in ROUND_FIELDS:
        column = record.get(name)
        if not isinstance(column, list):
            return f"{name} is not a list"
        lengths.add(len(column))
    if len(lengths) != 1 or lengths.pop() > MAX_VEHICLES:
        return "its columns differ in length"
    for name in ("x_m", "y_m"):
        if not all(v is None or (isinstance(v, (int, float)) and math.isfinite(v)) for v in record[name]):
            return f"{name} holds a value that is no finite number"
    return None


@dataclass
class JsonLines:
    """The whole lines of one JSON-lines file read so far, tailed by :meth:`refresh`."""

    path: Path
    records: list[dict] = field(default_factory=list)
    offset: int = 0
    pending: bytes = b""
    identity: tuple[int, int] | None = None
    skipping: bool = False  # inside a line longer than MAX_LINE_BYTES: dropped up to its newline

    def refresh(self) -> tuple[bool, bool]:
        """Read what was appended since the last call; return (started over, new records)."""
        try:
            stat = os.stat(self.path)
        except FileNotFoundError:
            if self.identity is None:
                return False, False
            self._restart(None)
            return True, False
        identity = (stat.st_dev, stat.st_ino)
        restarted = False
        if identity != self.identity or stat.st_size < self.offset:
            restarted = self.identity is not None  # a file seen for the first time is no restart
            if restarted:
                log.info("%s was replaced or shrank: reading it again", self.path)
            self._restart(identity)
        if stat.st_size == self.offset:
            return restarted, False
        with open(self.path, "rb") as handle:
            handle.seek(self.offset)
            chunk = handle.read(min(stat.st_size - self.offset, MAX_READ_BYTES))
        self.offset += len(chunk)
        lines, self.pending = split_lines(self.pending, chunk)
        before = len(self.records)
        for line in lines:
            if self.skipping:
                self.skipping = False
                continue
            self._add(line)
        if len(self.pending) > MAX_LINE_BYTES:
            log.warning("%s: a line longer than %d bytes is left out", self.path, MAX_LINE_BYTES)
            self.pending, self.skipping = b"", True
        return restarted, len(self.records) > before

    def _restart(self, identity: tuple[int, int] | None) -> None:
        self.records, self.offset, self.pending, self.identity, self.skipping = [], 0, b"", identity, False

    def _add(self, line: bytes) -> None:
        if not line.strip():
            return
        try:
            record = json.loads(line, parse_constant=lambda _: None)  # NaN, ±Infinity: no number a page reads
        except (ValueError, RecursionError):
            log.warning("%s: line %d is not JSON: left out", self.path, len(self.records) + 1)
            return
        if round_number(record) is None:
            log.warning("%s: a line without a round number ≥ 1 is left out", self.path)
            return
        self.records.append(record)


def read_json(path: Path) -> object | None:
    """Return the JSON document at ``path``, None if it is missing, too large or not (yet) whole JSON."""
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            return None
        return json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None


class RunReader:
    """A run directory's rounds, joined by round number: ``{"round", "state", "metrics"}`` items.

    ``state`` is the round's record of ``rounds.jsonl``, ``metrics`` its row of ``metrics.jsonl``; either is None
    until written. Thread-safe; :meth:`refresh` reads the files at most every ``min_interval_s``.
    """

    def __init__(self, directory: str | Path, min_interval_s: float = 0.4) -> None:
        self.directory = Path(directory)
        self.min_interval_s = min_interval_s
        self._rounds = JsonLines(self.directory / "rounds.jsonl")
        self._metrics = JsonLines(self.directory / "metrics.jsonl")
        self._lock = threading.Lock()
        self._last = -math.inf
        self._summary_key: tuple[float, int] | None = None
        self.summary: object | None = None
        self.generation = 0  # grows when a file started over: what was served before is void
        self.version = 0  # grows with every change
        self._items: dict[int, dict] = {}
        self._bad: set[int] = set()

    def refresh(self, force: bool = False) -> None:
        """Read what the run appended since the last refresh (none if the last one was under the interval ago)."""
        with self._lock:
            now = time.monotonic()
            if not force and now - self._last < self.min_interval_s:
                return
            self._last = now
            rounds_over, rounds_new = self._rounds.refresh()
            metrics_over, metrics_new = self._metrics.refresh()
            if rounds_over or metrics_over:
                self.generation += 1
            if rounds_over or metrics_over or rounds_new or metrics_new:
                self._items = self._join()
                self.version += 1
            key = self._stat(self.directory / "summary.json")
            if key != self._summary_key:
                summary = read_json(self.directory / "summary.json") if key else None
                if key is None or summary is not None:  # a summary half written is read at the next poll
                    self._summary_key, self.summary = key, summary
                    self.version += 1

    def items(self, first: int = 1) -> list[dict]:
        """Return the rounds from ``first`` on, in order."""
        with self._lock:
            return [self._items[r] for r in sorted(self._items) if r >= first]

    def config_text(self) -> str | None:
        """Return the run's ``config.toml``, None while it is missing."""
        path = self.directory / "config.toml"
        try:
            return path.read_text() if path.stat().st_size <= MAX_JSON_BYTES else None
        except (OSError, UnicodeDecodeError):
            return None

    def _join(self) -> dict[int, dict]:
        items: dict[int, dict] = {}
        for record in self._metrics.records:
            r = round_number(record)
            if r is not None:
                items[r] = {"round": r, "state": None, "metrics": record}
        for record in self._rounds.records:
            r = round_number(record)
            if r is None:
                continue
            why = check_state(record)
            if why is not None:
                if r not in self._bad:
                    log.warning("rounds.jsonl: round %d left out: %s", r, why)
                    self._bad.add(r)
                continue
            items.setdefault(r, {"round": r, "state": None, "metrics": None})["state"] = record
        return items

    @staticmethod
    def _stat(path: Path) -> tuple[float, int] | None:
        try:
            stat = path.stat()
        except OSError:
            return None
        return stat.st_mtime, stat.st_size
