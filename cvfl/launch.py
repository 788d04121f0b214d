"""``cvfl launch``: one ``cvfl-server`` and N ``cvfl-vehicle`` processes on loopback.

The server binds a free port and announces it on its event stream (one JSON
object per line on stdout); the vehicles bind free ports for their V2V services
and announce them when they join. Whatever happens — the run ends, fails, or the
user presses Ctrl-C — every child process is stopped before this returns.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from cvfl.common.config import Config, dump_config
from cvfl.common.errors import CvflError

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
    mode: str = "new",
) -> dict:
    """Run ``config`` as real processes on loopback; return the summary the server wrote.

    ``mode`` is the server's for ``out_dir``: ``"new"``, ``"resume"`` or ``"force"``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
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
                [*program_command("cvfl.server.cli"), "--listen", "127.0.0.1:0", "--config", str(config_path),
                 "--out", str(out), "--events", "--log-level", "INFO", *_MODE_FLAGS[mode]],
                stdout=subprocess.PIPE, stderr=log_file("server.log"), text=True,
            )
            children.append(server)
            address = None
            for line in server.stdout:
                event = json.loads(line)
                if event["event"] == "listening":
                    address = event["address"]
                    break
            if address is None:
                server.wait()
                handles[0].flush()
                reason = (logs / "server.log").read_text().strip().splitlines()[-1:] or ["no output"]
                raise CvflError(f"cvfl-server exited before listening ({reason[0]}); see {logs / 'server.log'}")
            for k in range(config.run.vehicles):
                children.append(subprocess.Popen(
                    [*program_command("cvfl.vehicle.cli"), "--server", address, "--vehicle-id", str(k),
                     "--v2v-listen", "127.0.0.1:0", "--log-level", "INFO", *(extra_vehicle_args or [])],
                    stdout=subprocess.DEVNULL, stderr=log_file(f"vehicle-{k}.log"),
                ))
            summary = None
            for line in server.stdout:
                event = json.loads(line)
                if on_event is not None:
                    on_event(event)
                if event["event"] == "done":
                    summary = event["summary"]
            if server.wait() != 0 or summary is None:
                raise CvflError(f"cvfl-server failed (exit {server.returncode}); see {logs / 'server.log'}")
            for child in children[1:]:
                child.wait(timeout=_STOP_WAIT_S * 4)
            return summary
        finally:
            stop_all(children)
            for handle in handles:
                handle.close()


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
