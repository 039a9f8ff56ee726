"""The measurement record: the latest state, the plant's stamps, the arrival times."""

import math
import threading

import numpy as np

from pam_hybrid_control.execution.measurement import LatestMeasurement


def test_a_record_keeps_the_latest_state_with_its_stamps_and_arrivals():
    m = LatestMeasurement()
    assert not m.heard_both and m.step_in(10.0, 0.004) is None
    assert math.isinf(m.age(1.0)) and math.isinf(m.silence(1.0))
    m.record_joint_state(0.1, 0.2, 10_008_000_000, received=5.0)
    assert not m.heard_both  # no pressure yet
    m.record_pressure(0.3, 10_004_000_000, received=5.5)
    assert m.heard_both
    assert np.array_equal(m.state(), [0.1, 0.2, 0.3])
    assert m.age(6.0) == 1.0 and m.silence(6.0) == 1.0  # the older arrival counts for age
    assert m.step_in(10.0, 0.004) == 2
    assert m.step_in(10.1, 0.004) == -23  # before the start


def test_a_throw_request_waits_for_both_measurements_after_a_reset():
    # A reset just before the request: the joint state may arrive before the pressure of
    # the same tick; judging the start state on the older pressure refused the throw.
    m = LatestMeasurement()
    m.record_joint_state(0.0, 0.0, 2_000, 1.0)
    m.record_pressure(0.0, 1_000, 1.0)
    assert not m.stamped_since(1_500)
    assert m.stamped_since(1_000)


def test_the_wait_ends_when_both_stamps_are_new_enough():
    m = LatestMeasurement()
    m.record_joint_state(0.0, 0.0, 100, 1.0)
    m.record_pressure(0.0, 100, 1.0)
    assert m.wait_stamped_since(100, timeout=0.0)  # already: no wait at all
    assert not m.wait_stamped_since(200, timeout=0.0)

    def samples():
        m.record_joint_state(0.0, 0.0, 300, 2.0)  # the pressure lags: not enough yet
        m.record_pressure(0.0, 300, 2.0)

    writer = threading.Thread(target=samples)
    ticks = iter(range(1000))
    # A fake clock that never runs out: only the samples can end the wait.
    waiter = threading.Thread(target=lambda: result.append(
        m.wait_stamped_since(200, timeout=10.0, clock=lambda: next(ticks) * 1e-6)))
    result: list[bool] = []
    waiter.start()
    writer.start()
    writer.join()
    waiter.join()
    assert result == [True]


def test_the_wait_gives_up_at_its_deadline_on_the_clock_it_is_given():
    m = LatestMeasurement()
    clock = iter([0.0, 1.5])  # the deadline (1 s) has passed when the wait would begin
    assert not m.wait_stamped_since(1, timeout=1.0, clock=lambda: next(clock))


def test_a_cancelled_wait_ends_at_once_without_the_samples():
    m, cancel = LatestMeasurement(), threading.Event()
    result: list[bool] = []
    waiter = threading.Thread(target=lambda: result.append(
        m.wait_stamped_since(1, timeout=3600.0, cancel=cancel)))
    waiter.start()
    cancel.set()
    m.wake()
    waiter.join()
    assert result == [False]
