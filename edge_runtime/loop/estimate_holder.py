"""The loop's held hazard estimates, readable from another thread.

The loop writes them on its own thread at each hazard update; the chunk pass reads them in the
policy worker while the loop steps on. Each update publishes a new snapshot (the estimates and the
step each was measured at, together) in one assignment, so that a reader never sees one hazard's
new estimate beside its old step: no lock on the 20 Hz path, and no torn read.
"""

from __future__ import annotations

from dataclasses import dataclass

from .hazard_estimate import HazardEstimate


@dataclass(frozen=True)
class HeldEstimates:
    estimates: tuple[HazardEstimate, ...]  # one per hazard, in the source's order
    steps: tuple[int, ...]  # the step each was measured at


class EstimateHolder:
    """What the loop holds of each hazard, aged and extrapolated on request to any step."""

    def __init__(self, period: float, extrapolate: bool) -> None:
        self.period, self.extrapolate = period, extrapolate
        self.held: HeldEstimates | None = None
        self.primary = 0  # the hazard nearest to a guard at the last filtered step
        self.steps_done = 0  # the loop's steps so far

    def publish(self, estimates: list[HazardEstimate], steps: list[int]) -> None:
        self.held = HeldEstimates(tuple(estimates), tuple(steps))

    def all_at(self, step: int) -> list[HazardEstimate] | None:
        """Every hazard's estimate at `step`: its radius grown and, if configured, its centre
        carried along its velocity from its own measurement."""
        held = self.held
        if held is None:
            return None
        period, ex = self.period, self.extrapolate
        return [e.at((step - k) * period, ex) for e, k in zip(held.estimates, held.steps, strict=True)]

    def at(self, step: int) -> HazardEstimate | None:
        """The nearest hazard's estimate at `step` (see `all_at`)."""
        held = self.held
        if held is None:
            return None
        i = min(self.primary, len(held.estimates) - 1)
        return held.estimates[i].at((step - held.steps[i]) * self.period, self.extrapolate)
