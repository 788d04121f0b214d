"""The command line: help texts, data download errors, the not-yet-networked entry points."""

import subprocess
import sys

import pytest

from tests.test_download import _Server, write_tiny_gz_dataset


def _run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "cvfl.cli", *args], capture_output=True, text=True, timeout=120, **kw)


@pytest.mark.parametrize("command", [[], ["simulate"], ["data", "download"], ["bench", "matching"], ["bench", "simulate"]])
def test_help_is_complete(command):
    result = _run(*command, "--help")
    assert result.returncode == 0, result.stderr
    assert "Usage" in result.stdout


def test_simulate_help_lists_every_option():
    out = _run("simulate", "--help").stdout
    for flag in ("--scenario", "--dataset", "--model", "--algorithm", "--shift", "--rounds", "--vehicles",
                 "--seed", "--data-dir", "--config", "--set", "--out"):
        assert flag in out


def test_download_from_a_mirror_with_wrong_files_is_refused_in_one_line(tmp_path):
    write_tiny_gz_dataset(tmp_path / "served")
    server = _Server(tmp_path / "served")
    try:
        result = _run("data", "download", "mnist", "--cache-dir", str(tmp_path / "cache"), "--mirror", server.url)
    finally:
        server.close()
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("cvfl: error:") and "sha256" in lines[-1], result.stderr
    assert not any((tmp_path / "cache").rglob("*.gz"))  # nothing half-written is left


def _program(module, *args):
    return subprocess.run([sys.executable, "-c", f"from {module} import main; main()", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("module", ["cvfl.server.cli", "cvfl.vehicle.cli"])
def test_networked_programs_have_complete_help(module):
    result = _program(module, "--help")
    assert result.returncode == 0 and "Usage" in result.stdout
    for flag in (["--listen", "--vehicles", "--scenario", "--shift", "--seed", "--config", "--set", "--out"]
                 if module == "cvfl.server.cli" else ["--server", "--vehicle-id", "--v2v-listen", "--data-dir"]):
        assert flag in result.stdout


@pytest.mark.parametrize(
    "module, args, message",
    [
        ("cvfl.vehicle.cli", [], "Missing option '--server'"),
        ("cvfl.server.cli", ["--set", "radio.nope=1"], "unknown key 'radio.nope'"),
        ("cvfl.server.cli", ["--listen", "256.1.1.1:99999"], "cannot listen on 256.1.1.1:99999"),
    ],
)
def test_networked_programs_bad_input_is_one_line(module, args, message):
    result = _program(module, *args)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
