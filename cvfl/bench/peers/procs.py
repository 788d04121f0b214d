"""A row's processes: started in a session of their own, measured while they run, all killed at the end.

:func:`run_measured` starts a command as the leader of a new session and process group, and every
``period_s`` sums the PSS (``/proc/PID/smaps_rollup``) of all its processes: the session's, and any
descendant that left it. It ends them all however the row ends — done, failed, timed out or
interrupted (Ctrl-C, SIGTERM): SIGTERM to each process group seen, then SIGKILL to whatever is left.
CPU seconds are each process's user + system time as last sampled (so a process that ends between
two samples loses at most ``period_s`` of it), or the leader's rusage with its reaped children if larger.
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

_TICKS = os.sysconf("SC_CLK_TCK")


@dataclass
class Measured:
    """What one command cost: when it started, its exit code, peak total PSS, CPU seconds, processes seen."""

    started: float  # time.time() just before the spawn
    returncode: int | None  # None: killed at the timeout
    peak_pss_mib: float
    cpu_s: float
    processes: int
    timed_out: bool = False
    pids: set[int] = field(default_factory=set)


def _stat(pid: int) -> tuple[int, int, int, float] | None:
    """Return (ppid, pgid, sid, cpu seconds) of ``pid``, or None if it is gone."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = raw[raw.rindex(")") + 2 :].split()  # after "pid (comm) "
    return int(fields[1]), int(fields[2]), int(fields[3]), (int(fields[11]) + int(fields[12])) / _TICKS


def _pss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


class Tree:
    """The processes of one session leader: its session, and every descendant, as seen so far."""

    def __init__(self, leader: int) -> None:
        self.leader = leader
        self.seen: set[int] = {leader}
        self.groups: set[int] = {leader}
        self.cpu_s: dict[int, float] = {}

    def members(self) -> list[int]:
        """Return the live processes of the tree now (and remember them)."""
        stats = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit() and (s := _stat(int(entry))) is not None:
                stats[int(entry)] = s
        live = {p for p, s in stats.items() if s[2] == self.leader or p in self.seen}
        grew = True
        while grew:  # descendants that left the session (setsid) are still the tree's
            extra = {p for p, s in stats.items() if s[0] in live and p not in live}
            live |= extra
            grew = bool(extra)
        for p in live:
            self.seen.add(p)
            self.groups.add(stats[p][1])
            self.cpu_s[p] = stats[p][3]
        return sorted(live)

    def kill(self, grace_s: float = 3.0) -> None:
        """End every process of the tree: SIGTERM to its groups, then SIGKILL to whatever is left."""
        self.members()
        for group in self.groups:
            try:
                os.killpg(group, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                pass
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and self.alive():
            time.sleep(0.05)
        for pid in self.alive():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def alive(self) -> list[int]:
        """Return the processes seen that still run (zombies excluded)."""
        found = []
        for pid in self.seen:
            try:
                state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except (OSError, IndexError):
                continue
            if state not in ("Z", "X"):
                found.append(pid)
        return found


def run_measured(
    command: Sequence[str],
    *,
    timeout_s: float,
    log: Path,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    period_s: float = 0.2,
) -> Measured:
    """Run ``command`` to its end (or ``timeout_s``) while sampling its processes; end them all, however it ends."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.time()
    with open(log, "wb") as sink:
        process = subprocess.Popen(
            list(command), stdout=sink, stderr=subprocess.STDOUT, env=env, cwd=cwd, start_new_session=True
        )
    tree = Tree(process.pid)
    peak_kib = 0
    stop = threading.Event()

    def sample() -> None:
        nonlocal peak_kib
        while not stop.is_set():
            peak_kib = max(peak_kib, sum(_pss_kib(p) for p in tree.members()))
            stop.wait(period_s)

    sampler = threading.Thread(target=sample, name="pss-sampler", daemon=True)
    sampler.start()
    timed_out = False
    try:
        deadline = time.monotonic() + timeout_s
        while process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        timed_out = process.poll() is None
    finally:
        stop.set()
        sampler.join()
        tree.kill()
        process.wait()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    rusage = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)  # the leader and its reaped
    return Measured(
        started=started,
        returncode=None if timed_out else process.returncode,
        peak_pss_mib=peak_kib / 1024,
        cpu_s=max(sum(tree.cpu_s.values()), rusage),
        processes=len(tree.seen),
        timed_out=timed_out,
        pids=set(tree.seen),
    )
