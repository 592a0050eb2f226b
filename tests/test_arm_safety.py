"""The SO-101's safety checks on their own: no bus, no lerobot, no clock but the one handed in."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.so101.safety import CommandGuard, CommWatchdog, ReadingCheck

SERVO_DEG_S = 350.0  # the emulated servo's speed, under the check's 400 deg/s


def test_command_guard_and_watchdog_alone():
    guard = CommandGuard(["a", "b"], np.array([-1.0, -1.0]), np.array([1.0, 1.0]), np.array([0.1, 0.1]))
    with pytest.raises(RuntimeError):
        guard.apply(np.zeros(2))
    guard.start(np.array([0.0, 0.95]))
    # [1, 1] after the limits; the step (1, 0.05) is scaled as a whole to 0.1: its direction is kept
    assert np.allclose(guard.apply(np.array([5.0, 5.0])), [0.1, 0.955])
    assert np.allclose(guard.apply(np.array([np.nan, 0.0])), [0.1, 0.955])  # non-finite: hold
    now = [0.0]
    dog = CommWatchdog(0.25, clock=lambda: now[0])
    assert not dog.failed("x")
    now[0] = 0.2
    assert not dog.failed("x")
    now[0] = 0.3
    assert dog.failed("x")
    dog.ok()
    assert not dog.holding


def test_a_reference_answer_read_late_does_not_make_real_motion_implausible():
    """What failed the arm in CI: the reference reading's answer sat 50 ms in the buffer of a busy
    host. The servo sampled it right after the question, then moved at full speed; stamped when
    each answer was read, the two samples look 70 ms apart and the move too fast to be real."""
    check = ReadingCheck(["joint"], max_speed=400.0, slack=5.0, trip_after=3)
    check.start(np.zeros(1), asked=0.0)
    assert check.check(np.zeros(1), asked=0.000, answered=0.050) is None  # sampled at ~0.001 s
    moved = SERVO_DEG_S * (0.101 - 0.001)  # sampled at ~0.101 s: 35 deg, more than 400 * 0.070 + 5
    assert moved > 400.0 * (0.120 - 0.050) + 5.0
    assert check.check(np.array([moved]), asked=0.100, answered=0.120) is None
    assert check.refused == 0


def test_a_reading_faster_than_any_servo_is_refused_and_trips_in_a_row():
    check = ReadingCheck(["joint"], max_speed=400.0, slack=5.0, trip_after=3)
    check.start(np.zeros(1), asked=0.0)
    t = 0.0
    for k in range(3):  # the refused reading is no reference: the bound widens, 21 then 29, 37 deg
        t += 0.02
        why = check.check(np.array([60.0]), asked=t, answered=t + 0.02)
        assert why is not None and "joint read 60.0 deg" in why
        assert check.in_a_row == k + 1
    assert check.tripped and check.refused == 3
    assert check.check(np.array([np.nan]), asked=t, answered=t + 0.02) is not None  # never a NaN
    assert check.check(np.array([1.0]), asked=t + 0.02, answered=t + 0.04) is None  # the reference held
    assert check.in_a_row == 0 and not check.tripped


@pytest.mark.parametrize("late_s", [0.0, 0.01, 0.2])
def test_the_bound_only_widens_when_the_host_is_late(late_s):
    """A plausible reading stays plausible however late its answer was read."""
    check = ReadingCheck(["joint"], max_speed=400.0, slack=5.0, trip_after=3)
    check.start(np.zeros(1), asked=0.0)
    assert check.check(np.array([400.0 * 0.05]), asked=0.05, answered=0.05 + late_s) is None
