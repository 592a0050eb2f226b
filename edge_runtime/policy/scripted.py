"""A scripted nominal policy: joint-space waypoint following that ignores every hazard.

Like a VLA it answers each call with a chunk of joint-position targets (10 by default),
planned open-loop from the state it was called at.
"""

from __future__ import annotations

import time

import numpy as np

from .chunk import PolicyChunk, PolicyTiming
from .observation import Observation


class WaypointPolicy:
    def __init__(self, goal: np.ndarray, max_speed: float = 0.8, dt: float = 0.05, chunk: int = 10) -> None:
        if max_speed <= 0 or dt <= 0 or chunk < 1:
            raise ValueError("max_speed, dt and chunk must be positive")
        self.goal = np.asarray(goal, dtype=float)
        self.max_step = max_speed * dt
        self.chunk = chunk

    def __call__(self, observation: Observation) -> PolicyChunk:
        t0 = time.perf_counter()
        out = np.empty((self.chunk, self.goal.size))
        cur = np.asarray(observation.q, dtype=float).copy()
        for i in range(self.chunk):
            delta = self.goal - cur
            scale = np.max(np.abs(delta)) / self.max_step
            cur = cur + (delta / scale if scale > 1.0 else delta)
            out[i] = cur
        return PolicyChunk(out, PolicyTiming((time.perf_counter() - t0) * 1e3))
