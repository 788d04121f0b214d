#!/usr/bin/env python3
"""What the live view costs a run: the CPU time of its thread during a real in-process run, one browser attached.

    python scripts/view_cost.py --vehicles 30 --rounds 30

Runs ``cvfl simulate``'s engine (Fashion-MNIST, seed 1) in this process with the view served beside it
(:class:`cvfl.view.serve.Dashboard`, as ``--dashboard`` serves it) and one client reading ``/api/events`` the
whole run, as a browser would; then prints the view thread's CPU time (``/proc/self/task/TID/stat``) against
the process's and the run's wall time. Linux only. The ratio of round times with and without the view is
``cvfl bench``'s to measure; this says where the view's share of the machine stands.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

from cvfl.core.config import load_config
from cvfl.simulation import run_simulation
from cvfl.view.serve import Dashboard


def thread_cpu_s(native_id: int) -> float:
    """Return the user + system CPU seconds of this process's thread ``native_id``."""
    fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=30)
    args = parser.parse_args()
    config = load_config(None, [], vehicles=args.vehicles, rounds=args.rounds, seed=1)
    with tempfile.TemporaryDirectory() as tmp, Dashboard(Path(tmp), "127.0.0.1:0", say=lambda line: None) as view:
        events: list[bytes] = []

        def browser() -> None:
            with urllib.request.urlopen(view.url + "api/events", timeout=3600) as stream:
                events.extend(line for line in stream if line.startswith(b"event: round"))

        threading.Thread(target=browser, daemon=True).start()
        assert view._thread is not None and view._thread.native_id is not None
        tid = view._thread.native_id
        wall0, process0, view0 = time.perf_counter(), time.process_time(), thread_cpu_s(tid)
        run_simulation(config, Path(tmp), None, mode="force")
        time.sleep(1.0)  # the last round reaches the browser
        wall_s, process_s = time.perf_counter() - wall0, time.process_time() - process0
        view_s = thread_cpu_s(tid) - view0
    print(
        f"{args.vehicles} vehicles, {args.rounds} rounds: wall {wall_s:.1f} s, process CPU {process_s:.1f} s, "
        f"the view's thread {view_s:.2f} s CPU = {100 * view_s / process_s:.2f} % of the process's CPU, "
        f"{100 * view_s / wall_s:.2f} % of one core; {len(events)} round events streamed"
    )


if __name__ == "__main__":
    main()
