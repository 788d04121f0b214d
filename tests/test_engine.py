"""The round engine against a fleet whose vehicles come and go (on the tiny task of tests/blobs.py)."""

import numpy as np
import pytest

from cvfl.simulation import build_simulation
from tests.conftest import blobs_config


class FlakyFleet:
    """Drops the Step 1 feedback of some vehicles in some rounds, as a vanished process would."""

    def __init__(self, inner, absent):
        self.inner, self.absent, self.plans = inner, absent, []

    def feedback(self, round_index, versions):
        gone = self.absent.get(round_index, set())
        return [f for f in self.inner.feedback(round_index, versions) if f.vehicle_id not in gone]

    def execute(self, plan, versions):
        self.plans.append(plan)
        return self.inner.execute(plan, versions)


@pytest.mark.parametrize("algorithm", ["cvfl", "vanilla"])
def test_vehicles_without_feedback_are_never_scheduled(algorithm):
    config = blobs_config(rounds=4, seed=2, algorithm=algorithm)
    engine, fleet = build_simulation(config)
    absent = {1: {0, 1, 2, 3}, 2: set(range(12)), 3: {5}, 4: set()}
    engine.fleet = FlakyFleet(fleet, absent)
    history = engine.run()
    for plan, m in zip(engine.fleet.plans, history):
        scheduled = {p.vehicle_id for p in plan.vehicles}
        assert not scheduled & absent[plan.round_index]
        assert m["n_participants"] + m["n_lost"] == len(scheduled)
    assert history[1]["n_participants"] == 0  # nobody answered round 2
    assert history[0]["n_participants"] > 0 and history[3]["n_participants"] > 0
    assert np.isfinite(history[2]["test_accuracy"])


def test_shift_clustering_with_part_of_the_fleet_missing():
    config = blobs_config("clustering.round=2", "clustering.fraction=1.0", rounds=3, seed=1, shift=True)
    engine, fleet = build_simulation(config)
    engine.fleet = FlakyFleet(fleet, {2: {0, 1}})
    history = engine.run()
    raw = {p.vehicle_id for p in engine.fleet.plans[1].vehicles}
    assert raw == set(range(2, 12)) and all(p.role == "raw" for p in engine.fleet.plans[1].vehicles)
    assert history[-1]["n_model_versions"] == 2


def test_a_step5_round_nobody_answered_is_retried_next_round():
    config = blobs_config("clustering.round=2", "clustering.fraction=1.0", rounds=4, seed=1, shift=True)
    engine, fleet = build_simulation(config)
    engine.fleet = FlakyFleet(fleet, {2: set(range(12))})
    history = engine.run()
    assert [m["clustering_round"] for m in history] == [False, True, True, False]
    assert history[1]["n_participants"] == 0 and history[-1]["n_model_versions"] == 2
