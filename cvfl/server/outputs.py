"""A run's output directory: held exclusively, checked writable up front, never left corrupt.

``config.toml`` and ``summary.json`` are replaced atomically; each line of
``metrics.jsonl`` and ``rounds.jsonl`` is one write, flushed and synced; a resumed run
first cuts both back to the checkpointed rounds (a crash may have left a truncated or an
extra line). An ``.lock`` file, locked with ``flock`` while the
run writes, keeps a second server or simulation out and names the holder; the
lock is taken before anything in the directory is changed, and ``cvfl launch``
takes it before its server starts and hands it over (``--lock-fd``).
:func:`check_outputs` refuses what a run could not do, changing nothing, before
its start-up; :meth:`RunOutputs.open` checks again under the lock.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Literal, TextIO

from cvfl.core.config import Config, dumps_config, load_config, to_dict, without_tracking
from cvfl.core.errors import CheckpointError, OutputDirError

if TYPE_CHECKING:
    from cvfl.server.checkpoint import Checkpoint

Mode = Literal["new", "resume", "force"]
CHECKPOINT = "checkpoint.npz"  # cvfl.server.checkpoint's file, named here: checking a directory needs no torch
OUTPUTS = ("metrics.jsonl", "summary.json", CHECKPOINT)  # what marks a directory as holding a run
ROUNDS = "rounds.jsonl"  # what happened to every vehicle each round (cvfl.rounds.record)
LOCK = ".lock"
_LOCK_RETRY_S = 0.2  # another process's probe (cvfl status, check_outputs) holds a shared lock for microseconds


def check_outputs(
    directory: str | Path, mode: Mode, config: Config | None = None, command: str = "cvfl simulate", held: bool = False
) -> None:
    """Return None if a run in ``mode`` may take ``directory``; else raise the one-line error it would get
    (OutputDirError, or CheckpointError: nothing to resume, or not with these options).

    Changes nothing: run before the start-up (torch, the data set), it refuses at once, and
    :meth:`RunOutputs.open` checks again under the lock. ``config`` is the one a resumed run is
    given; ``command`` the program the remedy names; ``held``: the caller holds the lock itself.
    """
    directory = Path(directory)
    if not held and (holder := lock_holder(directory)) is not None:
        raise _in_use(directory, holder)
    present = [name for name in OUTPUTS if (directory / name).exists()]
    if mode == "new" and present:
        raise OutputDirError(
            f"{directory} already holds a run ({', '.join(present)}): --resume continues it, --force starts over"
        )
    if mode == "resume":
        if not (directory / CHECKPOINT).is_file():
            raise CheckpointError(f"nothing to resume in {directory}: no {CHECKPOINT} (start it without --resume)")
        stored = directory / "config.toml"
        if config is not None and stored.is_file():
            if differences := config_differences(load_config(stored), config, stored):
                shown = "; ".join(differences[:4]) + (f"; {len(differences) - 4} more" if len(differences) > 4 else "")
                raise CheckpointError(
                    f"--resume needs the run's own configuration: {shown}; "
                    f"`{command} --out {directory} --resume` with no other options continues it"
                )


def config_differences(stored: Config, given: Config, where: str | Path) -> list[str]:
    """Return ``section.key: STORED in WHERE, GIVEN given`` for every key whose value differs, in config order;
    the tracking keys do not count (where the metrics are also sent: a resumed run may change it)."""
    ours, theirs = to_dict(without_tracking(stored)), to_dict(without_tracking(given))
    return [
        f"{section}.{key}: {_shown(ours[section][key])} in {where}, {_shown(value)} given"
        for section, keys in theirs.items()
        for key, value in keys.items()
        if ours[section][key] != value
    ]


def _shown(value) -> str:
    return json.dumps(value, default=str)


def _in_use(directory: Path, holder: str) -> OutputDirError:
    return OutputDirError(f"the output directory {directory} is in use by another cvfl run (pid {holder})")


def lock_holder(directory: str | Path) -> str | None:
    """Return the pid written in ``directory``'s lock while some process holds it, else None; creates nothing."""
    try:
        handle = open(Path(directory) / LOCK)
    except FileNotFoundError:
        return None
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                return handle.read().strip() or "unknown"
            raise
        return None  # closing the handle drops the shared lock at once


def take_directory(directory: str | Path, lock_fd: int | None = None) -> int:
    """Return a descriptor of ``directory``'s lock, held by this process; the directory made and checked writable.

    ``lock_fd``: the lock's descriptor as inherited from the process that took it (``cvfl launch`` for its
    server); it must be this directory's lock, and is returned (still held) if it is.
    """
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=directory, prefix=".write-test-")
        probe.close()
    except OSError as exc:
        raise OutputDirError(f"cannot write to the output directory {directory}: {exc.strerror or exc}") from None
    path = directory / LOCK
    deadline = time.monotonic() + _LOCK_RETRY_S
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644) if lock_fd is None else lock_fd
        if not _is_file(fd, path) and lock_fd is not None:
            raise OutputDirError(f"--lock-fd {lock_fd} is not the lock of {directory} ({path})")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            busy = exc.errno in (errno.EAGAIN, errno.EACCES)
            if busy and time.monotonic() < deadline:
                if lock_fd is None:
                    os.close(fd)
                time.sleep(0.02)  # a probe's shared lock is gone in microseconds; a run's is not
                continue
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if not busy:
                raise
            raise _in_use(directory, holder) from None
        if _is_file(fd, path):
            break
        os.close(fd)  # the lock file was replaced between open and flock: lock the one the path names now
        if lock_fd is not None:
            raise OutputDirError(f"the lock of {directory} was replaced while --lock-fd {lock_fd} held it")
    pid = f"{os.getpid()}\n".encode()
    os.pwrite(fd, pid, 0)  # the pid first, then the cut: a reader never finds the file empty
    os.ftruncate(fd, len(pid))
    return fd


def _is_file(fd: int, path: Path) -> bool:
    """Return whether descriptor ``fd`` is the file ``path`` names now."""
    try:
        opened, named = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (opened.st_dev, opened.st_ino) == (named.st_dev, named.st_ino)


class RunOutputs:
    """The output directory of one run, locked from :meth:`open` until :meth:`close`."""

    def __init__(
        self,
        directory: str | Path,
        mode: Mode = "new",
        config: Config | None = None,
        command: str = "cvfl simulate",
        lock_fd: int | None = None,
    ) -> None:
        if mode not in ("new", "resume", "force"):
            raise ValueError(f"mode must be new, resume or force, got {mode!r}")
        self.directory = Path(directory)
        self.mode = mode
        self.config = config  # a resumed run must be given its own configuration
        self.command = command  # the program a refusal's remedy names
        self.lock_fd = lock_fd  # the lock, already taken by a parent process (cvfl launch)
        self._lock: int | None = None
        self._metrics: TextIO | None = None
        self._rounds: TextIO | None = None
        self.checkpoint: Checkpoint | None = None  # what a resumed run continues from
        self.previous_metrics: list[dict] = []  # the resumed run's rounds so far

    @property
    def lock_descriptor(self) -> int | None:
        """The descriptor of the directory's lock while open: a forked helper process must close its copy (a flock
        lasts while any descriptor of it is open)."""
        return self._lock

    def open(self) -> RunOutputs:
        """Take the directory: create it, check it is writable, lock it, and apply the mode; return self."""
        self._lock = take_directory(self.directory, self.lock_fd)
        try:
            self._apply_mode()
            self._metrics = open(self.directory / "metrics.jsonl", "a" if self.mode == "resume" else "w")
            self._rounds = open(self.directory / ROUNDS, "a" if self.mode == "resume" else "w")
        except BaseException:
            self.close()
            raise
        return self

    def _apply_mode(self) -> None:
        check_outputs(self.directory, self.mode, self.config, self.command, held=True)
        if self.mode == "resume":
            from cvfl.server.checkpoint import load_checkpoint

            self.checkpoint = load_checkpoint(self.directory)
            if self.checkpoint is None:
                raise CheckpointError(
                    f"nothing to resume in {self.directory}: no {CHECKPOINT} (start it without --resume)"
                )
            self.previous_metrics = self._cut_metrics(self.checkpoint.round_index)
            self._cut_rounds(self.checkpoint.round_index)
            return
        for name in (*OUTPUTS, ROUNDS):  # --force; a new run has none of them
            (self.directory / name).unlink(missing_ok=True)
        # the run's config.toml from the start: never another run's beside this one's metrics
        if self.config is not None:
            self.write_atomic("config.toml", dumps_config(self.config))
        else:
            (self.directory / "config.toml").unlink(missing_ok=True)

    def _cut_metrics(self, rounds: int) -> list[dict]:
        """Return the first ``rounds`` whole lines of metrics.jsonl, the file rewritten to hold only them."""
        path = self.directory / "metrics.jsonl"
        kept = []
        for line in path.read_text().splitlines() if path.exists() else []:
            try:
                kept.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a crash: it and anything after are redone
            if len(kept) == rounds:
                break
        if len(kept) < rounds:
            raise CheckpointError(f"{path} has {len(kept)} whole rounds, its checkpoint {rounds}: cannot resume")
        self.write_atomic("metrics.jsonl", "".join(json.dumps(m) + "\n" for m in kept))
        return kept

    def _cut_rounds(self, rounds: int) -> None:
        """Rewrite rounds.jsonl to hold its whole lines of the first ``rounds`` rounds (fewer: a run from before
        rounds.jsonl, or a disk that filled, keeps what it has; a view shows the rounds it finds)."""
        path = self.directory / ROUNDS
        kept = []
        for line in path.read_text().splitlines() if path.exists() else []:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                break
            if not isinstance(record, dict) or not isinstance(record.get("round"), int) or record["round"] > rounds:
                break
            kept.append(line + "\n")
        self.write_atomic(ROUNDS, "".join(kept))

    def append_metrics(self, metrics: dict) -> None:
        """Write one round's metrics as one whole line, synced to disk."""
        self._guard("metrics.jsonl", lambda: self._write_line(self._metrics, json.dumps(metrics) + "\n"))

    def append_round(self, record: dict) -> None:
        """Write one round's record (:func:`cvfl.rounds.record.round_record`) as one whole line, synced to disk."""
        self._guard(ROUNDS, lambda: self._write_line(self._rounds, json.dumps(record, allow_nan=False) + "\n"))

    def _write_line(self, file: TextIO | None, line: str) -> None:
        if file is None:
            raise RuntimeError(f"{self.directory}: a line appended to run outputs that are not open (call open())")
        file.write(line)
        file.flush()
        os.fsync(file.fileno())

    def save_checkpoint(self, checkpoint: Checkpoint) -> None:
        from cvfl.server.checkpoint import save_checkpoint

        self._guard(CHECKPOINT, lambda: save_checkpoint(self.directory, checkpoint))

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
            raise OutputDirError(
                f"cannot write {self.directory / name}: {reason}; the checkpoint of the last "
                f"complete round is intact (--resume continues from it)"
            ) from None

    def close(self) -> None:
        """Release the directory (idempotent)."""
        for file in (self._metrics, self._rounds):
            if file is not None:
                file.close()
        self._metrics = self._rounds = None
        if self._lock is not None:
            os.close(self._lock)  # the last descriptor of the lock closed releases the flock
            self._lock = None

    def __enter__(self) -> RunOutputs:
        return self.open() if self._lock is None else self

    def __exit__(self, *exc) -> None:
        self.close()
