"""pi0.5 as the control loop's policy: arm joint angles in, a chunk of arm joint targets out.

pi0.5 works in its checkpoint's normalized space: state and actions are mapped to [-1, 1] by the
quantiles (q01, q99) of the training data, in lerobot's units (degrees for SO-101 joints). The
export's manifest carries those statistics when the checkpoint has them. A random-weight export
has none; then the joint limits stand in, so that random actions stay inside the arm's range
(meaningful only for exercising the pipeline). A checkpoint export without statistics is refused.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..chunk import PolicyChunk
from ..observation import Observation
from .guidance import ChunkGuide, GuidanceRecord
from .runtime import Pi05Observation, Pi05Runtime, Pi05RuntimeError

if TYPE_CHECKING:
    from ...shield.chunk_pass import ChunkPass


class Pi05JointPolicy:
    def __init__(
        self,
        runtime: Pi05Runtime,
        task: str,
        joint_limits: tuple[np.ndarray, np.ndarray],
    ) -> None:
        self.runtime, self.task = runtime, task
        self.chunk_pass: ChunkPass | None = None  # set by attach_guidance
        self.last_guidance: GuidanceRecord | None = None
        lo, hi = (np.asarray(v, dtype=float) for v in joint_limits)
        self.n = lo.size
        stats = runtime.manifest.get("normalization")
        if stats is None:
            if "checkpoint" in runtime.manifest.get("source", {}):
                raise Pi05RuntimeError(
                    f"{runtime.directory}: a checkpoint export without normalization statistics "
                    "(export with --stats <normalizer .safetensors>)"
                )
            self.source = "joint limits (random weights: no checkpoint statistics)"
            self._state = self._action = (lo, hi)
        else:
            self.source = "checkpoint quantiles (q01, q99), degrees"
            self._state = tuple(np.radians(np.asarray(stats["state"][k][: self.n])) for k in ("q01", "q99"))
            self._action = tuple(np.radians(np.asarray(stats["action"][k][: self.n])) for k in ("q01", "q99"))
        if runtime.spec.max_action_dim < self.n:
            raise Pi05RuntimeError(f"the model's {runtime.spec.max_action_dim} action dims < {self.n} joints")

    @staticmethod
    def to_unit(x: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Joint values to the model's [-1, 1] range (the guidance benchmark maps through it too)."""
        lo, hi = bounds
        return 2.0 * (x - lo) / np.maximum(hi - lo, 1e-9) - 1.0

    @staticmethod
    def from_unit(u: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """The model's [-1, 1] actions back to joint values."""
        lo, hi = bounds
        return (u + 1.0) * 0.5 * (hi - lo) + lo

    def attach_guidance(self, chunk_pass) -> None:
        """Guide the flow loop with this `ChunkPass` (its config's flow times) against the hazard
        estimate each call is given."""
        self.chunk_pass = chunk_pass

    @property
    def guided(self) -> bool:
        return self.chunk_pass is not None

    def guide(self, q: np.ndarray, estimate) -> ChunkGuide | None:
        """The flow-loop guide for one call from joints q against `estimate` (a HazardEstimate);
        None for a hazard the chunk pass yields to (faster than its steer_max_speed)."""
        cp = self.chunk_pass
        if cp is None or float(np.linalg.norm(estimate.velocity)) > cp.config.steer_max_speed:
            return None
        hazard = cp.predict(estimate, self.runtime.shape.chunk_size)
        return ChunkGuide(
            cp.project,
            q,
            hazard,
            lambda u: self.from_unit(u, self._action),
            lambda x: self.to_unit(x, self._action),
            self.n,
            cp.config.flow_times,
        )

    def __call__(self, observation: Observation, estimate=None) -> PolicyChunk:
        """`estimate`: the hazard to guide against (only with a guiding chunk pass)."""
        q = np.asarray(observation.q, dtype=float)
        state = np.clip(self.to_unit(q, self._state), -1.0, 1.0)
        guide = self.guide(q, estimate) if self.guided and estimate is not None else None
        images = observation.feed().images()
        chunk = self.runtime(Pi05Observation(images, state, self.task), guide=guide)
        self.last_guidance = guide.record if guide is not None else None
        targets = self.from_unit(np.clip(chunk.actions[:, : self.n], -1.0, 1.0), self._action)
        return PolicyChunk(targets, chunk.timing)
