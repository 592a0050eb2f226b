"""The control loop: barrier every step, hazard update every stride, policy chunks in the background.

Pacing uses the monotonic clock: step k is due at t0 + k * period. A step that starts late
counts as jitter; one that ends past its deadline is an overrun. Any workload that raises,
returns non-finite numbers or misses its deadline makes the arm hold its last safe command, and
the event is recorded. Nothing on the step path writes to a file or a log.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hardware.arm import ARM_KEYS

from .policy.worker import ChunkResult, ChunkSchedule, PolicyWorker
from .shield import Ellipsoid, Shield
from .telemetry import Telemetry


@dataclass(frozen=True)
class LoopConfig:
    period: float = 0.05
    realtime: bool = True
    hazard_stride: int = 5
    barrier_deadline_ms: float = 10.0
    hazard_deadline_ms: float = 20.0
    background_policy: bool = True
    prefetch: int = 4


@dataclass
class StepOutcome:
    target: np.ndarray
    held: bool


class ControlLoop:
    """Drives one arm through one episode at a time.

    `policy(q) -> (chunk, n)` targets; `hazard_source() -> (Ellipsoid, velocity)` is the
    hazard estimate workload (run every `hazard_stride` steps).
    """

    def __init__(
        self,
        arm,
        shield: Shield,
        policy: Callable[[np.ndarray], np.ndarray],
        hazard_source: Callable[[], tuple[Ellipsoid, np.ndarray]],
        telemetry: Telemetry,
        config: LoopConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        worker: PolicyWorker | None = None,
    ) -> None:
        self.arm = arm
        self.shield = shield
        self.hazard_source = hazard_source
        self.telemetry = telemetry
        self.config = config or LoopConfig()
        self.clock = clock
        self.sleep = sleep
        self.schedule = ChunkSchedule(
            policy,
            background=self.config.background_policy,
            prefetch=self.config.prefetch,
            on_chunk=self._on_chunk,
            worker=worker,
            wait_late_s=0.0 if self.config.realtime else 10.0,
        )
        self.hazard: Ellipsoid | None = None
        self.hazard_velocity = np.zeros(3)
        self.last_safe: np.ndarray | None = None
        self.stop_requested = False
        self.paused = False
        self.periods_ms: list[float] = []
        self.steps_done = 0
        self._last: tuple = (math.nan, math.nan, (math.nan,) * 3, False)

    def _on_chunk(self, result: ChunkResult) -> None:
        tel = self.telemetry
        tel.record_latency("policy", result.call_ms)
        if result.timing is not None:
            for name, ms in result.timing.parts().items():
                tel.record_latency(name, ms)
        tel.count("chunks")
        bad = result.error or (result.actions is not None and not np.all(np.isfinite(result.actions)))
        if bad:
            tel.event("fault", "policy", result.error or "non-finite actions in chunk")
            result.actions = None

    def _read_q(self) -> np.ndarray:
        obs = self.arm.get_observation()
        return np.radians([obs[k] for k in ARM_KEYS])

    def _send(self, target: np.ndarray) -> None:
        self.arm.send_action({k: math.degrees(v) for k, v in zip(ARM_KEYS, target, strict=True)})

    def _update_hazard(self, step: int, record: bool = True) -> None:
        if self.hazard is not None and step % self.config.hazard_stride != 0:
            return
        t0 = time.perf_counter()
        try:
            hazard, velocity = self.hazard_source()
            if not (np.all(np.isfinite(hazard.center)) and np.all(np.isfinite(velocity))):
                raise ValueError("non-finite hazard estimate")
        except Exception as exc:
            self.telemetry.event("fault", "hazard", f"{type(exc).__name__}: {exc}; kept last estimate")
            return
        ms = (time.perf_counter() - t0) * 1e3
        if not record:  # the reset-time estimate (first frame, fit) is not a loop update
            self.hazard, self.hazard_velocity = hazard, velocity
            return
        self.telemetry.record_latency("hazard", ms)
        if self.config.realtime and ms > self.config.hazard_deadline_ms:
            self.telemetry.event("overrun", "hazard", f"{ms:.1f} ms > {self.config.hazard_deadline_ms} ms")
        self.hazard, self.hazard_velocity = hazard, velocity

    def step(self, step: int) -> StepOutcome:
        """One control step (no pacing): observe, hazard, policy target, barrier, send."""
        tel = self.telemetry
        q = self._read_q()
        if self.last_safe is None:
            self.last_safe = q.copy()  # the first command starts from the measured position
        self._update_hazard(step)
        nominal = self.schedule.target(step, q)
        held, corrected, min_h = False, False, math.nan
        t0 = time.perf_counter()
        if nominal is None or self.hazard is None or self.paused:
            held = True
            if nominal is None and not self.paused:
                tel.count("chunks_late")
                tel.event("chunk_late", "policy", f"no chunk covers step {step}; holding")
            target = self.last_safe
        else:
            try:
                target, result = self.shield.filter_joint_target(
                    q, nominal, [self.hazard], hazard_velocities=[self.hazard_velocity]
                )
                ms = (time.perf_counter() - t0) * 1e3
                min_h, corrected = result.min_h, result.corrected
                if result.status == "invalid_input":
                    raise ValueError("non-finite or misshapen policy target")
                if result.status != "optimal":
                    tel.count("infeasible")
                    tel.event("infeasible", "barrier", f"{result.status}; applied {result.fallback}")
                if ms > self.config.barrier_deadline_ms:
                    raise TimeoutError(f"barrier took {ms:.1f} ms > {self.config.barrier_deadline_ms} ms")
                if not np.all(np.isfinite(target)):
                    raise ValueError("non-finite filtered target")
            except Exception as exc:
                tel.event("hold", "barrier", f"{type(exc).__name__}: {exc}")
                held, target = True, self.last_safe
        barrier_ms = (time.perf_counter() - t0) * 1e3
        if held:
            tel.count("holds")
        else:
            tel.record_latency("barrier", barrier_ms)
        self._send(target)
        self.last_safe = np.array(target, dtype=float)
        center = self.hazard.center if self.hazard is not None else (math.nan,) * 3
        self._last = (barrier_ms, min_h, center, corrected)
        return StepOutcome(self.last_safe, held)

    def run(self, steps: int, on_step: Callable[[int], None] | None = None) -> None:
        """Run `steps` paced steps (or as fast as possible when not realtime)."""
        cfg = self.config
        tel = self.telemetry
        q0 = self._read_q()
        if not self.schedule.prime(q0, 0):
            tel.event("fault", "policy", "no first chunk before the episode started; holding")
        self._update_hazard(0, record=False)
        if self.hazard is not None:
            self.shield.reset(q0, [self.hazard])  # z at the best planes before the deadline applies
        start = self.clock()
        prev = None
        for k in range(steps):
            if self.stop_requested:
                break
            due = start + k * cfg.period
            if cfg.realtime:
                wait = due - self.clock()
                if wait > 0:
                    self.sleep(wait)
            began = self.clock()
            if prev is not None:
                self.periods_ms.append((began - prev) * 1e3)
            prev = began
            jitter_ms = (began - due) * 1e3 if cfg.realtime else 0.0
            self.step(k)
            elapsed = self.clock() - began
            tel.record_latency("step", elapsed * 1e3)
            if cfg.realtime and self.clock() > due + cfg.period:
                tel.count("overruns")
                tel.event(
                    "overrun", "loop", f"step {k} ended {1e3 * (self.clock() - due):.1f} ms after it was due"
                )
            barrier_ms, min_h, center, corrected = self._last
            tel.step(jitter_ms, barrier_ms, min_h, center, corrected)
            self.steps_done = k + 1
            if on_step is not None:
                on_step(k)

    def hold(self) -> None:
        """Send the last safe command once more (used on stop and on faults outside a step)."""
        if self.last_safe is not None:
            self._send(self.last_safe)

    def close(self) -> None:
        self.schedule.close()
