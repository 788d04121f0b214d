"""The configured aggregation rule at each tier: fedavg is eq. 1 exactly; a robust rule holds off attackers."""

import numpy as np

from cvfl.common.aggregation import Update, apply_updates
from cvfl.rounds.messages import Received
from cvfl.server.algorithms.tiers import head_aggregate, mec_apply
from tests.conftest import blobs_config


def _received(seed, version, sender, samples=10):
    delta = np.random.default_rng(seed).normal(size=16).astype(np.float32)
    return Received(sender, Update(delta, samples, version), (sender,))


def test_fedavg_at_the_mec_is_apply_updates_bit_for_bit():
    versions = (np.ones(16, np.float32), np.zeros(16, np.float32))
    received = [_received(1, 0, 3, 5), _received(2, 1, 4, 7), _received(3, 0, 5, 11)]
    expected = apply_updates(dict(enumerate(versions)), [r.update for r in received])
    got = mec_apply(blobs_config(), versions, received)
    for v in range(2):
        np.testing.assert_array_equal(got[v], expected[v])


def test_a_median_mec_ignores_one_huge_update_of_three():
    versions = (np.zeros(16, np.float32),)
    honest = [_received(1, 0, 0), _received(1, 0, 1)]
    huge = Received(2, Update(np.full(16, 1e6, np.float32), 10, 0), (2,))
    moved = mec_apply(blobs_config("aggregation.mec=median"), versions, [*honest, huge])[0]
    np.testing.assert_allclose(moved, honest[0].update.delta, rtol=1e-6)
    assert np.abs(mec_apply(blobs_config(), versions, [*honest, huge])[0]).max() > 1e5  # fedavg does not


def test_the_head_rule_is_the_configured_one():
    updates = [Update(np.full(4, x, np.float32), 10) for x in (1.0, 2.0, 100.0)]
    np.testing.assert_allclose(head_aggregate(blobs_config(), updates).delta, np.full(4, 103 / 3), rtol=1e-6)
    np.testing.assert_allclose(head_aggregate(blobs_config("aggregation.head=median"), updates).delta, np.full(4, 2.0))


def test_an_update_that_is_not_finite_enters_no_aggregate():
    versions = (np.zeros(16, np.float32),)
    good = _received(1, 0, 0)
    bad = Received(1, Update(np.full(16, np.nan, np.float32), 10, 0), (1,))
    np.testing.assert_array_equal(mec_apply(blobs_config(), versions, [good, bad])[0], good.update.delta)
    assert mec_apply(blobs_config(), versions, [bad])[0] is versions[0]
    nan = Update(np.full(4, np.nan, np.float32), 10)
    one = Update(np.ones(4, np.float32), 10)
    np.testing.assert_array_equal(head_aggregate(blobs_config(), [one, nan]).delta, one.delta)
