"""`--dashboard` on `cvfl simulate` and `cvfl-server`, and `cvfl view RUN_DIR`: each prints the page's URL and
serves the run it writes (or the directory it is given); a bad address or a missing extra is one line."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from cvfl.core.errors import ExitCode
from cvfl.launch import program_command
from tests.conftest import BLOBS_ENV, CLI_TIMEOUT_S, blobs_args, blobs_config, one_line_error, run_cli
from tests.test_view import write_run

pytestmark = pytest.mark.slow
URL = re.compile(r"live view of .*: (http://127\.0\.0\.1:\d+/)")


def get(url: str):
    with urllib.request.urlopen(url, timeout=10) as answer:
        return json.loads(answer.read())


def test_simulate_serves_its_run_while_it_runs(tmp_path):
    out = tmp_path / "run"
    result = run_cli(
        "simulate", "--vehicles", "4", "--rounds", "2", *blobs_args(), "--out", str(out), "--dashboard",
        "127.0.0.1:0", "-q", env=BLOBS_ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert URL.search(result.stderr), result.stderr
    assert len((out / "rounds.jsonl").read_text().splitlines()) == 2


def test_a_bad_address_is_refused_before_the_run(tmp_path):
    result = run_cli(
        "simulate", "--vehicles", "4", "--rounds", "2", *blobs_args(), "--out", str(tmp_path / "run"),
        "--dashboard", "localhost", env=BLOBS_ENV,
    )  # fmt: skip
    assert "--dashboard takes HOST:PORT" in one_line_error(result, ExitCode.CONFIG)
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


def test_a_missing_extra_is_one_line_naming_it(tmp_path):
    # the interpreter cannot import uvicorn, as where the view extra is not installed
    block = "import sys; sys.modules['uvicorn'] = None; from cvfl.cli.main import main; sys.argv[0] = 'cvfl'; main()"
    result = subprocess.run(
        [sys.executable, "-c", block, "view", str(write_run(tmp_path / "run"))],
        capture_output=True, text=True, timeout=CLI_TIMEOUT_S, env=BLOBS_ENV,
    )  # fmt: skip
    assert one_line_error(result).endswith("pip install 'cvfl[view]'")


def test_view_serves_a_run_directory_until_stopped(tmp_path):
    directory = write_run(tmp_path / "run")
    process = subprocess.Popen(
        [*program_command("cvfl.cli.main"), "view", str(directory), "--listen", "127.0.0.1:0"],
        stderr=subprocess.PIPE, text=True, env=BLOBS_ENV,
    )  # fmt: skip
    try:
        assert process.stderr is not None
        match = URL.search(process.stderr.readline())
        assert match, "no URL printed"
        assert get(match.group(1) + "api/summary") == json.loads((directory / "summary.json").read_text())
        assert [i["round"] for i in get(match.group(1) + "api/rounds")["rounds"]] == [1, 2, 3]
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(CLI_TIMEOUT_S)
    assert one_line_error(run_cli("view", str(tmp_path / "nothing-here"))).endswith("give a run's --out")


def test_the_server_serves_its_run_from_the_start(cvfl_server, tmp_path):
    server = cvfl_server(blobs_config(vehicles=2, rounds=1), server_args=["--dashboard", "127.0.0.1:0"])
    deadline = time.monotonic() + 60
    while not (match := URL.search(Path(server.log).read_text())):
        assert time.monotonic() < deadline, Path(server.log).read_text()
        time.sleep(0.2)
    scene = get(match.group(1) + "api/scene")  # before any vehicle joined: the run's config is there
    assert scene["run"]["vehicles"] == 2 and len(scene["lanes"]) == 6
    assert get(match.group(1) + "api/rounds")["rounds"] == []
