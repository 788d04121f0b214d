"""The emulated clock: arrivals, deadlines, Step 5 slotted uploads."""

import numpy as np

from cvfl.rounds.timeline import actual_training_s, on_time, slotted_direct_uploads, transfer_s


def test_transfer_time_is_size_over_rate():
    assert transfer_s(1_000_000, 500_000) == 2.0
    assert transfer_s(1, 0.0) == np.inf
    np.testing.assert_allclose(transfer_s(10, np.array([1.0, 5.0, 0.0])), [10, 2, np.inf])


def test_on_time_is_inclusive():
    assert on_time(2.0, 2.0) and not on_time(2.0 + 1e-6, 2.0) and on_time(1.0, np.inf)


def test_jitter_only_slows_and_zero_jitter_is_the_estimate():
    estimate = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(actual_training_s(estimate, 0.0, np.random.default_rng(0)), estimate)
    slowed = actual_training_s(estimate, 0.5, np.random.default_rng(0))
    assert np.all(slowed >= estimate) and np.all(slowed <= 1.5 * estimate)


def test_slotted_uploads_queue_on_the_fastest_finishing_rb():
    # two RBs, three vehicles ready at 0, 0, 1; 10 bits; rates per RB
    ready = np.array([0.0, 0.0, 1.0])
    rate = np.array([[10.0, 5.0], [10.0, 5.0], [10.0, 10.0]])
    deadline = np.array([10.0, 10.0, 2.5])
    arrival, block = slotted_direct_uploads(ready, rate, deadline, 10)
    # vehicle 0 takes RB0 (ends 1.0); vehicle 1: RB0 would end 2.0, RB1 2.0 -> RB0 (first minimum)
    np.testing.assert_allclose(arrival, [1.0, 2.0, 2.0])
    assert list(block) == [0, 0, 1]


def test_a_late_slotted_upload_is_reported_late_and_frees_its_rb():
    ready = np.array([0.0, 0.0])
    rate = np.array([[1.0], [1.0]])
    arrival, _ = slotted_direct_uploads(ready, rate, np.array([5.0, 20.0]), 10)
    # vehicle 0 cannot finish by 5 s: it arrives late (10 s) and does not block vehicle 1
    np.testing.assert_allclose(arrival, [10.0, 10.0])
