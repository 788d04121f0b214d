"""``cvfl launch``: one ``cvfl-server`` and N ``cvfl-vehicle`` processes on loopback.

The server binds a free port and announces it on its event stream (one JSON
object per line on stdout); the vehicles bind free ports for their V2V services
and announce them when they join. Everything runs over mutual TLS with a PKI made
for the run in ``OUT/tls`` (kept for ``--resume``), unless ``tls=False``. Whatever
happens — the run ends, fails, or the user presses Ctrl-C — every child process is
stopped before this returns.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, cast

from cvfl.core.choices import ALGORITHMS
from cvfl.core.config import Config, dump_config
from cvfl.core.errors import CvflError, error_for
from cvfl.server.outputs import Mode, check_outputs, take_directory
from cvfl.transport import pki

_STOP_WAIT_S = 5.0
_MODE_FLAGS = {"new": [], "resume": ["--resume"], "force": ["--force"]}  # the server's, for its --out


def program_command(module: str) -> list[str]:
    """Return the command line that runs ``module``'s ``main()`` with this interpreter."""
    return [sys.executable, "-c", f"from {module} import main; main()"]


def launch(
    config: Config,
    out_dir: str | Path,
    on_event: Callable[[dict], None] | None = None,
    log_dir: str | Path | None = None,
    extra_vehicle_args: list[str] | None = None,
    mode: Mode = "new",
    tls: bool = True,
    per_process: int = 1,
    extra_server_args: list[str] | None = None,
) -> dict:
    """Run ``config`` as real processes on loopback; return the summary the server wrote.

    ``mode`` is the server's for ``out_dir``: ``"new"``, ``"resume"`` or ``"force"``. ``per_process`` vehicles
    share one ``cvfl-vehicle`` process (``--vehicle-ids FIRST-LAST/STEP``: every STEP-th id, so that no process
    holds a block of neighbouring ids); its log is ``vehicles-FIRST-LAST-step-STEP.log``. ``out_dir`` is locked
    before anything is written there, until the end (the server inherits the lock): a launch refused changes nothing.
    """
    if per_process < 1:
        raise CvflError(f"per_process must be ≥ 1, got {per_process}")
    out = Path(out_dir)
    lock_fd = take_directory(out)  # before anything is written to OUT; the server inherits it (--lock-fd)
    try:
        check_outputs(out, mode, config, "cvfl launch", held=True)
        vehicle_args = (extra_vehicle_args, extra_server_args)
        return _launch(config, out, lock_fd, on_event, log_dir, vehicle_args, mode, tls, per_process)
    finally:
        os.close(lock_fd)


def _launch(
    config: Config,
    out: Path,
    lock_fd: int,
    on_event,
    log_dir,
    extra_args: tuple[list[str] | None, list[str] | None],
    mode: Mode,
    tls: bool,
    per_process: int,
) -> dict:
    extra_vehicle_args, extra_server_args = extra_args  # each program's own options (--metrics-listen)
    tls_dir = run_pki(out / "tls", config.run.vehicles, reuse=mode == "resume") if tls else None
    server_tls = ["--tls-dir", str(tls_dir)] if tls_dir else ["--insecure"]
    # the operator chose this config: its plug-ins are theirs, so the vehicles may run them
    allowed = [
        *(["--allow-task", config.run.task] if config.run.task else []),
        *(["--allow-algorithm", config.run.algorithm] if config.run.algorithm not in ALGORITHMS else []),
    ]
    logs = Path(log_dir) if log_dir is not None else out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    children: list[subprocess.Popen] = []
    handles = []

    def log_file(name: str):
        handles.append(open(logs / name, "w"))
        return handles[-1]

    with tempfile.TemporaryDirectory() as tmp:
        config_path = Path(tmp) / "config.toml"
        dump_config(config, config_path)
        try:
            server = subprocess.Popen(
                [
                    *program_command("cvfl.cli.server"),
                    "--listen",
                    "127.0.0.1:0",
                    "--config",
                    str(config_path),
                    "--out",
                    str(out),
                    "--lock-fd",
                    str(lock_fd),
                    "--events",
                    "--log-level",
                    "INFO",
                    *_MODE_FLAGS[mode],
                    *server_tls,
                    *(extra_server_args or []),
                ],
                stdout=subprocess.PIPE,
                stderr=log_file("server.log"),
                text=True,
                pass_fds=(lock_fd,),
            )
            children.append(server)
            # the vehicles start with the server, not once it listens: their start-up (the torch import) overlaps
            # its own; each reads the address from its standard input (--server -) once it has loaded
            vehicles = []
            for first, last, step in vehicle_groups(config.run.vehicles, per_process):
                span = f"{first}-{last}" + (f"/{step}" if step > 1 else "")
                ids, log_name = (
                    (["--vehicle-id", str(first)], f"vehicle-{first}.log")
                    if per_process == 1
                    else (["--vehicle-ids", span], f"vehicles-{span.replace('/', '-step-')}.log")
                )
                vehicles.append(
                    subprocess.Popen(
                        [
                            *program_command("cvfl.cli.vehicle"),
                            "--server",
                            "-",
                            *ids,
                            "--v2v-listen",
                            "127.0.0.1:0",
                            "--log-level",
                            "INFO",
                            *server_tls,
                            *allowed,
                            *(extra_vehicle_args or []),
                        ],
                        stdin=subprocess.PIPE,
                        stdout=subprocess.DEVNULL,
                        stderr=log_file(log_name),
                        text=True,
                    )
                )
                children.append(vehicles[-1])
            events = cast(IO[str], server.stdout)  # stdout=PIPE, text=True: its lines, as str
            address = None
            for line in events:
                event = json.loads(line)
                if event["event"] == "listening":
                    address = event["address"]
                    break
            if address is None:
                server.wait()
                handles[0].flush()
                reason = (logs / "server.log").read_text().strip().splitlines()[-1:] or ["no output"]
                raise error_for(  # the server's exit code is this launch's: it says why (docs/exit-codes.md)
                    server.returncode,
                    f"cvfl-server exited before listening ({reason[0]}); see {logs / 'server.log'}",
                )
            for vehicle in vehicles:
                tell_address(vehicle, address)
            summary = None
            for line in events:
                event = json.loads(line)
                if on_event is not None:
                    on_event(event)
                if event["event"] == "done":
                    summary = event["summary"]
            if server.wait() != 0 or summary is None:
                reason = (logs / "server.log").read_text().strip().splitlines()[-1:] or ["no output"]
                raise error_for(
                    server.returncode or 1,  # 0 without a summary: a server that broke
                    f"cvfl-server failed (exit {server.returncode}: {reason[0]}); see {logs / 'server.log'}",
                )
            for child in children[1:]:
                child.wait(timeout=_STOP_WAIT_S * 4)
            return summary
        finally:
            stop_all(children)
            for handle in handles:
                handle.close()


AUTO_MAX_PER_PROCESS = 500
"""``auto`` puts at most this many vehicles in one process: one event loop carries their calls, and it saturates
at about 1,000 of them (docs/scaling.md)."""


def per_process_count(text: str, vehicles: int) -> int:
    """Return the vehicles per process of ``--per-process``: a positive number, or ``auto`` (spread over the cores,
    at most :data:`AUTO_MAX_PER_PROCESS` to a process)."""
    if text == "auto":
        return max(1, min(AUTO_MAX_PER_PROCESS, -(-vehicles // (os.cpu_count() or 1))))
    if not text.isdigit() or int(text) < 1:
        raise CvflError(f"--per-process takes a number ≥ 1 or 'auto', got {text!r}")
    return int(text)


def vehicle_groups(vehicles: int, per_process: int) -> list[tuple[int, int, int]]:
    """Return the (first, last, step) ids of each vehicle process: at most ``per_process`` each, dealt out in turn.

    Process g of G holds ids g, g + G, g + 2G, …: the scheduler's choices follow the ids (placement, data
    sizes), and consecutive blocks would leave one process with most of a round's training (decisions #111).
    """
    processes = -(-vehicles // per_process)
    return [(g, g + processes * ((vehicles - 1 - g) // processes), processes) for g in range(processes)]


def run_pki(directory: Path, vehicles: int, reuse: bool, server_names: tuple[str, ...] = ()) -> Path:
    """Return ``directory`` holding a PKI for ``vehicles`` vehicles: made fresh, or (``reuse``) the one there.

    ``server_names`` are the server's host names or addresses besides loopback.
    """
    if reuse and (directory / "server.crt").is_file():
        missing = vehicles - len(list(directory.glob("vehicle-*.crt")))
        if missing > 0:
            pki.add(directory, missing)
        return directory
    fresh = directory.with_name(f".{directory.name}-{os.getpid()}")
    shutil.rmtree(fresh, ignore_errors=True)
    pki.create(fresh, vehicles, server_names)
    shutil.rmtree(directory, ignore_errors=True)
    fresh.rename(directory)
    return directory


def tell_address(vehicle: subprocess.Popen, address: str) -> None:
    """Write the server's address to a vehicle started with ``--server -``, and close its standard input."""
    stdin = cast(IO[str], vehicle.stdin)  # stdin=PIPE, text=True
    try:
        stdin.write(address + "\n")
        stdin.close()
    except (BrokenPipeError, OSError):
        pass  # it has ended already: its log says why, and the server waits for it no more than for any vehicle


def stop_all(children: list[subprocess.Popen]) -> None:
    """Terminate every child still running, then kill what does not stop."""
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
    for child in children:
        try:
            child.wait(timeout=_STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            os.kill(child.pid, signal.SIGKILL)
            child.wait()
