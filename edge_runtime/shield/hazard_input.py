"""One hazard as the shield takes it, and the margin a row keeps from it.

A hazard is more than its ellipsoid: it moves (its velocity enters the row when the shield is
configured with `hazard_velocity`), and its estimate is uncertain by a radius that the row keeps as
extra margin, a radius that may grow at a known rate. `HazardInput` carries the four together, one
value per hazard, instead of parallel lists that could disagree in length or order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .ellipsoid import Ellipsoid


@dataclass(frozen=True)
class HazardInput:
    """`velocity` in m/s (None: still); `margin` in m beyond the shield's own (the estimate's
    uncertainty radius); `margin_rate` in m/s, how fast that radius grows. Values are checked by
    the step that takes them (a bad one is a hold, never an exception)."""

    ellipsoid: Ellipsoid
    velocity: np.ndarray | None = None
    margin: float = 0.0
    margin_rate: float = 0.0


class HazardLike(Protocol):
    """What the shield reads of a hazard: `HazardInput`, or the loop's own estimate as it is
    (`loop.hazard_estimate.HazardEstimate`), so that no copy is made per step."""

    @property
    def ellipsoid(self) -> Ellipsoid: ...
    @property
    def velocity(self) -> np.ndarray | None: ...
    @property
    def margin(self) -> float: ...
    @property
    def margin_rate(self) -> float: ...


def row_margin(shield_margin, extra):
    """How far a row keeps its plane from a hazard: the shield's margin plus the estimate's own
    (never less than the shield's). Floats or arrays; the compiled step inlines the same sum."""
    if isinstance(extra, float | int):  # telemetry's per-step scalar: no numpy round trip
        return shield_margin + max(0.0, extra)
    return shield_margin + np.maximum(0.0, extra)


def split_inputs(
    hazards: Sequence[HazardLike | Ellipsoid],
) -> tuple[list[Ellipsoid], list | None, list | None, list | None]:
    """The ellipsoids and, where any hazard has them, the velocities, margins and margin rates,
    one per hazard (a bare `Ellipsoid` is a still hazard with no margin of its own)."""
    inputs = [HazardInput(h) if isinstance(h, Ellipsoid) else h for h in hazards]
    ellipsoids = [h.ellipsoid for h in inputs]
    velocities = None
    if any(h.velocity is not None for h in inputs):
        velocities = [np.zeros(3) if h.velocity is None else h.velocity for h in inputs]
    margins = [h.margin for h in inputs] if any(not isinstance(h, Ellipsoid) for h in hazards) else None
    rates = [h.margin_rate for h in inputs] if any(h.margin_rate != 0.0 for h in inputs) else None
    return ellipsoids, velocities, margins, rates
