"""`cvfl simulate --workers N`: the vehicles' work on N forked processes is the one-process run, bit for bit.

A vehicle's training and Step 1 evaluation are pure functions of its agent, the parameters sent and the round;
the aggregation's order is the plan's. So every metric, every round record and every model version of the
checkpoint must be *equal* (not close) between 1 and 2 workers: on the freeway, under concept shift (Step 5,
several versions) and with attackers at both tiers.
"""

import json

import numpy as np
import pytest

from cvfl.server.checkpoint import load_checkpoint
from cvfl.server.engine import TIMING_FIELDS
from cvfl.simulation import run_simulation
from cvfl.vehicle.pool import WorkerError, WorkerPool
from tests.conftest import blobs_config

CASES = {
    "freeway": (),
    "shift": ("clustering.round=2", "clustering.fraction=1.0"),
    "attackers": ("attack.fraction=0.3", "attack.kind=sign-flip", "attack.heads=true", "aggregation.mec=median"),
}


def _run(config, out, workers):
    history, _ = run_simulation(config, out, workers=workers)
    records = (out / "rounds.jsonl").read_text()
    versions = load_checkpoint(out).algorithm_state["versions"]
    return [{k: v for k, v in m.items() if k not in TIMING_FIELDS} for m in history], records, versions


@pytest.mark.parametrize("case", CASES)
def test_two_workers_run_the_one_process_round_bit_for_bit(tmp_path, case):
    config = blobs_config(*CASES[case], rounds=4, seed=2, shift=case == "shift")
    one = _run(config, tmp_path / "one", 1)
    two = _run(config, tmp_path / "two", 2)
    assert json.dumps(one[0]) == json.dumps(two[0])  # every metric, NaN and float bits included
    assert one[1] == two[1]
    assert len(one[2]) == len(two[2]) and all(np.array_equal(a, b) for a, b in zip(one[2], two[2]))
    if case == "shift":
        assert any(m["clustering_round"] for m in one[0]) and one[0][-1]["n_model_versions"] > 1
    if case == "attackers":
        assert sum(m["n_attackers_participating"] for m in one[0]) > 0


def _fails(agent, model, versions):
    raise ValueError("this vehicle's data is broken")


def _dies(agent, model, versions):
    import os

    os._exit(9)


def test_a_failing_job_is_one_error_naming_the_cause_and_a_dead_worker_is_said():
    with WorkerPool([object(), object()], None, workers=2) as pool:
        with pytest.raises(WorkerError, match="this vehicle's data is broken"):
            pool.run(_fails, [], [(0, ()), (1, ())])
    with WorkerPool([object()], None, workers=1) as pool:
        with pytest.raises(WorkerError, match="worker died"):
            pool.run(_dies, [], [(0, ())])


def _where(agent, model, versions):
    import os

    return os.getpid(), agent, len(versions)


def test_the_jobs_run_in_the_workers_on_the_agents_they_inherited():
    import os

    with WorkerPool(["a", "b", "c", "d"], None, workers=2) as pool:
        results = pool.run(_where, [np.zeros(1)] * 3, [(v, ()) for v in range(4)])
    assert {v: r[1:] for v, r in results.items()} == {0: ("a", 3), 1: ("b", 3), 2: ("c", 3), 3: ("d", 3)}
    assert os.getpid() not in {r[0] for r in results.values()}


def _holds(agent, model, versions, path):
    """Return whether this process has a descriptor open on ``path``."""
    import os

    opened = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            opened.append(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            pass  # the listing's own descriptor, gone
    return path in opened


def test_a_worker_never_holds_its_parents_run_directory(tmp_path):
    # a flock lasts while any copy of its descriptor is open: a worker that kept one would keep a killed run's
    # directory busy after its parent died
    from cvfl.server.outputs import RunOutputs

    lock = str(tmp_path / "run" / ".lock")
    with RunOutputs(tmp_path / "run") as outputs:
        assert outputs.lock_descriptor is not None and _holds(None, None, [], lock)  # the run holds it
        with WorkerPool([None], None, workers=1) as pool:  # as a pool that is not told
            assert pool.run(_holds, [], [(0, (lock,))]) == {0: True}
        with WorkerPool([None], None, workers=1, close_in_child=(outputs.lock_descriptor,)) as pool:
            assert pool.run(_holds, [], [(0, (lock,))]) == {0: False}
        assert _holds(None, None, [], lock)  # and the run still holds it


def test_with_one_version_a_worker_scores_the_test_split_beside_step_1(monkeypatch):
    from cvfl.server.runner import GroupTestEvaluator
    from cvfl.simulation import build_simulation

    config = blobs_config(rounds=3, seed=2)
    engine, fleet = build_simulation(config, workers=2)
    try:
        calls = []
        score = GroupTestEvaluator.score
        monkeypatch.setattr(GroupTestEvaluator, "score", lambda self, *a: calls.append(a) or score(self, *a))  # here
        history = engine.run()
    finally:
        fleet.pool.close()
    assert all(m["n_model_versions"] == 1 for m in history)
    assert calls == []  # every round's test score came from a worker
    one = run_simulation(config)[0]
    assert [m["test_accuracy"] for m in history] == [m["test_accuracy"] for m in one]
