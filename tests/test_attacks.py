"""Attack emulation: who is malicious (by seed) and what each attack sends, in-process and the same over the wire."""

import numpy as np
import pytest

from cvfl.core.errors import ConfigError
from cvfl.learning.aggregation import Update
from cvfl.learning.attacks import Attack, attack_of, malicious_ids
from cvfl.simulation import run_simulation
from tests.conftest import blobs_config

DELTA = np.array([1.0, -2.0, 3.0, 0.5], dtype=np.float32)


def test_the_malicious_vehicles_are_a_seeded_share_of_the_fleet():
    drawn = malicious_ids(30, 0.2, seed=4)
    assert len(drawn) == 6 and drawn <= set(range(30))
    assert malicious_ids(30, 0.2, seed=4) == drawn  # the seed fixes them
    assert malicious_ids(30, 0.2, seed=5) != drawn
    assert malicious_ids(30, 0.0, seed=4) == frozenset()
    assert malicious_ids(30, 1.0, seed=4) == frozenset(range(30))


@pytest.mark.parametrize(
    "kind, expected",
    [
        ("scale", DELTA * 10),
        ("sign-flip", DELTA * -10),
        ("free-rider", np.zeros(4)),
        ("label-flip", DELTA),
        ("sample-inflation", DELTA),
    ],
)
def test_each_attack_sends_what_its_definition_says(kind, expected):
    np.testing.assert_allclose(Attack(kind, scale=10).poison(DELTA, 1, 0), expected)


def test_a_gaussian_attack_sends_noise_of_s_times_the_honest_rms_and_only_from_its_start_round():
    big = np.random.default_rng(0).normal(size=20000).astype(np.float32)
    noise = Attack("gaussian", scale=3, start_round=2).poison(big, 2, vehicle_id=1)
    assert abs(noise.std() - 3 * big.std()) < 0.05 * 3 * big.std()
    assert abs(np.corrcoef(noise, big)[0, 1]) < 0.05  # noise, not the update
    np.testing.assert_array_equal(Attack("gaussian", scale=3, start_round=2).poison(big, 1, vehicle_id=1), big)


def test_claims_labels_and_heads():
    inflated = Attack("sample-inflation", scale=2.5)
    assert inflated.claim_factor == 3 and inflated.batch_seconds(0.02) == 0.0
    assert Attack("scale").claim_factor == 1 and Attack("scale").batch_seconds(0.02) == 0.02
    np.testing.assert_array_equal(Attack("label-flip").labels(np.array([0, 1, 9]), 10), [9, 8, 0])
    assert Attack("free-rider").drops_members() and not Attack("free-rider", heads=False).drops_members()
    with pytest.raises(ValueError, match="not one of"):
        Attack("nope")


def test_a_run_gives_each_drawn_vehicle_the_configured_attack():
    config = blobs_config("attack.fraction=0.25", "attack.kind=sign-flip", seed=3)
    bad = malicious_ids(12, 0.25, 3)
    assert {k for k in range(12) if attack_of(config, k) is not None} == bad
    assert attack_of(config, min(bad)).kind == "sign-flip"
    honest = next(k for k in range(12) if k not in bad)
    assert attack_of(config, honest, kind="scale", scale=5.0) == Attack("scale", 5.0, 1, True, 3)  # --attack


def test_attack_settings_are_checked():
    for bad in ("attack.kind=nope", "attack.fraction=1.5", "attack.fraction=-0.1", "attack.start_round=0"):
        with pytest.raises(ConfigError):
            blobs_config(bad)


def test_sign_flipping_vehicles_wreck_plain_fedavg_in_simulate():
    honest, _ = run_simulation(blobs_config(rounds=4, seed=2))
    attacked, _ = run_simulation(blobs_config("attack.fraction=0.34", "attack.kind=sign-flip", rounds=4, seed=2))
    assert attacked[-1]["test_accuracy"] < honest[-1]["test_accuracy"] - 0.2
    assert [m["cluster_heads"] for m in attacked] == [m["cluster_heads"] for m in honest]  # same schedule


def test_a_free_riding_head_drops_its_members_and_a_label_flipper_reports_the_same_samples():
    from cvfl.server.runner import prepare_run
    from cvfl.vehicle.agent import VehicleAgent

    config = blobs_config(seed=1)
    setup = prepare_run(config)
    data = setup.population.vehicles[0]
    member = {5: Update(DELTA, 10)}
    rider = VehicleAgent(data, setup.task, config.training, 1, Attack("free-rider"))
    assert rider.as_head(member, 1) == {}
    honest = VehicleAgent(data, setup.task, config.training, 1)
    assert honest.as_head(member, 1) == member
    scaler = VehicleAgent(data, setup.task, config.training, 1, Attack("scale", scale=2))
    np.testing.assert_allclose(scaler.as_head(member, 1)[5].delta, DELTA * 2)  # it poisons its members too
    flipper = VehicleAgent(data, setup.task, config.training, 1, Attack("label-flip"))
    assert flipper.num_samples == honest.num_samples
    inflater = VehicleAgent(data, setup.task, config.training, 1, Attack("sample-inflation", scale=4))
    assert inflater.num_samples == 4 * honest.num_samples and inflater.label_histogram.sum() == inflater.num_samples
    assert inflater.batch_seconds == 0.0


def test_attack_vehicles_names_malicious_ids_besides_the_drawn_ones():
    config = blobs_config("attack.vehicles='2, 7'", seed=3)
    assert {k for k in range(12) if attack_of(config, k)} == {2, 7}
    for bad in ("attack.vehicles='12'", "attack.vehicles='a'", "attack.vehicles='-1'"):
        with pytest.raises(ConfigError, match="attack.vehicles"):
            blobs_config(bad)


@pytest.mark.slow
def test_a_vehicle_started_with_attack_behaves_as_its_twin_in_simulate(tmp_path):
    """`cvfl-vehicle --attack sign-flip` by hand ≡ `attack.vehicles` in simulate: same schedule, same rejections."""
    from tests.conftest import CvflServer, assert_same_metrics

    base = ("aggregation.mec=krum", "aggregation.tolerated=1")
    config = blobs_config(*base, vehicles=6, rounds=3, seed=8)
    twin = blobs_config(
        *base, "attack.vehicles='2'", "attack.kind=sign-flip", "attack.scale=5", vehicles=6, rounds=3, seed=8
    )
    simulated, _ = run_simulation(twin)
    with CvflServer(config, tmp_path) as server:
        server.start_vehicle("--attack", "sign-flip", "--attack-scale", "5", vehicle_id=2)
        server.start_vehicle(vehicle_ids="0,1,3-5")  # the honest five in one process, each its own session
        server.next("done")
        assert server.process.wait(timeout=60) == 0
        networked = server.metrics()
    assert any(m["rejected_ids"] for m in simulated)
    # the server cannot know about a process started with --attack: its ground truth says no attacker
    assert all(m["n_attackers_participating"] == 0 for m in networked)
    assert_same_metrics(
        [m | {"n_attackers_participating": 0} for m in networked],
        [m | {"n_attackers_participating": 0} for m in simulated],
    )
