"""A row's processes: started in a session of their own, measured while they run, all killed at the end.

:func:`run_measured` starts a command as the leader of a new session and process group, and every
``period_s`` sums the PSS (``/proc/PID/smaps_rollup``) of all its processes: the session's, and any
descendant that left it. A sample that takes longer than a tenth of the period stretches it: the
sampler, in the bench's own process, takes at most a tenth of a core. It ends them all however the
row ends — done, failed, timed out or interrupted (Ctrl-C, SIGTERM): SIGTERM to each process group
seen, then SIGKILL to whatever is left. CPU seconds are each process's user + system time as last
sampled (so a process that ends between two samples loses at most a period of it), or the leader's
rusage with its reaped children if larger.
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
    samples: int = 0  # PSS samples taken
    sampler_cpu_s: float = 0.0  # the sampler's own CPU time (in the bench's process, not the row's)
    most_processes: int = 0  # the most of its processes that ran at once
    overrun: bool = False  # ended because more than max_processes ran at once


@dataclass(frozen=True)
class _Stat:
    """One process as /proc/PID/stat shows it: its parent, group, session, state, CPU seconds and start time."""

    ppid: int
    pgid: int
    sid: int
    state: str
    cpu_s: float
    start: int  # clock ticks after boot: with the pid, the process's identity (pids are reused)


def _stat(pid: int) -> _Stat | None:
    """Return what /proc says of ``pid``, or None if it is gone."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
        fields = raw[raw.rindex(")") + 2 :].split()  # after "pid (comm) "
        cpu_s = (int(fields[11]) + int(fields[12])) / _TICKS
        return _Stat(int(fields[1]), int(fields[2]), int(fields[3]), fields[0], cpu_s, int(fields[19]))
    except (OSError, ValueError, IndexError):
        return None


def _pss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


class Tree:
    """The processes of one session leader: its session, and every descendant, as seen so far.

    A process is known by its pid and start time, so a pid the system gave to another program after one of
    ours ended is never counted, nor signalled.
    """

    def __init__(self, leader: int) -> None:
        self.leader = leader
        self.seen: dict[int, int] = {}  # pid → start time
        self.cpu_s: dict[int, float] = {}

    def members(self) -> dict[int, _Stat]:
        """Return the processes of the tree now, zombies included (and remember them)."""
        stats = {int(e): st for e in os.listdir("/proc") if e.isdigit() and (st := _stat(int(e))) is not None}
        live = {p for p, st in stats.items() if st.sid == self.leader or self.seen.get(p) == st.start}
        grew = True
        while grew:  # descendants that left the session (setsid) are still the tree's
            extra = {p for p, st in stats.items() if st.ppid in live and p not in live}
            live |= extra
            grew = bool(extra)
        for p in live:
            self.seen[p] = stats[p].start
            self.cpu_s[p] = stats[p].cpu_s
        return {p: stats[p] for p in live}

    def running(self) -> dict[int, _Stat]:
        """Return the processes of the tree that still run (not zombies)."""
        return {p: st for p, st in self.members().items() if st.state not in ("Z", "X")}

    def kill(self, grace_s: float = 3.0) -> None:
        """End every process of the tree: SIGTERM to each of their process groups, then SIGKILL to what is left."""
        for group in {st.pgid for st in self.running().values()}:
            try:
                os.killpg(group, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                pass
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and self.running():
            time.sleep(0.05)
        for pid in self.running():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def run_measured(
    command: Sequence[str],
    *,
    timeout_s: float,
    log: Path,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    period_s: float = 0.2,
    max_processes: int | None = None,
) -> Measured:
    """Run ``command`` to its end (or ``timeout_s``, or until more than ``max_processes`` of its processes run at
    once) while sampling its processes; end them all, however it ends."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.time()
    with open(log, "wb") as sink:
        process = subprocess.Popen(
            list(command), stdout=sink, stderr=subprocess.STDOUT, env=env, cwd=cwd, start_new_session=True
        )
    tree = Tree(process.pid)
    peak_kib = 0
    stop = threading.Event()

    samples, sampler_cpu_s, most = 0, 0.0, 0
    overrun = threading.Event()

    def sample() -> None:
        nonlocal peak_kib, samples, sampler_cpu_s, most
        while not stop.is_set():
            tick = time.monotonic()
            running = tree.running()
            peak_kib = max(peak_kib, sum(_pss_kib(p) for p in running))
            most = max(most, len(running))
            if max_processes is not None and len(running) > max_processes:
                overrun.set()
            samples += 1
            sampler_cpu_s = time.thread_time()
            # every period_s, but the sampler takes at most a tenth of the time: with a hundred processes
            # (Flower's deployment engine at 30 clients) one sample reads a hundred smaps_rollup files
            stop.wait(max(period_s, 9 * (time.monotonic() - tick)))

    sampler = threading.Thread(target=sample, name="pss-sampler", daemon=True)
    sampler.start()
    timed_out = False
    try:
        deadline = time.monotonic() + timeout_s
        while process.poll() is None and time.monotonic() < deadline and not overrun.is_set():
            time.sleep(0.05)
        timed_out = process.poll() is None and not overrun.is_set()
    finally:
        stop.set()
        sampler.join()
        tree.kill()
        process.wait()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    rusage = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)  # the leader and its reaped
    return Measured(
        started=started,
        returncode=None if timed_out or overrun.is_set() else process.returncode,
        peak_pss_mib=peak_kib / 1024,
        cpu_s=max(sum(tree.cpu_s.values()), rusage),
        processes=len(tree.seen),
        timed_out=timed_out,
        pids=set(tree.seen),
        samples=samples,
        sampler_cpu_s=sampler_cpu_s,
        most_processes=most,
        overrun=overrun.is_set(),
    )
