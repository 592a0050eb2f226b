"""The arm's own safety layer, independent of the policy and the shield.

`CommandGuard` turns any requested joint target into the goal that may go on the wire: inside the
model's joint limits and at most `max_step` from the previous goal (a longer step is scaled down
as a whole, so its direction is kept), where the first previous goal
is the position measured at connect (so the first command cannot jump). `CommWatchdog` decides
what a failed read or write means: hold (the servos keep their last goal) until failures have
lasted `hold_s`, then trip (the backend turns torque off and raises). `ReadingCheck` refuses a
position no servo could have reached since the last good one (a valid packet with a wrong value),
and `BusHealth` trips on a bus where too many transactions fail, even when some get through.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import numpy as np

from hardware.arm import ArmFault

__all__ = ["ArmFault", "BusHealth", "CommWatchdog", "CommandGuard", "ReadingCheck"]


class CommandGuard:
    def __init__(self, names: list[str], lower: np.ndarray, upper: np.ndarray, max_step: np.ndarray) -> None:
        self.names = list(names)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.max_step = np.broadcast_to(np.asarray(max_step, float), self.lower.shape).copy()
        if np.any(self.lower >= self.upper) or np.any(self.max_step <= 0):
            raise ValueError("joint limits must satisfy lower < upper and max_step > 0")
        self.last: np.ndarray | None = None
        self.clipped = 0  # commands that were limited (by range or by step)

    def start(self, measured: np.ndarray) -> None:
        """Anchor at the measured position; a joint outside its limits is refused, not pulled back."""
        measured = np.asarray(measured, float)
        outside = [
            f"{n} at {m:.1f} (limits {lo:.1f}..{hi:.1f})"
            for n, m, lo, hi in zip(self.names, measured, self.lower, self.upper, strict=True)
            if not lo <= m <= hi
        ]
        if outside:
            raise ArmFault(
                "joints outside their limits at connect: "
                + "; ".join(outside)
                + ". Move them inside by hand with torque off, then connect again."
            )
        self.last = measured.copy()

    def apply(self, target: np.ndarray) -> np.ndarray:
        if self.last is None:
            raise RuntimeError("CommandGuard.start(measured) must come before the first command")
        target = np.asarray(target, float)
        if not np.all(np.isfinite(target)):
            self.clipped += 1
            return self.last.copy()  # a non-finite request holds
        bounded = np.clip(target, self.lower, self.upper)
        step = bounded - self.last
        over = float(np.max(np.abs(step) / self.max_step))
        goal = self.last + (step / over if over > 1.0 else step)  # scaled whole: the direction is kept
        if not np.allclose(goal, target):
            self.clipped += 1
        self.last = goal
        return goal.copy()


class CommWatchdog:
    def __init__(self, hold_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.hold_s = hold_s
        self.clock = clock
        self.failing_since: float | None = None
        self.failures = 0
        self.last_error = ""

    @property
    def holding(self) -> bool:
        return self.failing_since is not None

    def ok(self) -> None:
        self.failing_since = None

    def failed(self, error: str) -> bool:
        """Record a failure; True when failures have lasted past the bound (trip)."""
        self.failures += 1
        self.last_error = error
        now = self.clock()
        if self.failing_since is None:
            self.failing_since = now
        return now - self.failing_since >= self.hold_s


class ReadingCheck:
    """Is a position reading physically possible? A servo moves at most `max_speed` (units/s), so
    between two samples `dt` apart a joint can have moved `max_speed * dt + slack`; the slack
    covers the encoder's resolution, backlash and when within a transaction each servo sampled.
    A servo samples somewhere between the question and its answer, and a loaded host may read an
    answer long after it came: the longest `dt` two samples can be apart is from asking for the
    reference to receiving the new reading, and that is the bound (stamping both readings when
    their answers were read shrinks `dt` whenever the reference's answer was read late, and
    refuses real motion). The reference is the last reading that passed, so a loaded host only
    widens the bound. A reading past it is refused, not averaged in."""

    def __init__(self, names: list[str], max_speed: float, slack: float, trip_after: int) -> None:
        self.names, self.max_speed, self.slack, self.trip_after = list(names), max_speed, slack, trip_after
        self.last: np.ndarray | None = None
        self.last_asked = 0.0
        self.refused = 0
        self.in_a_row = 0

    def start(self, reading: np.ndarray, asked: float) -> None:
        self.last, self.last_asked, self.in_a_row = np.asarray(reading, float).copy(), asked, 0

    def check(self, reading: np.ndarray, asked: float, answered: float) -> str | None:
        """None when `reading` (asked for at `asked`, its answer read at `answered`) is possible
        (it becomes the reference); else why not."""
        if self.last is None:
            self.start(reading, asked)
            return None
        dt = max(answered - self.last_asked, 0.0)
        bound = self.max_speed * dt + self.slack
        jump = np.abs(np.asarray(reading, float) - self.last)
        worst = int(np.argmax(jump))
        if not np.isfinite(jump[worst]) or jump[worst] > bound:
            self.refused += 1
            self.in_a_row += 1
            return (
                f"{self.names[worst]} read {jump[worst]:.1f} deg from its last reading "
                f"at most {dt * 1e3:.0f} ms earlier (at most {bound:.1f} deg is possible)"
            )
        self.last[:] = reading
        self.last_asked, self.in_a_row = asked, 0
        return None

    @property
    def tripped(self) -> bool:
        return self.in_a_row >= self.trip_after


class BusHealth:
    """The share of failed transactions among the last `window`: a bus that drops or garbles a
    third of its packets is broken even while the watchdog keeps seeing an answer now and then."""

    def __init__(self, window: int, max_failed: float) -> None:
        self.window, self.max_failed = window, max_failed
        self._outcomes: deque[bool] = deque(maxlen=window)
        self.failed_total = 0

    def record(self, ok: bool) -> bool:
        """Record one transaction; True when the window is full and too many of it failed."""
        self._outcomes.append(ok)
        self.failed_total += not ok
        return len(self._outcomes) == self.window and self.failed() > self.max_failed * self.window

    def failed(self) -> int:
        return len(self._outcomes) - sum(self._outcomes)
