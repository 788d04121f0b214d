"""`cvfl bench peers` as processes: each row a process tree, the same accuracy curve in all of them.

cvfl's rows (plain PyTorch, cvfl simulate with one and two workers, cvfl launch over mTLS with a process
per vehicle and grouped) on the real Fashion-MNIST, 6 clients, 2 a round, 2 rounds; Flower's two engines, in their
own virtualenv (scripts/peers-env.sh, about 2.5 minutes to build), on the same workload. Where that
virtualenv is not built the Flower test is skipped, saying so.
"""

import os

import pytest

from cvfl.bench.peers.flower_env import flower_python
from cvfl.bench.peers.harness import SAME, run_peers_bench
from tests.conftest import run_cli

pytestmark = [pytest.mark.slow, pytest.mark.fmnist]


def test_cvfls_rows_run_the_reference_computation(tmp_path):
    rows = ["plain-pytorch", "cvfl-simulate", "cvfl-simulate-w2", "cvfl-launch", "cvfl-launch-auto"]
    report = run_peers_bench(6, 2, 2, 0, rows, tmp_path, timeout_s=600)
    assert [(r["row"], r["status"], r["verdict"]) for r in report["rows"]] == [(r, "ran", SAME) for r in rows]
    launch, grouped = report["rows"][3], report["rows"][4]
    assert launch["processes"] >= 7  # the server and a process per vehicle, all measured
    assert grouped["processes"] < launch["processes"]  # 3 vehicles to a process on 2 cores
    assert all(r["n_lost"] == 0 and r["peak_pss_mib"] > 0 and r["cpu_s"] > 0 for r in report["rows"])
    ratio = {q["ratio"]: q for q in report["ratios"]}["simulate --workers 2 / plain PyTorch, per round"]
    assert ratio["value"] is not None  # printed by the command itself, from the same computation


def test_the_command_prints_the_table_ratios_and_saves_the_figure(tmp_path):
    result = run_cli(
        "bench", "peers", "--clients", "4", "--per-round", "2", "--rounds", "1",
        "--rows", "plain-pytorch,cvfl-simulate-w2", "--out", str(tmp_path), "--timeout-s", "300",
        env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    for row in ("plain-pytorch", "cvfl-simulate-w2"):
        assert "same computation" in next(line for line in result.stdout.splitlines() if line.startswith(f"│ {row} "))
    assert "simulate --workers 2 / plain PyTorch, per round: " in result.stdout
    assert {p.name for p in tmp_path.iterdir()} >= {"peers.json", "peers.md", "peers.png", "workload"}


@pytest.mark.skipif(flower_python()[0] is None, reason=flower_python()[1])
def test_flowers_engines_run_the_reference_computation(tmp_path):
    rows = ["plain-pytorch", "flower-simulation", "flower-deployment"]
    report = run_peers_bench(6, 2, 2, 0, rows, tmp_path, timeout_s=900)
    assert [(r["row"], r["status"], r["verdict"]) for r in report["rows"]] == [(r, "ran", SAME) for r in rows]
    deployment = report["rows"][2]
    assert deployment["processes"] >= 8  # a SuperLink, 6 SuperNodes and flwr's own helpers
