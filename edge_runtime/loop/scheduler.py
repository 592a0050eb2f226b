"""The control loop: barrier every step, hazard update every stride, policy chunks in the background.

Pacing uses the monotonic clock: step k is due at t0 + k * period. A step that starts late
counts as jitter; one that ends past its deadline is an overrun. Any workload that raises,
returns non-finite numbers or misses its deadline makes the arm hold its last safe command, and
the event is recorded. Two faults end the loop instead (`FATAL_FAULTS`): an arm that cannot be
controlled, and a camera that stopped (the hazard estimate would go stale while the arm moves).
Nothing on the step path writes to a file or a log.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hardware.arm import Arm, ArmFault
from hardware.camera import CameraStopped

from ..policy.observation import ImageFeed, Policy
from ..policy.worker import ChunkResult, ChunkSchedule, PolicyWorker
from ..shield import Ellipsoid, Shield, ShieldResult
from ..telemetry import Telemetry
from .estimate_holder import EstimateHolder
from .hazard_estimate import HazardEstimate
from .plan_report import RECOVERY_TAKEN, report_plan
from .recovery import StallRecovery

if TYPE_CHECKING:
    from ..server.scene_view import SceneView

FATAL_FAULTS = (ArmFault, CameraStopped)
# Off the clock a chunk lands at the step it was asked at, however loaded the machine (a first
# call's numba compile included; 10 s once let a chunk land late under load), short of a hang.
OFF_CLOCK_WAIT_S = 120.0


@dataclass(frozen=True)
class LoopConfig:
    period: float = 0.05
    realtime: bool = True
    hazard_stride: int = 5
    barrier_deadline_ms: float = 10.0
    hazard_deadline_ms: float = 20.0
    background_policy: bool = True
    prefetch: int = 4
    extrapolate: bool = False  # move the held hazard estimate along its velocity between updates
    # The hazard stride adapts to the estimate: `hazard_stride` steps while the hazard is still,
    # fewer as it moves, so that it travels at most `hazard_travel` m between measurements (at its
    # estimated speed, or the radius's growth where that is faster), never
    # below `hazard_min_stride`; a stale estimate is measured at the shortest stride.
    hazard_min_stride: int = 1
    hazard_travel: float = 0.0125

    def stride_for(self, estimate: HazardEstimate | None) -> int:
        """Control steps until the next hazard measurement after this estimate."""
        if estimate is None:
            return 1
        longest = self.hazard_stride
        shortest = max(1, min(self.hazard_min_stride, longest))
        if estimate.stale:
            return shortest
        # The velocity is smoothed: at a turn it falls towards zero while the hazard still moves at
        # full speed. The radius's growth (which carries the recent prediction errors) does not.
        speed = max(float(np.linalg.norm(estimate.velocity)), estimate.growth_mps)
        steps = self.hazard_travel / max(1e-9, speed * self.period)
        return max(shortest, min(longest, int(steps + 1e-9)))


@dataclass
class StepOutcome:
    """What one step did: the target sent and what telemetry records of it."""

    target: np.ndarray
    held: bool
    active: bool = False  # a barrier row was active
    recovering: bool = False
    barrier_ms: float = math.nan
    min_h: float = math.nan
    hazard_center: tuple | np.ndarray = (math.nan,) * 3
    corrected: bool = False
    radius: float = 0.0
    stale_hold: bool = False  # the hazard estimate was too uncertain to follow the policy by


class ControlLoop:
    """Drives one arm through one episode at a time.

    `policy(observation) -> PolicyChunk` (or a (chunk, n) array) of targets, asked with the
    joint state and the rig's `cameras`; `hazard_source() -> HazardEstimate` (or a tuple
    (Ellipsoid, velocity)) is the hazard estimate workload, run every `hazard_stride` steps. A
    source of several hazards (`HazardSet`) returns a list with one entry per hazard, None where
    that hazard has no new measurement: each estimate ages from its own measurement, and every
    hazard gets its barrier rows. The one nearest to a guard is the one a detour goes around.
    `shield=None` runs unshielded (the benchmark's baseline; `run` never does). `recovery`, when
    given, replaces the policy's nominal with a detour after a stall (edge_runtime.loop.recovery).
    """

    def __init__(
        self,
        arm: Arm,
        shield: Shield | None,
        policy: Policy,
        hazard_source: Callable[[], HazardEstimate | tuple[Ellipsoid, np.ndarray] | list | None],
        telemetry: Telemetry,
        config: LoopConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        worker: PolicyWorker | None = None,
        recovery: StallRecovery | None = None,
        halt: threading.Event | None = None,
        view: SceneView | None = None,
        end: threading.Event | None = None,
        holder: EstimateHolder | None = None,
        cameras: ImageFeed | None = None,
    ) -> None:
        """`halt`, when set, holds the arm at every step it is set: the run's stop switch, read
        by this loop directly so that a stop sent while this loop is being built is not lost.
        `end`, when set, ends the loop before its next step (a stop signal: Ctrl-C, SIGTERM); it is
        a flag read here, not an exception, so that no pipe, lock or bus write is cut halfway.
        `view`, when given, is handed every hazard measurement (the dashboard's camera panel)."""
        self.arm = arm
        self.halt = halt
        self.end = end
        self.view = view
        self.shield = shield
        self.hazard_source = hazard_source
        self.telemetry = telemetry
        self.config = config or LoopConfig()
        self.clock = clock
        self.sleep = sleep
        self.recovery = recovery
        self.keys = tuple(arm.joint_keys)  # the arm says which joints it takes
        self._arm_bounds = arm.next_target_bounds  # bound once, not looked up per step
        self.schedule = ChunkSchedule(
            policy,
            background=self.config.background_policy,
            prefetch=self.config.prefetch,
            on_chunk=self._on_chunk,
            worker=worker,
            wait_late_s=0.0 if self.config.realtime else OFF_CLOCK_WAIT_S,
            cameras=cameras,
        )
        # one estimate per hazard, once all are measured; readable from the policy worker
        self.held = holder or EstimateHolder(self.config.period, self.config.extrapolate)
        self._stride = 1
        self.stale_hold = False  # the estimate is too uncertain to follow the policy by
        self._plans_seen = 0
        self.last_safe: np.ndarray | None = None
        self.q: np.ndarray | None = None  # the last measured joint state
        self.stop_requested = False
        self.paused = False
        self.periods_ms: list[float] = []
        self.steps_done = 0
        self.last_result: ShieldResult | None = None

    @property
    def estimates(self) -> list[HazardEstimate] | None:
        """Every hazard's last measurement (None until all are measured)."""
        held = self.held.held
        return None if held is None else list(held.estimates)

    @property
    def primary(self) -> int:
        """The hazard nearest to a guard at the last filtered step."""
        return self.held.primary

    @property
    def estimate(self) -> HazardEstimate | None:
        """The nearest hazard's last measurement."""
        return None if self.estimates is None else self.estimates[self.primary]

    @property
    def hazard(self) -> Ellipsoid | None:
        return None if self.estimate is None else self.estimate.ellipsoid

    def _on_chunk(self, result: ChunkResult) -> None:
        tel = self.telemetry
        tel.record_latency("policy", result.call_ms)
        if result.timing is not None:
            for name, ms in result.timing.parts().items():
                tel.record_latency(name, ms)
        tel.count("chunks")
        bad = result.error or (result.actions is not None and not np.all(np.isfinite(result.actions)))
        if result.error is not None:
            tel.count("policy_errors")
        if bad:
            tel.event("fault", "policy", result.error or "non-finite actions in chunk")
            result.actions = None

    def _read_q(self) -> np.ndarray:
        obs = self.arm.get_observation()
        self.q = np.radians([obs[k] for k in self.keys])
        return self.q

    def _send(self, target: np.ndarray) -> np.ndarray:
        """Send the target; what the arm reports it sent becomes the last safe command."""
        sent = self.arm.send_action({k: math.degrees(v) for k, v in zip(self.keys, target, strict=True)})
        if isinstance(sent, dict) and all(k in sent for k in self.keys):
            return np.radians([float(sent[k]) for k in self.keys])
        return np.array(target, dtype=float)

    def _update_hazard(self, step: int, record: bool = True) -> None:
        if self.shield is None:
            return  # unshielded (the benchmark's baseline): nothing reads an estimate
        snapshot = self.held.held
        held = None if snapshot is None else snapshot.estimates
        if snapshot is not None and step - min(snapshot.steps) < self._stride:
            return
        t0 = time.perf_counter()
        try:
            got = self.hazard_source()
            items = got if isinstance(got, list) else [got]
            if held is not None and len(items) != len(held):
                raise ValueError(f"{len(items)} hazard estimates after {len(held)}")
            fresh: list[HazardEstimate | None] = []
            for item in items:
                est: HazardEstimate | None
                if item is None or isinstance(item, HazardEstimate):
                    est = item
                else:
                    est = HazardEstimate(item[0], np.asarray(item[1], dtype=float))
                if est is not None and not (
                    np.all(np.isfinite(est.ellipsoid.center))
                    and np.all(np.isfinite(est.velocity))
                    and math.isfinite(est.radius)
                ):
                    raise ValueError("non-finite hazard estimate")
                fresh.append(est)
            if all(e is None for e in fresh) and held is not None:
                return  # no new measurement yet: the held estimates age on
            if held is None and any(e is None for e in fresh):
                return  # not every hazard measured yet: the step holds (no estimate)
        except FATAL_FAULTS as exc:
            self.telemetry.event("fault", "hazard", f"{type(exc).__name__}: {exc}; the loop ends")
            raise
        except Exception as exc:
            self.telemetry.event("fault", "hazard", f"{type(exc).__name__}: {exc}; kept last estimate")
            return
        ms = (time.perf_counter() - t0) * 1e3
        if snapshot is None:  # every hazard measured (checked above)
            estimates = [e for e in fresh if e is not None]
            steps = [step] * len(estimates)
        else:
            estimates, steps = list(snapshot.estimates), list(snapshot.steps)
            for i, new in enumerate(fresh):
                if new is not None:
                    estimates[i], steps[i] = new, step
        self.held.publish(estimates, steps)
        self._stride = min(self.config.stride_for(e) for e in estimates)
        if self.view is not None and self.q is not None:
            self.view.offer(step, self.q, estimates)
        if not record:  # the reset-time estimate (first frame, fit) is not a loop update
            return
        self.telemetry.record_latency("hazard", ms)
        if self.config.realtime and ms > self.config.hazard_deadline_ms:
            self.telemetry.event("overrun", "hazard", f"{ms:.1f} ms > {self.config.hazard_deadline_ms} ms")

    def current_estimates(self, step: int) -> list[HazardEstimate] | None:
        """Every hazard's held estimate at this step: aged (radius grown) and, if configured,
        extrapolated from its own measurement."""
        return self.held.all_at(step)

    def current_estimate(self, step: int) -> HazardEstimate | None:
        """The nearest hazard's held estimate at this step (see `current_estimates`)."""
        return self.held.at(step)

    def _report_plan(self, step: int) -> None:
        if self.recovery is not None:
            self._plans_seen = len(self.recovery.plans)
            report_plan(self.telemetry, self.recovery, step)

    def _nominal(self, step: int, q: np.ndarray, ests) -> tuple[np.ndarray | None, bool]:
        rec = self.recovery
        if rec is not None and rec.active:
            # the hazard as it is now, should a planned path get stuck and be planned again
            now = None if not ests else ests[0] if len(ests) == 1 else ests
            replans = rec.replans
            target = rec.target(q, now)
            if rec.replans > replans:
                self.telemetry.count("replans")
                self.telemetry.event(
                    "recovery", "planner", f"the planned path is held off at step {step}; planning again"
                )
            if len(rec.plans) > self._plans_seen:
                self._report_plan(step)
            if rec.active:
                return target, True
            rec.handed_back = False
            self.telemetry.event("recovery", "barrier", f"detour done at step {step}; fresh chunk")
            self.schedule.restart(step, q)
        return self.schedule.target(step, q), False

    def step(self, step: int) -> StepOutcome:
        """One control step (no pacing): observe, hazard, nominal target, barrier, send."""
        q = self._read_q()
        if self.last_safe is None:
            self.last_safe = q.copy()  # the first command starts from the measured position
        self._update_hazard(step)
        ests = self.current_estimates(step)
        nominal, recovering = self._nominal(step, q, ests)
        ests, est, nominal = self._unless_lost(ests, nominal)
        target, held, corrected, min_h, active, est, barrier_ms = self._filtered(step, q, nominal, ests, est)
        sent = self.last_safe = self._send(target)
        if self.recovery is not None and not held and not recovering and est is not None and ests is not None:
            self._watch_stall(step, q, nominal, sent, est, ests, active)
        return StepOutcome(
            self.last_safe,
            held,
            active,
            recovering,
            barrier_ms,
            min_h,
            est.ellipsoid.center if est is not None else (math.nan,) * 3,
            corrected,
            0.0 if est is None else est.radius,
            self.stale_hold,
        )

    def _unless_lost(self, ests, nominal):
        """The estimates and the nominal as they stand, unless a hazard's estimate grew too
        uncertain to follow the policy by: then that one at its largest margin, and the arm holds
        (or retreats). Returns (estimates, the one a detour goes around, nominal)."""
        uncertain = [i for i, e in enumerate(ests) if e.too_uncertain] if ests is not None else []
        if ests is None or not uncertain:
            self.stale_hold = False
            return ests, None if ests is None else ests[self.primary], nominal
        # No cap a moving hazard could outrun: hold still against the largest margin the arm
        # can keep, and let the barrier program back the arm away from it.
        if not self.stale_hold:
            lost = ests[uncertain[0]]
            self.telemetry.count("stale_holds")
            self.telemetry.event(
                "stale_hold",
                "hazard",
                f"hazard estimate radius {1e3 * lost.radius:.0f} mm > {1e3 * lost.max_radius:.0f} mm "
                f"(last measurement {'rejected' if lost.stale else 'old'}); holding until it is measured",
            )
        self.stale_hold = True
        ests = [
            HazardEstimate(e.ellipsoid, e.velocity, e.max_radius, 0.0, e.max_radius, 0.0, True)
            if e.too_uncertain
            else e
            for e in ests
        ]
        rec = self.recovery
        if rec is not None and rec.config.enabled and rec.config.retreat_when_lost:
            nominal = rec.retreat(self.last_safe)
        elif nominal is not None:
            nominal = self.last_safe
        return ests, ests[uncertain[0]], nominal

    def _filtered(self, step: int, q: np.ndarray, nominal, ests, est):
        """The barrier's target for the nominal, or the last safe command where there is nothing to
        filter or a workload failed (held). Returns (target, held, corrected, min h, a row active,
        the hazard nearest a guard, barrier ms)."""
        tel = self.telemetry
        held, corrected, min_h, active = False, False, math.nan, False
        self.last_result = None
        t0 = time.perf_counter()
        halted = self.paused or (self.halt is not None and self.halt.is_set())
        if nominal is None or (self.shield is not None and ests is None) or halted:
            held = True
            if nominal is None and not halted:
                tel.count("chunks_late")
                tel.event("chunk_late", "policy", f"no chunk covers step {step}; holding")
            target = self.last_safe
        elif self.shield is None or ests is None:
            target = np.asarray(nominal, dtype=float)
        else:
            try:
                bounds = self._arm_bounds()
                target, result = self.shield.filter_joint_target(q, nominal, ests, bounds)
                self.last_result = result
                k = len(self.shield.guards)
                if len(ests) > 1 and np.size(result.h) == len(ests) * k and np.all(np.isfinite(result.h)):
                    self.held.primary = int(np.argmin(result.h)) // k  # rows are hazard-major
                    est = ests[self.held.primary]
                ms = (time.perf_counter() - t0) * 1e3
                min_h, corrected, active = result.min_h, result.corrected, bool(result.active.any())
                if result.status == "invalid_input":
                    raise ValueError("non-finite or misshapen policy target")
                if result.fallback is not None:  # no certified solution: the failure policy acted
                    tel.count("infeasible")
                    tel.event("infeasible", "barrier", f"{result.status}; applied {result.fallback}")
                # Off the clock simulated time stands still: a slow step on a busy machine is no
                # deadline miss there, and must not change what the episode does.
                if self.config.realtime and ms > self.config.barrier_deadline_ms:
                    raise TimeoutError(f"barrier took {ms:.1f} ms > {self.config.barrier_deadline_ms} ms")
                if not np.all(np.isfinite(target)):
                    raise ValueError("non-finite filtered target")
            except FATAL_FAULTS:
                raise
            except Exception as exc:
                tel.event("hold", "barrier", f"{type(exc).__name__}: {exc}")
                held, target = True, self.last_safe
        barrier_ms = (time.perf_counter() - t0) * 1e3
        if held:
            tel.count("holds")
        elif self.shield is not None:
            tel.record_latency("barrier", barrier_ms)
        return target, held, corrected, min_h, active, est, barrier_ms

    def _watch_stall(
        self, step: int, q: np.ndarray, nominal, sent: np.ndarray, est, ests, active: bool
    ) -> None:
        """After a filtered step: a stall (seen, or predicted by the chunk pass) starts the
        recovery's detour; a stall coming asks the planner for a path ahead."""
        rec, tel = self.recovery, self.telemetry
        assert rec is not None
        want = np.asarray(nominal, dtype=float)
        intent = self.schedule.intent(step)  # a chunk pass moved this target: judge by the intent
        if intent is not None and not np.array_equal(intent, want):
            want, active = intent, True
        predicted = rec.ready and self.schedule.blocked(step)
        stalled = rec.observe(q, want, sent, active) or predicted
        ahead = not stalled and rec.wants_plan_ahead
        if not (stalled or ahead):
            return
        goal = rec.goal if rec.goal is not None else self.schedule.chunk_end()
        against = est if len(ests) == 1 else ests  # the planner keeps clear of every hazard
        if stalled:
            radius = float(np.max(est.ellipsoid.semi_axes[:2])) + est.radius
            # the tuck detour swings past the nearest hazard
            rec.start(q, want, est.ellipsoid.center, radius, est.velocity, against, goal)
            tel.count("recoveries")
            why = "the chunk pass predicts a stall" if predicted else "stalled"
            how = "planning a way around" if rec.planning else RECOVERY_TAKEN[rec.taken]
            tel.event("recovery", "barrier", f"{why} at step {step}; {how}")
        elif goal is not None:
            rec.plan_ahead(q, goal, against)
            tel.count("plans_ahead")

    def run(self, steps: int, on_step: Callable[[int, StepOutcome], None] | None = None) -> None:
        """Run `steps` paced steps (or as fast as possible when not realtime)."""
        cfg = self.config
        tel = self.telemetry
        tel.enter_phase("first chunk")
        q0 = self._read_q()
        if not self.schedule.prime(q0, 0, timeout=10.0 if cfg.realtime else OFF_CLOCK_WAIT_S):
            tel.event("fault", "policy", "no first chunk before the episode started; holding")
        self._update_hazard(0, record=False)
        if self.recovery is not None:
            self.recovery.reset()
            self._plans_seen = 0
        if self.estimates is not None and self.shield is not None:
            # z at the best planes before the deadline applies
            self.shield.reset(q0, [e.ellipsoid for e in self.estimates])
        tel.set(deadlines={"period_ms": 1e3 * cfg.period, "barrier_ms": cfg.barrier_deadline_ms})
        if self.shield is not None:
            tel.set(h_rows=self.shield.row_names, shield_margin_m=float(self.shield.config.margin))
        tel.enter_phase("running")
        start = self.clock()
        prev = None
        for k in range(steps):
            if self.stop_requested or (self.end is not None and self.end.is_set()):
                break
            due = start + k * cfg.period
            if cfg.realtime:
                wait = due - self.clock()
                if wait > 0:
                    self.sleep(wait)
            began = self.clock()
            period_ms = math.nan
            if prev is not None:
                period_ms = (began - prev) * 1e3
                self.periods_ms.append(period_ms)
            prev = began
            jitter_ms = (began - due) * 1e3 if cfg.realtime else 0.0
            outcome = self.step(k)
            elapsed = self.clock() - began
            tel.record_latency("step", elapsed * 1e3)
            if cfg.realtime and self.clock() > due + cfg.period:
                tel.count("overruns")
                tel.event(
                    "overrun", "loop", f"step {k} ended {1e3 * (self.clock() - due):.1f} ms after it was due"
                )
            o = outcome
            h = self.last_result.h if self.last_result is not None else None
            tel.step(jitter_ms, o.barrier_ms, o.min_h, o.hazard_center, o.corrected, o.radius, period_ms, h)
            self.steps_done = self.held.steps_done = k + 1
            if on_step is not None:
                on_step(k, outcome)

    def hold(self) -> None:
        """Send the last safe command once more (used on stop and on faults outside a step)."""
        if self.last_safe is not None:
            self.last_safe = self._send(self.last_safe)

    def close(self) -> None:
        self.schedule.close()
        if self.recovery is not None:
            self.recovery.close()
