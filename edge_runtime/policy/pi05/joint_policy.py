"""pi0.5 as the control loop's policy: arm joint angles in, a chunk of arm joint targets out.

pi0.5 works in its checkpoint's normalized space: state and actions are mapped to [-1, 1] by the
quantiles (q01, q99) of the training data, in lerobot's units (degrees for SO-101 joints). The
export's manifest carries those statistics when the checkpoint has them. A random-weight export
has none; then the joint limits stand in, so that random actions stay inside the arm's range
(meaningful only for exercising the pipeline). A checkpoint export without statistics is refused.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..chunk import PolicyChunk
from .runtime import Pi05Observation, Pi05Runtime, Pi05RuntimeError


class Pi05JointPolicy:
    def __init__(
        self,
        runtime: Pi05Runtime,
        task: str,
        images: Callable[[], list[np.ndarray]],
        joint_limits: tuple[np.ndarray, np.ndarray],
    ) -> None:
        self.runtime, self.task, self.images = runtime, task, images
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
    def _to_unit(x: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        lo, hi = bounds
        return 2.0 * (x - lo) / np.maximum(hi - lo, 1e-9) - 1.0

    @staticmethod
    def _from_unit(u: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        lo, hi = bounds
        return (u + 1.0) * 0.5 * (hi - lo) + lo

    def __call__(self, q: np.ndarray) -> PolicyChunk:
        state = np.clip(self._to_unit(np.asarray(q, dtype=float), self._state), -1.0, 1.0)
        chunk = self.runtime(Pi05Observation(self.images(), state, self.task))
        targets = self._from_unit(np.clip(chunk.actions[:, : self.n], -1.0, 1.0), self._action)
        return PolicyChunk(targets, chunk.timing)
