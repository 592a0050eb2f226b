"""Where the loop's hazard estimate comes from, with its uncertainty.

Every source is a callable returning a `HazardEstimate`; the control loop calls it at the hazard
cadence and, between calls, moves the estimate along its velocity and grows its radius
(`HazardEstimate.at`). The shield keeps every guard's plane `radius` farther from the ellipsoid.

- `OracleSource`: the simulator's exact pose and shape (not deployable; the benchmark's reference);
- `FrozenSource`: one estimate kept for the whole episode;
- `FitTrueMotionSource`: the reset-time fit moved by the hazard's true displacement;
- `FlowSource`: the reset-time fit carried by the optical-flow tracker (what `run` deploys).

Uncertainty (`UncertaintyConfig`): an accepted flow measurement (or the fit, at reset) has radius
`fit_radius`; while the tracker holds (a gate fired, or between measurements) the radius grows by
`growth_mps` per second of estimate age, up to `max_radius`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import Strict

from .configuration import bounded, dataclass_from_dict
from .shield import Ellipsoid


@dataclass(frozen=True)
class HazardEstimate:
    ellipsoid: Ellipsoid
    velocity: np.ndarray  # m/s, world frame
    radius: float = 0.0  # m: uncertainty of the center at the time of the measurement
    growth_mps: float = 0.0  # m/s: how fast the radius grows with the estimate's age
    max_radius: float = math.inf
    age_s: float = 0.0  # how old the underlying measurement was when this estimate was made

    def at(self, elapsed_s: float, extrapolate: bool) -> HazardEstimate:
        """The estimate `elapsed_s` after it was made: center moved along the velocity (if asked)."""
        ell = self.ellipsoid
        if extrapolate and elapsed_s > 0 and np.any(self.velocity):
            ell = ell.transformed(np.eye(3), self.velocity * elapsed_s)
        return HazardEstimate(ell, self.velocity, self.current_radius(elapsed_s), 0.0, self.max_radius, 0.0)

    def current_radius(self, elapsed_s: float = 0.0) -> float:
        return float(min(self.max_radius, self.radius + self.growth_mps * (self.age_s + max(0.0, elapsed_s))))


@dataclass(frozen=True)
class UncertaintyConfig:
    enabled: Annotated[bool, Strict()] = True
    fit_radius: bounded(0, 0.5) = 0.01  # m
    growth_mps: bounded(0, 1) = 0.02  # m/s
    max_radius: bounded(0, 0.5) = 0.03  # m
    extrapolate: Annotated[bool, Strict()] = (
        True  # move the center along the velocity estimate between updates
    )

    def __post_init__(self) -> None:
        for name in ("fit_radius", "growth_mps", "max_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"uncertainty.{name} must be a number in [0, 1), got {v!r}")

    @classmethod
    def from_dict(cls, data: dict, where: str = "uncertainty") -> UncertaintyConfig:
        return dataclass_from_dict(cls, data, where)


class OracleSource:
    """Exact shape and pose from the simulator, every call."""

    stride = 1

    def __init__(self, world, local: Ellipsoid) -> None:
        self.world, self.local = world, local

    def __call__(self) -> HazardEstimate:
        w = self.world
        rot = w.data.xmat[w.hazard_body].reshape(3, 3)
        vel = w.motion.velocity(w.time) if w.carried else np.zeros(3)
        return HazardEstimate(self.local.transformed(rot, w.hazard_position()), vel)


class FrozenSource:
    stride = 1

    def __init__(self, ellipsoid: Ellipsoid, radius: float = 0.0) -> None:
        self.estimate = HazardEstimate(ellipsoid, np.zeros(3), radius)

    def __call__(self) -> HazardEstimate:
        return self.estimate


class FitTrueMotionSource:
    """The reset fit, moved by the hazard's true displacement since reset."""

    stride = 1

    def __init__(self, world, fit: Ellipsoid, radius: float = 0.0) -> None:
        self.world, self.fit, self.radius = world, fit, radius
        self.start = world.hazard_position()

    def __call__(self) -> HazardEstimate:
        w = self.world
        vel = w.motion.velocity(w.time) if w.carried else np.zeros(3)
        moved = self.fit.transformed(np.eye(3), w.hazard_position() - self.start)
        return HazardEstimate(moved, vel, self.radius)


class FlowSource:
    """The flow tracker on a camera stream: one tracker update per call."""

    def __init__(self, tracker, camera, stride: int, uncertainty: UncertaintyConfig, on_update=None) -> None:
        self.tracker, self.camera, self.stride = tracker, camera, stride
        self.uncertainty = uncertainty
        self.on_update = on_update  # (TrackResult) -> None, for telemetry
        self.last_accepted_t: float | None = None

    def __call__(self) -> HazardEstimate:
        frame = self.camera.read()
        r = self.tracker.update(frame)
        if self.on_update is not None:
            self.on_update(r)
        u = self.uncertainty
        if r.accepted or self.last_accepted_t is None:
            self.last_accepted_t = frame.timestamp
        age = max(0.0, frame.timestamp - self.last_accepted_t)
        if not u.enabled:
            return HazardEstimate(self.tracker.ellipsoid(), r.velocity)
        # A held estimate has no fresh velocity: extrapolating an old one would compound the error.
        velocity = r.velocity if r.accepted else np.zeros(3)
        return HazardEstimate(
            self.tracker.ellipsoid(), velocity, u.fit_radius, u.growth_mps, u.max_radius, age
        )
