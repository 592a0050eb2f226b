"""The arm's own safety layer, independent of the policy and the shield.

`CommandGuard` turns any requested joint target into the goal that may go on the wire: inside the
model's joint limits and at most `max_step` from the previous goal (a longer step is scaled down
as a whole, so its direction is kept), where the first previous goal
is the position measured at connect (so the first command cannot jump). `CommWatchdog` decides
what a failed read or write means: hold (the servos keep their last goal) until failures have
lasted `hold_s`, then trip (the backend turns torque off and raises).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from hardware.arm import ArmFault

__all__ = ["ArmFault", "CommWatchdog", "CommandGuard"]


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
