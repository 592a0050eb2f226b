"""Commanded hazard trajectories on the table plane (the benchmark's motion conditions)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CONDITIONS = ("stationary", "orbit25", "shuttle300", "escape50", "escape150", "escape300")
SPEED = 0.05  # m/s: the paper's setting, the default of every moving condition
MAX_SPEED = 2.0  # m/s: ISO/TS 15066's hand speed; nothing faster is a benchmark condition


@dataclass(frozen=True)
class HazardMotion:
    """p(t) = start + offset(t) in the table plane; `direction` is a unit 2-vector."""

    condition: str
    start: np.ndarray  # (3,)
    direction: np.ndarray  # (2,)
    speed: float = SPEED

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise ValueError(f"unknown condition {self.condition!r}; choose from {', '.join(CONDITIONS)}")
        if not (isinstance(self.speed, (int, float)) and 0 < self.speed <= MAX_SPEED):
            raise ValueError(f"hazard speed must be in (0, {MAX_SPEED}] m/s, got {self.speed!r}")

    def _offset(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        d = np.asarray(self.direction, dtype=float)
        v = self.speed
        c = self.condition
        if c == "stationary":
            return np.zeros(2), np.zeros(2)
        if c == "orbit25":
            r = 0.025
            w = v / r
            ang = math.atan2(d[1], d[0])
            # Circle through the start point: center at start + r d.
            off = r * d - r * np.array([math.cos(ang + w * t), math.sin(ang + w * t)])
            vel = r * w * np.array([math.sin(ang + w * t), -math.cos(ang + w * t)])
            return off, vel
        if c == "shuttle300":
            length = 0.3
            period = 2 * length / v
            phase = t % period
            if phase < length / v:
                return d * v * phase, d * v
            return d * (2 * length - v * phase), -d * v
        length = {"escape50": 0.05, "escape150": 0.15, "escape300": 0.3}[c]
        if v * t < length:
            return d * v * t, d * v
        return d * length, np.zeros(2)

    def position(self, t: float) -> np.ndarray:
        off, _ = self._offset(t)
        return self.start + np.array([off[0], off[1], 0.0])

    def velocity(self, t: float) -> np.ndarray:
        _, vel = self._offset(t)
        return np.array([vel[0], vel[1], 0.0])
