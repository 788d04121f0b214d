"""A run's output directory: held exclusively, checked writable up front, never left corrupt.

``config.toml`` and ``summary.json`` are replaced atomically; each line of
``metrics.jsonl`` is one write, flushed and synced; a resumed run first cuts
``metrics.jsonl`` back to the checkpointed rounds (a crash may have left a
truncated or an extra line). An ``.lock`` file, locked with ``flock`` while the
run writes, keeps a second server or simulation out and names the holder.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import tempfile
from pathlib import Path
from typing import Literal

from cvfl.common.config import Config, load_config
from cvfl.common.errors import CvflError
from cvfl.server.checkpoint import CHECKPOINT, Checkpoint, load_checkpoint, save_checkpoint

Mode = Literal["new", "resume", "force"]
OUTPUTS = ("metrics.jsonl", "summary.json", CHECKPOINT)  # what marks a directory as holding a run


class RunOutputs:
    """The output directory of one run, locked from :meth:`open` until :meth:`close`."""

    def __init__(self, directory: str | Path, mode: Mode = "new", config: Config | None = None) -> None:
        if mode not in ("new", "resume", "force"):
            raise ValueError(f"mode must be new, resume or force, got {mode!r}")
        self.directory = Path(directory)
        self.mode = mode
        self.config = config  # a resumed run must be given its own configuration
        self._lock_file = None
        self._metrics = None
        self.checkpoint: Checkpoint | None = None  # what a resumed run continues from
        self.previous_metrics: list[dict] = []  # the resumed run's rounds so far

    def open(self) -> RunOutputs:
        """Take the directory: create it, check it is writable, lock it, and apply the mode; return self."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            probe = tempfile.NamedTemporaryFile(dir=self.directory, prefix=".write-test-")
            probe.close()
        except OSError as exc:
            raise CvflError(f"cannot write to the output directory {self.directory}: {exc.strerror or exc}") from None
        self._lock()
        try:
            self._apply_mode()
            self._metrics = open(self.directory / "metrics.jsonl", "a" if self.mode == "resume" else "w")
        except BaseException:
            self.close()
            raise
        return self

    def _lock(self) -> None:
        path = self.directory / ".lock"
        handle = open(path, "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            handle.close()
            raise CvflError(f"the output directory {self.directory} is in use by another cvfl run (pid {holder})") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        self._lock_file = handle

    def _apply_mode(self) -> None:
        present = [name for name in OUTPUTS if (self.directory / name).exists()]
        if self.mode == "new" and present:
            raise CvflError(f"{self.directory} already holds a run ({', '.join(present)}): "
                            f"--resume continues it, --force starts over")
        if self.mode == "force":
            for name in present:
                (self.directory / name).unlink()
        if self.mode == "resume":
            self.checkpoint = load_checkpoint(self.directory)
            if self.checkpoint is None:
                raise CvflError(f"nothing to resume in {self.directory}: no {CHECKPOINT} (start it without --resume)")
            stored = self.directory / "config.toml"
            if self.config is not None and stored.is_file() and load_config(stored) != self.config:
                raise CvflError(f"--resume needs the run's own configuration: {stored} differs from the one given")
            self.previous_metrics = self._cut_metrics(self.checkpoint.round_index)

    def _cut_metrics(self, rounds: int) -> list[dict]:
        """Return the first ``rounds`` whole lines of metrics.jsonl, the file rewritten to hold only them."""
        path = self.directory / "metrics.jsonl"
        kept = []
        for line in (path.read_text().splitlines() if path.exists() else []):
            try:
                kept.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a crash: it and anything after are redone
            if len(kept) == rounds:
                break
        if len(kept) < rounds:
            raise CvflError(f"{path} has {len(kept)} whole rounds, its checkpoint {rounds}: cannot resume")
        self.write_atomic("metrics.jsonl", "".join(json.dumps(m) + "\n" for m in kept))
        return kept

    def append_metrics(self, metrics: dict) -> None:
        """Write one round's metrics as one whole line, synced to disk."""
        self._guard("metrics.jsonl", lambda: self._write_line(json.dumps(metrics) + "\n"))

    def _write_line(self, line: str) -> None:
        self._metrics.write(line)
        self._metrics.flush()
        os.fsync(self._metrics.fileno())

    def save_checkpoint(self, checkpoint: Checkpoint) -> None:
        self._guard("checkpoint.npz", lambda: save_checkpoint(self.directory, checkpoint))

    def write_atomic(self, name: str, text: str) -> None:
        """Replace ``name`` by ``text`` atomically (temp file, fsync, rename)."""
        def write() -> None:
            handle, temporary = tempfile.mkstemp(prefix=f".{name}-", dir=self.directory)
            try:
                os.fchmod(handle, 0o644)  # an output, readable like any other file (mkstemp makes 0600)
                with os.fdopen(handle, "w") as file:
                    file.write(text)
                    file.flush()
                    os.fsync(file.fileno())
                os.replace(temporary, self.directory / name)
            except BaseException:
                Path(temporary).unlink(missing_ok=True)
                raise

        self._guard(name, write)

    def _guard(self, name: str, write) -> None:
        try:
            write()
        except OSError as exc:
            reason = "the disk is full" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
            raise CvflError(f"cannot write {self.directory / name}: {reason}; the checkpoint of the last "
                            f"complete round is intact (--resume continues from it)") from None

    def close(self) -> None:
        """Release the directory (idempotent)."""
        if self._metrics is not None:
            self._metrics.close()
            self._metrics = None
        if self._lock_file is not None:
            self._lock_file.close()  # closing the descriptor releases the flock
            self._lock_file = None

    def __enter__(self) -> RunOutputs:
        return self.open() if self._lock_file is None else self

    def __exit__(self, *exc) -> None:
        self.close()
