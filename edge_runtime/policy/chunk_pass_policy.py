"""The chunk pass between a policy and the schedule: every chunk corrected before it runs.

`ChunkPassPolicy` wraps any chunked policy. It runs in the policy worker: it takes the loop's
hazard estimate at the time of the request (aged and extrapolated to that step), corrects the
chunk (`shield.chunk_pass`), keeps the policy's own chunk beside it as the intent (stall detection
judges progress by it), and marks a chunk blocked where the pass predicts a stall, so that the
loop starts its detour at once instead of after the stall has happened:

- the pass found no way around (it braked) and the corrected chunk keeps less than the
  recovery's `progress_min` of the progress its intent asks for over the part that will run (all
  but the last `prefetch` waypoints), or
- over the last `window` corrected chunks the arm itself came closer to their ends (the policy's
  local goals) by less than that share of the motion they asked for: each chunk steers, yet the
  arm circles at the margin and gets nowhere.

For pi0.5 with guidance the same pass also runs inside its flow loop (`policy/pi05/guidance.py`).
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ..shield.chunk_pass import ChunkPass
from .chunk import PolicyChunk, PolicyTiming
from .observation import Observation

if TYPE_CHECKING:
    from ..loop.hazard_estimate import HazardEstimate


class RealizedProgress:
    """How much of what the last corrected chunks asked for the arm actually did."""

    def __init__(self, window: int) -> None:
        self.window = window
        self._chunks: deque[tuple[float, float]] = deque(maxlen=window)  # (realized, asked)
        self._last: tuple[int, np.ndarray, np.ndarray] | None = None  # step, q, intent

    def observe(self, step: int, q: np.ndarray, intent: np.ndarray | None) -> float | None:
        """At a request: score the previous chunk, remember this one (intent None: it was not
        corrected, the window starts over). Returns the window's share, once it is full."""
        last, self._last = self._last, None if intent is None else (step, q.copy(), intent)
        if last is None or intent is None:
            self._chunks.clear()
            return None
        ran = step - last[0]
        if not 0 < ran <= len(last[2]):  # a detour or a restart came between: start over
            self._chunks.clear()
            return None
        # toward the chunk's own end (its local goal), not along its direction: an arm that
        # circles that end at the margin moves as asked but gets no closer
        end = last[2][-1]
        asked = float(np.linalg.norm(last[2][ran - 1] - last[1]))
        if asked > 1e-6:
            self._chunks.append((float(np.linalg.norm(end - last[1]) - np.linalg.norm(end - q)), asked))
        if len(self._chunks) < self.window:
            return None
        return sum(r for r, _ in self._chunks) / max(sum(a for _, a in self._chunks), 1e-12)


class EstimateReadout(Protocol):
    """The loop's held estimates as another thread reads them (`loop.estimate_holder`)."""

    steps_done: int

    def at(self, step: int) -> HazardEstimate | None: ...


class LatencySink(Protocol):
    def record_latency(self, name: str, ms: float) -> None: ...


class ChunkPassPolicy:
    """A policy whose every chunk goes through the chunk pass before the schedule sees it.
    `passes` collects one record per chunk for the logs."""

    def __init__(
        self,
        policy,
        chunk_pass: ChunkPass,
        estimates: EstimateReadout,
        telemetry: LatencySink,
        passes: list,
        progress_min: float | None = None,
        prefetch: int = 4,
        window: int = 3,
    ) -> None:
        """`estimates`: the loop's held estimates and step count, safe to read from the worker.
        `progress_min`: the recovery's; None (no recovery) marks nothing blocked."""
        self.policy, self.chunk_pass, self.estimates, self.passes = policy, chunk_pass, estimates, passes
        self.telemetry = telemetry
        self.progress_min, self.prefetch = progress_min, prefetch
        self.realized = RealizedProgress(window)
        if chunk_pass.config.guidance and hasattr(policy, "attach_guidance"):
            policy.attach_guidance(chunk_pass)  # pi0.5: the same pass inside its flow loop

    def __call__(self, observation: Observation) -> PolicyChunk:
        held = self.estimates
        guidance = None
        if getattr(self.policy, "guided", False):  # pi0.5 with guidance: the flow loop sees the hazard
            out = self.policy(observation, estimate=held.at(held.steps_done))
            guidance = self.policy.last_guidance
        else:
            out = self.policy(observation)
        chunk = (
            out
            if isinstance(out, PolicyChunk)
            else PolicyChunk(np.asarray(out, dtype=float), PolicyTiming(0.0))
        )
        step = held.steps_done  # after the call: the estimate as fresh as it is now
        est = held.at(step)
        if est is None:
            return chunk
        q = np.asarray(observation.q, dtype=float)
        r = self.chunk_pass.correct(q, chunk.actions, est)
        self.telemetry.record_latency("chunk_pass", r.ms)
        share = self.realized.observe(step, q, chunk.actions if r.changed else None)
        blocked = False
        if r.changed and self.progress_min is not None:
            m = max(1, len(r.targets) - self.prefetch)
            planned = self._progress(q, r.targets[:m], chunk.actions[:m])
            braked = r.mode == "brake" and planned < self.progress_min  # no way around in the chunk
            blocked = braked or (share is not None and share < self.progress_min)
        self.passes.append(
            {
                "step": step,
                **(
                    {"guided_at": guidance.flow_times, "guidance": guidance.statuses}
                    if guidance is not None
                    else {}
                ),
                "status": r.status,
                "mode": r.mode,
                "changed": r.changed,
                "blocked": blocked,
                "realized_progress": None if share is None else round(share, 3),
                "min_margin_before_m": round(r.min_margin_before, 5),
                "min_margin_after_m": round(r.min_margin_after, 5),
                "max_change_rad": round(float(np.max(np.abs(r.targets - chunk.actions))), 5),
                "ms": round(r.ms, 3),
            }
        )
        return PolicyChunk(
            r.targets, chunk.timing, intent=chunk.actions if r.changed else None, blocked=blocked
        )

    @staticmethod
    def _progress(q: np.ndarray, planned: np.ndarray, intent: np.ndarray) -> float:
        """How far the planned chunk's end goes along the intent's (1: all the way); 1 when the
        intent asks for almost no motion."""
        want = intent[-1] - q
        norm2 = float(want @ want)
        if norm2 < 1e-6:
            return 1.0
        return float((planned[-1] - q) @ want) / norm2
