"""`cvfl bench peers`: the workload is cvfl's own run, every row computes eq. 1 alike, a differing curve is no speed.

In-process and fast (one tiny workload of the real Fashion-MNIST: 6 clients, 2 a round, 3 rounds); the rows
as processes are tests/test_bench_peers_rows.py.
"""

import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cvfl.bench.overhead import RecordingFleet
from cvfl.bench.peers import plain
from cvfl.bench.peers.flower_env import MARKER, flower_python
from cvfl.bench.peers.harness import DIFFERENT, SAME, judge, ratios, run_peers_bench
from cvfl.bench.peers.procs import Tree, run_measured
from cvfl.bench.peers.report import markdown, table_rows
from cvfl.bench.peers.rows import run_row
from cvfl.bench.peers.workload import peers_config, write_workload
from cvfl.core.seeding import torch_generator
from cvfl.learning.aggregation import Update, apply_updates
from cvfl.learning.models import set_flat
from cvfl.server.runner import build_engine, prepare_run
from cvfl.simulation import local_fleet, run_simulation

pytestmark = pytest.mark.fmnist

TINY = {"clients": 6, "per_round": 2, "rounds": 3, "seed": 0}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, object]:
    config = peers_config(**TINY)
    return write_workload(config, tmp_path_factory.mktemp("workload")), config


def test_the_workload_is_the_data_init_and_seeds_of_cvfls_own_run(tiny):
    directory, config = tiny
    workload = plain.Workload(directory)
    setup = prepare_run(config)
    for vehicle in setup.population.vehicles:
        indices, labels = workload.shard(vehicle.vehicle_id)
        np.testing.assert_array_equal(indices, vehicle.train_indices)
        np.testing.assert_array_equal(labels, vehicle.train_labels)
    np.testing.assert_array_equal(workload.test()[0], setup.population.test_indices[0])
    np.testing.assert_array_equal(workload.test()[1], setup.population.test_labels[0])
    np.testing.assert_array_equal(workload.initial, setup.initial_params)
    assert workload.meta["training"] == {"local_epochs": 1, "batch_size": 10, "lr": 0.01, "momentum": 0.0}

    # the clients each round trained in cvfl's run, in the order the MEC aggregated them
    fleet = local_fleet(config, setup)
    recorder = RecordingFleet(fleet)
    build_engine(config, setup, recorder).run()
    trained = [[v for v, _ in payload] for kind, payload in recorder.log if kind == "train"]
    assert trained == workload.sampled.tolist()

    # the batch-order seed of (round, client) is the one the vehicle trains with: the same Δ, bit for bit
    round_index, client = 2, int(workload.sampled[1][0])
    agent = fleet.agents[client]
    update, _ = agent.train(fleet.model, workload.initial, 0, round_index)
    x = plain.features(plain.read_images(workload.meta["data_dir"], "train"), workload.shard(client)[0])
    y = torch.from_numpy(workload.shard(client)[1])
    delta, _ = plain.train_client(
        plain.build_mlp(),
        workload.initial,
        x,
        y,
        int(workload.train_seeds[round_index - 1, client]),
        workload.meta["training"],
    )
    np.testing.assert_array_equal(delta, update.delta)
    assert (
        int(workload.train_seeds[round_index - 1, client])
        == torch_generator(0, "train", round_index, client).initial_seed()
    )


def test_the_reference_fedavg_is_eq_1_as_cvfls_mec_computes_it():
    rng = np.random.default_rng(5)
    theta = rng.normal(size=1000).astype(np.float32)
    updates = [(rng.normal(scale=0.1, size=1000).astype(np.float32), int(n)) for n in (50, 1500, 350)]
    mine = plain.fedavg_apply(theta, updates)
    # eq. 1: θ' = θ + Σ_k n_k Δ_k / Σ_k n_k
    expected = theta.astype(np.float64) + sum(n * d.astype(np.float64) for d, n in updates) / sum(n for _, n in updates)
    np.testing.assert_allclose(mine, expected, atol=1e-6)
    cvfl = apply_updates({0: theta}, [Update(d, n) for d, n in updates])[0]
    np.testing.assert_array_equal(mine, cvfl)  # the same arithmetic, bit for bit


def test_the_plain_pytorch_loop_runs_the_computation_of_cvfl_simulate(tiny):
    directory, config = tiny
    reference = plain.run_reference(directory)
    history, _ = run_simulation(config)
    assert [m["n_lost"] for m in history] == [0] * TINY["rounds"]
    np.testing.assert_allclose(reference["accuracy"], [m["test_accuracy"] for m in history], rtol=0, atol=1e-6)
    assert len(reference["round_ends"]) == TINY["rounds"]


def test_cvfls_bound_on_claimed_samples_is_off_in_the_workload():
    # weighted FedAvg by the true counts: a claim cap would reweight a shard three times the median
    assert peers_config(**TINY).aggregation.claim_cap == 0


def _row(name: str, accuracy: list[float], seconds: float = 1.0, n_lost: int = 0) -> dict:
    return {
        "row": name,
        "status": "ran",
        "accuracy": accuracy,
        "n_lost": n_lost,
        "round_median_s": seconds,
        "round_max_s": seconds,
        "startup_s": seconds,
        "peak_pss_mib": 100 * seconds,
        "cpu_s": seconds,
        "final_accuracy": accuracy[-1],
        "round_s": [seconds] * len(accuracy),
    }


def test_a_curve_that_differs_is_a_different_computation_and_enters_no_ratio():
    rows = judge(
        [
            _row("plain-pytorch", [0.5, 0.6]),
            _row("cvfl-simulate-w2", [0.5, 0.6 + 2e-6], 0.5),  # one more test image right would be 1e-4
            _row("flower-simulation", [0.5, 0.6 + 5e-7], 2.0),  # float32 noise of the same counts
            _row("cvfl-launch", [0.5, 0.6], n_lost=1),  # an update lost: another computation
        ]
    )
    verdicts = {r["row"]: r["verdict"] for r in rows}
    assert verdicts == {
        "plain-pytorch": SAME,
        "cvfl-simulate-w2": DIFFERENT,
        "flower-simulation": SAME,
        "cvfl-launch": DIFFERENT,
    }
    found = {q["ratio"]: q for q in ratios(rows)}
    assert found["simulate --workers 2 / plain PyTorch, per round"]["value"] is None
    assert (
        found["simulate --workers 2 / plain PyTorch, per round"]["why"]
        == "cvfl-simulate-w2 ran a different computation"
    )
    assert found["launch / Flower deployment, per round"]["why"] == (
        "cvfl-launch ran a different computation; flower-deployment not in --rows"
    )
    report = {"rows": rows, "ratios": ratios(rows)}
    line = next(cells for cells in table_rows(report) if cells[-1] == DIFFERENT)
    assert line[1:6] == ["–"] * 5  # no speed for it
    assert "different computation" in markdown(report)


def test_the_ratios_are_of_the_same_computation():
    rows = judge(
        [_row("plain-pytorch", [0.5]), _row("cvfl-simulate-w2", [0.5], 0.5), _row("flower-simulation", [0.5], 2.0)]
    )
    found = {q["ratio"]: q for q in ratios(rows)}
    assert found["simulate --workers 2 / plain PyTorch, per round"]["value"] == pytest.approx(0.5)
    assert found["simulate --workers 2 / plain PyTorch, per round"]["met"] is True  # ≤ 0.6
    assert found["simulate --workers 2 / Flower simulation, per round"]["value"] == pytest.approx(0.25)


def test_a_perturbed_learning_rate_is_reported_as_a_different_computation(tiny, tmp_path):
    directory, _ = tiny
    perturbed = tmp_path / "perturbed"
    perturbed.mkdir()
    meta = json.loads((directory / "workload.json").read_text())
    meta["training"]["lr"] = 0.011
    (perturbed / "workload.json").write_text(json.dumps(meta))
    (perturbed / "workload.npz").write_bytes((directory / "workload.npz").read_bytes())
    reference, other = plain.run_reference(directory), plain.run_reference(perturbed)
    rows = judge([_row("plain-pytorch", reference["accuracy"]), _row("cvfl-simulate", other["accuracy"])])
    assert rows[1]["verdict"] == DIFFERENT
    assert rows[1]["max_accuracy_difference"] >= 1e-4  # at least one test image


def test_the_flower_rows_are_skipped_by_name_without_flowers_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("CVFL_DATA_DIR", str(tmp_path / "empty-cache"))
    for row in ("flower-simulation", "flower-deployment"):
        found = run_row(row, tmp_path, tmp_path, timeout_s=10)
        assert found["status"] == "skipped"
        assert "Flower's environment is not built: run scripts/peers-env.sh" in found["reason"]
    report = run_peers_bench(6, 2, 1, 0, ["plain-pytorch", "flower-simulation"], tmp_path / "out", timeout_s=300)
    assert [(r["row"], r["status"]) for r in report["rows"]] == [
        ("plain-pytorch", "ran"),
        ("flower-simulation", "skipped"),
    ]
    assert report["rows"][0]["verdict"] == SAME  # the other rows are unaffected
    assert json.loads((tmp_path / "out" / "peers.json").read_text())["rows"][1]["status"] == "skipped"
    assert any(
        "flower-simulation" in cells[0].lower() or "Flower simulation" in cells[0] for cells in table_rows(report)
    )


def test_a_venv_of_another_lock_is_not_flowers_environment(tmp_path):
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "python").write_text("")
    (tmp_path / MARKER).write_text("0" * 64)
    python, why = flower_python(tmp_path)
    assert python is None and "another requirements/peers-lock.txt" in why


TREE = textwrap.dedent(
    """
    import os, subprocess, sys, time
    pids = sys.argv[1]
    # a child, and a grandchild that leaves the session (as daemons do)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    runaway = subprocess.Popen([sys.executable, "-c", "import os, time; os.setsid(); time.sleep(600)"])
    time.sleep(0.5)
    open(pids, "w").write(f"{os.getpid()} {child.pid} {runaway.pid}")
    time.sleep(600)
    """
)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def _wait_for(path: Path, seconds: float = 30) -> list[int]:
    deadline = time.monotonic() + seconds
    while not (path.is_file() and path.read_text()):
        assert time.monotonic() < deadline, f"{path} never written"
        time.sleep(0.05)
    return [int(p) for p in path.read_text().split()]


def test_a_row_that_times_out_leaves_no_process_behind(tmp_path):
    script = tmp_path / "tree.py"
    script.write_text(TREE)
    measured = run_measured(
        [sys.executable, str(script), str(tmp_path / "pids")], timeout_s=3, log=tmp_path / "log", period_s=0.1
    )
    pids = _wait_for(tmp_path / "pids", 1)
    assert measured.timed_out and measured.returncode is None
    assert set(pids) <= measured.pids  # the runaway grandchild too
    assert measured.peak_pss_mib > 0
    assert not [p for p in pids if _alive(p)]


def test_an_interrupted_bench_leaves_no_process_behind(tmp_path):
    script = tmp_path / "tree.py"
    script.write_text(TREE)
    host = textwrap.dedent(
        f"""
        import sys
        from pathlib import Path
        from cvfl.bench.peers.harness import _sigterm_as_interrupt
        from cvfl.bench.peers.procs import Tree, run_measured
        with _sigterm_as_interrupt():
            run_measured([sys.executable, {str(script)!r}, {str(tmp_path / "pids")!r}], timeout_s=600,
                         log=Path({str(tmp_path / "log")!r}))
        """
    )
    bench = subprocess.Popen([sys.executable, "-c", host])
    pids = _wait_for(tmp_path / "pids")
    bench.terminate()  # SIGTERM, as a job runner stops it (Ctrl-C's SIGINT is the same KeyboardInterrupt)
    assert bench.wait(timeout=30) != 0
    assert not [p for p in pids if _alive(p)]


def test_the_workload_runs_the_cvfl_mlp(tiny):
    directory, config = tiny
    setup = prepare_run(config)
    model = plain.build_mlp()
    plain.set_flat(model, setup.initial_params)
    set_flat(setup.model, setup.initial_params)
    x = torch.rand(5, 784)
    torch.testing.assert_close(model(x), setup.model(x), rtol=0, atol=0)
    assert [tuple(p.shape) for p in model.parameters()] == [(64, 784), (64,), (64, 64), (64,), (10, 64), (10,)]


def test_a_reused_pid_is_not_the_trees(tmp_path):
    """A pid the tree saw once, now another program's (another start time), is neither counted nor signalled."""
    bystander = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        leader = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
        tree = Tree(leader.pid)
        tree.seen[bystander.pid] = 0  # as if an ended process of the tree had had this pid
        assert bystander.pid not in tree.members() and leader.pid in tree.members()
        tree.kill()
        assert leader.wait(timeout=10) is not None
        assert bystander.poll() is None  # not ours: left alone
    finally:
        bystander.kill()
        bystander.wait()


def test_a_row_whose_processes_pile_up_is_ended(tmp_path):
    """More processes at once than the bound (Flower restarting ClientApps on a starved machine): ended, all of them."""
    spawner = tmp_path / "spawner.py"
    spawner.write_text(
        "import subprocess, sys, time\n"
        "children = [subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)']) for _ in range(8)]\n"
        f"open({str(tmp_path / 'pids')!r}, 'w').write(' '.join(str(c.pid) for c in children))\n"
        "time.sleep(600)\n"
    )
    started = time.monotonic()
    measured = run_measured(
        [sys.executable, str(spawner)], timeout_s=120, log=tmp_path / "log", period_s=0.1, max_processes=5
    )
    assert measured.overrun and not measured.timed_out and measured.returncode is None
    assert time.monotonic() - started < 60
    assert measured.most_processes > 5
    assert not [p for p in _wait_for(tmp_path / "pids", 1) if _alive(p)]
