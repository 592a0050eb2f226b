"""Guidance inside pi0.5's flow loop: the chunk the loop is heading for, projected onto the safe set.

pi0.5 integrates its sample from noise (flow time t = 1) to the chunk (t = 0). On the straight
path x_t = t e + (1 - t) x_0 the network predicts the velocity v = e - x_0, and each Euler step
is x += dt v with dt = -1 / steps. So at flow time t the loop already says where it is going:

    clean chunk  x0_hat = x_t - t v          noise  e_hat = x_t + (1 - t) v

At the guided flow times (`ChunkPassConfig.flow_times`, both ends included) x0_hat goes through
the chunk pass's QP (`ChunkPass.project`: the smallest smooth correction that clears the
predicted hazard, in joint space), and the step continues on the straight path from e_hat to the
corrected chunk:

    x_(t+dt) = (t + dt) e_hat + (1 - t - dt) x0_hat'

The network's remaining steps start from a sample whose clean chunk is already clear, so they
refine that chunk rather than the one that ran into the hazard. The chunk pass still runs on the
finished chunk and the per-step shield still certifies every command; guidance only means less is
left for them to correct. Like the chunk pass it is off by default (`chunk_pass.guidance`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

FLOW_TIME_TOL = 1e-6  # flow times are sums of float steps: 1 - 4 * 0.1 is not exactly 0.6


@dataclass
class GuidanceRecord:
    """One call's guidance: the flow times it projected at, and what each projection did."""

    flow_times: list[float] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    ms: float = 0.0  # the projections' time, inside the call


class ChunkGuide:
    """The chunk pass bound to one policy call: the measured joints, the predicted hazard, and
    the maps between pi0.5's normalized actions and joint targets (the first n action dims)."""

    def __init__(
        self,
        project: Callable,
        q0: np.ndarray,
        hazard,
        to_joint: Callable[[np.ndarray], np.ndarray],
        to_unit: Callable[[np.ndarray], np.ndarray],
        n: int,
        flow_times: tuple[float, float],
    ) -> None:
        """`project(q0, targets, hazard, bounds=...)`: `ChunkPass.project`."""
        self.project, self.q0, self.hazard = project, np.asarray(q0, dtype=float), hazard
        self.to_joint, self.to_unit, self.n = to_joint, to_unit, n
        self.lo, self.hi = flow_times
        # what the policy can say: its normalized range (+-1) in joints, which the QP must keep
        self.bounds = (to_joint(np.full(n, -1.0)), to_joint(np.full(n, 1.0)))
        self.record = GuidanceRecord()

    def active(self, t: float) -> bool:
        return self.lo - FLOW_TIME_TOL <= t <= self.hi + FLOW_TIME_TOL

    def __call__(self, t: float, clean: np.ndarray) -> np.ndarray | None:
        """The corrected clean chunk (chunk, max_action_dim), or None where it was already clear."""
        t0 = time.perf_counter()
        unit = np.clip(clean[:, : self.n], -1.0, 1.0)
        targets = self.to_joint(unit)
        r = self.project(self.q0, targets, self.hazard, bounds=self.bounds)
        self.record.flow_times.append(round(float(t), 6))
        self.record.statuses.append(r.status)
        out = None
        if r.changed:  # changed entries are replaced (not shifted: an entry past +-1 was clipped)
            out = np.array(clean, dtype=np.float32)
            moved = r.targets != targets
            out[:, : self.n][moved] = self.to_unit(r.targets)[moved]
        self.record.ms += (time.perf_counter() - t0) * 1e3
        return out


def guided_step(x: np.ndarray, v: np.ndarray, t: float, dt: float, guide: ChunkGuide) -> bool:
    """One Euler step of the flow loop with guidance at flow time t, in place on x (1, chunk, dim).
    Returns whether the projection changed the chunk (else it is the plain step x += dt v)."""
    clean = x[0] - t * v[0]
    fixed = guide(t, clean)
    if fixed is None:
        x += dt * v
        return False
    noise = x[0] + (1.0 - t) * v[0]
    x[0] = (t + dt) * noise + (1.0 - t - dt) * fixed
    return True
