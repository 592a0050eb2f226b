"""Chunked policies without stalls: the next chunk is computed while the current one executes.

Hand-over rule (`ChunkSchedule`):
- A chunk computed from the observation at step s holds the targets for steps s+1, s+2, ...
- The next chunk is requested when `prefetch` actions of the current one remain.
- At the boundary, the new chunk is taken from the entry for the current step (the entries for
  steps that passed while it was computed are skipped). If it is not ready, the loop holds its
  last safe command, counts a late chunk, and takes the chunk as soon as it arrives.
- Synchronous mode (`background=False`) calls the policy inline at the boundary: the loop waits
  for it. It exists to measure the stall the worker removes.
- Off the clock (`wait_late_s` > 0: simulation run as fast as possible), each requested chunk is
  waited for and taken at the step it was requested, so that a run does not depend on how busy
  the machine was or on thread timing: the same episode gives the same commands every time.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .chunk import PolicyChunk, PolicyTiming
from .observation import ImageFeed, Observation, Policy


@dataclass
class ChunkResult:
    actions: np.ndarray | None
    request_step: int
    call_ms: float
    error: str | None = None
    timing: PolicyTiming | None = None
    intent: np.ndarray | None = None  # the policy's own chunk, when a chunk pass changed it
    blocked: bool = False  # the chunk pass predicts a stall on this chunk (PolicyChunk.blocked)


def _call(policy: Policy, obs: Observation, step: int) -> ChunkResult:
    """One policy call; a policy may return a PolicyChunk or a bare (chunk, n) array."""
    t0 = time.perf_counter()
    try:
        out = policy(obs)
        timing = out.timing if isinstance(out, PolicyChunk) else None
        intent = out.intent if isinstance(out, PolicyChunk) else None
        blocked = out.blocked if isinstance(out, PolicyChunk) else False
        actions = np.asarray(out.actions if isinstance(out, PolicyChunk) else out, dtype=float)
        err = None
    except Exception as exc:  # reported to the loop as an event, never raised there
        actions, timing, intent, blocked, err = None, None, None, False, f"{type(exc).__name__}: {exc}"
    return ChunkResult(actions, step, (time.perf_counter() - t0) * 1e3, err, timing, intent, blocked)


class PolicyWorker:
    """One background thread; at most one request in flight. Each request names its policy, so
    one worker (one thread for a whole run) serves every episode's policy in turn."""

    def __init__(self) -> None:
        self._requests: queue.Queue = queue.Queue(maxsize=1)
        self._results: queue.Queue = queue.Queue(maxsize=1)
        self._busy = False
        self._thread = threading.Thread(target=self._serve, name="policy-worker", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            item = self._requests.get()
            if item is None:
                return
            policy, obs, step = item
            self._results.put(_call(policy, obs, step))

    @property
    def busy(self) -> bool:
        return self._busy

    def request(self, policy: Policy, obs: Observation, step: int) -> bool:
        if self._busy:
            return False
        self._busy = True
        self._requests.put((policy, obs, step))
        return True

    def poll(self, wait: float = 0.0) -> ChunkResult | None:
        """The finished chunk, if any; `wait` seconds at most for the one in flight."""
        try:
            result = self._results.get(timeout=wait) if wait > 0 else self._results.get_nowait()
        except queue.Empty:
            return None
        self._busy = False
        return result

    def close(self) -> None:
        self._requests.put(None)
        self._thread.join(timeout=2.0)


class ChunkSchedule:
    """Which target to execute at each step, from chunks that arrive asynchronously."""

    def __init__(
        self,
        policy: Policy,
        background: bool = True,
        prefetch: int = 4,
        on_chunk: Callable[[ChunkResult], None] | None = None,
        worker: PolicyWorker | None = None,
        wait_late_s: float = 0.0,
        cameras: ImageFeed | None = None,
    ) -> None:
        """`cameras`: the rig's, handed to the policy in each observation."""
        self.policy, self.cameras = policy, cameras
        self.background = background
        self.prefetch = prefetch
        self.wait_late_s = wait_late_s
        self._owns_worker = worker is None
        self.worker = (worker or PolicyWorker()) if background else None
        self.on_chunk = on_chunk
        self.current: ChunkResult | None = None
        self.late = False
        self._oldest_request = -(10**9)  # results requested before this step are stale (restart)

    def _accept(self, result: ChunkResult) -> None:
        if result.request_step < self._oldest_request:
            return  # requested before a restart: planned from a state the arm has left
        if self.on_chunk is not None:
            self.on_chunk(result)
        if result.actions is not None and result.error is None:
            self.current = result

    def _observe(self, q: np.ndarray) -> Observation:
        """The observation a chunk is asked with: a copy of q (the loop keeps measuring)."""
        return Observation(np.array(q, dtype=float), self.cameras)

    def restart(self, step: int, obs: np.ndarray) -> None:
        """Drop the current chunk and ask for a fresh one from this state (after a detour)."""
        self.current = None
        self._oldest_request = step - 1
        if self.worker is not None:
            if self.worker.busy:
                self.worker.poll(self.wait_late_s)  # a stale one in flight: let it land, then drop it
            if not self.worker.busy:
                self.worker.request(self.policy, self._observe(obs), step - 1)

    def _remaining(self, step: int) -> int:
        cur = self.current
        if cur is None or cur.actions is None:
            return 0
        return len(cur.actions) - (step - cur.request_step - 1)

    def target(self, step: int, obs: np.ndarray) -> np.ndarray | None:
        """The target for this step, or None when no chunk covers it (the loop then holds)."""
        if self.worker is None:
            if self._remaining(step) <= 0:
                self._accept(_call(self.policy, self._observe(obs), step - 1))
        else:
            done = self.worker.poll()
            if done is not None:
                self._accept(done)
            if self._remaining(step) <= self.prefetch and not self.worker.busy:
                self.worker.request(self.policy, self._observe(obs), step - 1)
                if self.wait_late_s > 0:  # off the clock: the chunk lands at this step, every time
                    done = self.worker.poll(self.wait_late_s)
                    if done is not None:
                        self._accept(done)
            if self._remaining(step) <= 0 and self.wait_late_s > 0:
                done = self.worker.poll(self.wait_late_s)  # off the clock: wait rather than hold
                if done is not None:
                    self._accept(done)
        self.late = self._remaining(step) <= 0
        cur = self.current
        if self.late or cur is None or cur.actions is None:
            return None
        return cur.actions[step - cur.request_step - 1]

    def intent(self, step: int) -> np.ndarray | None:
        """The policy's own target for this step when a chunk pass changed it (else None)."""
        cur = self.current
        if cur is None or cur.intent is None:
            return None
        i = step - cur.request_step - 1
        return cur.intent[i] if 0 <= i < len(cur.intent) else None

    def chunk_end(self) -> np.ndarray | None:
        """Where the current chunk was heading: its last target (the policy's own, if a chunk pass
        changed it); a planner's goal when the policy's final goal is not known."""
        cur = self.current
        if cur is None or cur.actions is None or len(cur.actions) == 0:
            return None
        return np.array((cur.intent if cur.intent is not None else cur.actions)[-1], dtype=float)

    def blocked(self, step: int) -> bool:
        """Whether the chunk this step executes was predicted to stall (by a chunk pass)."""
        cur = self.current
        return (
            cur is not None
            and cur.actions is not None
            and cur.blocked
            and 0 <= step - cur.request_step - 1 < len(cur.actions)
        )

    def prime(self, obs: np.ndarray, step: int, timeout: float = 10.0) -> bool:
        """Before the loop starts: wait for the first chunk (an episode has no command to hold yet)."""
        if self.worker is None:
            return self.target(step, obs) is not None
        self.worker.request(self.policy, self._observe(obs), step - 1)
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            done = self.worker.poll()
            if done is not None:
                self._accept(done)
                return self.current is not None
            time.sleep(0.001)
        return False

    def close(self, timeout: float = 10.0) -> None:
        if self.worker is None:
            return
        if self._owns_worker:
            self.worker.close()
            return
        t_end = time.monotonic() + timeout  # drain a request in flight so the next episode starts clean
        while self.worker.busy and self.worker.poll() is None and time.monotonic() < t_end:
            time.sleep(0.001)
