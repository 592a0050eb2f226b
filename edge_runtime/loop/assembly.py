"""What a control loop is assembled from, the same on the simulated and the real rig.

`EpisodeAssembly` holds what a run builds once and lends every episode (a shield per
configuration, the guard poser, a chunk pass and a planner per shield) and assembles an episode on
any `Rig`: reset perception, the hazard source, the stall recovery, the chunk pass around the
policy, and the `ControlLoop` itself (`run_episode`). Beside it, the loop's configuration from the
device map, the flow tracker, the pan frame the recovery swings about, and the telemetry a
perception fault or a hazard leaving the view writes.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from ..bench.scenes import DT, probe_shield
from ..device_map import DeviceMap
from ..policy.chunk_pass_policy import ChunkPassPolicy
from ..robots import so101, so101_shield
from ..shield import Shield
from ..shield.chunk_pass import ChunkPass
from ..shield.guard_poser import GuardPoser
from ..telemetry import Telemetry
from .episode_config import EpisodeConfig
from .estimate_holder import EstimateHolder
from .hazard_estimate import UncertaintyConfig
from .hazard_set import HazardSet
from .hazard_sources import FlowSource, HazardSource
from .plan_worker import PlanProcess, PlanWorker
from .planner import JointPathPlanner
from .recovery import StallRecovery
from .recovery_config import RecoveryConfig
from .rig import Perception, Rig, no_estimate, reset_perception
from .scheduler import ControlLoop, LoopConfig, StepOutcome

if TYPE_CHECKING:
    from ..perception.flow import FlowTracker
    from ..policy.observation import ImageFeed, Policy
    from ..policy.worker import PolicyWorker
    from ..server.scene_view import SceneView


@dataclass
class EpisodeHooks:
    """What a caller sees of an episode: the loop once it exists (before its first step), and
    every step after it is sent."""

    on_loop: Callable[[ControlLoop], None] | None = None
    on_step: Callable[[int, StepOutcome], None] | None = None


@dataclass
class EpisodeRun:
    """An episode's loop after it ran: `interrupted` by a stop signal (or a forced Ctrl-C,
    `forced`), and the chunk pass's per-chunk records."""

    loop: ControlLoop
    recovery: StallRecovery | None
    interrupted: bool = False
    forced: bool = False
    passes: list[dict] = field(default_factory=list)


class EpisodeAssembly:
    """A run's episodes, assembled the same way on either rig. In real time the planner runs in
    the run's planner process (`plan_process`) where there is one."""

    def __init__(
        self,
        dmap: DeviceMap,
        telemetry: Telemetry,
        realtime: bool,
        worker: PolicyWorker | None = None,
        halt: threading.Event | None = None,
        end: threading.Event | None = None,
        view: SceneView | None = None,
        plan_process: Callable[[Shield], PlanProcess] | None = None,
        shield: Shield | None = None,
    ) -> None:
        self.dmap, self.tel, self.realtime, self.worker = dmap, telemetry, realtime, worker
        self.halt, self.end, self.view, self.plan_process = halt, end, view, plan_process
        self.loop: ControlLoop | None = None  # the episode's loop while it runs (halt reaches it)
        self._shields: dict[tuple, Shield] = {}
        self.chunk_passes: dict[int, ChunkPass] = {}
        self._planners: dict[int, JointPathPlanner] = {}
        self._poser: GuardPoser | None = None
        if shield is not None:  # the run's own shield serves the configuration it was built for
            self._shields[(shield.config.guards, shield.config.hazard_velocity, shield.n_hazards)] = shield

    def shield_for(self, cfg: EpisodeConfig, n_hazards: int = 1) -> Shield | None:
        if cfg.hazard is None:
            return None
        sc = replace(self.dmap.shield, guards=cfg.guards, hazard_velocity=cfg.hazard_velocity)
        key = (sc.guards, sc.hazard_velocity, n_hazards)
        if key not in self._shields:
            self._shields[key] = so101_shield(sc, n_hazards=n_hazards)
        return self._shields[key]

    def guard_poser(self) -> GuardPoser:
        """The device map's guards (the arm as the fit leaves it out, whichever guards a benchmark
        configuration shields), posed off the loop's kinematics: the hazard is fitted before the
        loop runs, and reacquired on a thread of its own in real time."""
        if self._poser is None:
            self._poser = GuardPoser.for_robot(so101(), self.dmap.shield.guards)
        return self._poser

    def chunk_pass_for(self, shield: Shield) -> ChunkPass:
        """One chunk pass per shield configuration (its own kinematics: it runs in the worker)."""
        key = id(shield)
        if key not in self.chunk_passes:
            self.chunk_passes[key] = ChunkPass(shield.config, self.dmap.chunk_pass, shield.robot or so101())
        return self.chunk_passes[key]

    def plan_worker(self, shield: Shield | None) -> PlanWorker:
        """One planner per shield configuration (OMPL and the compiled geometry are built once);
        in real time the run's planner process where there is one."""
        sh = shield or probe_shield()
        if self.realtime and self.plan_process is not None:
            return PlanWorker(None, True, DT, process=self.plan_process(sh))
        key = id(sh)
        if key not in self._planners:
            kin = sh.kin
            self._planners[key] = JointPathPlanner(
                sh.config, self.dmap.planner, kin.lower, kin.upper, self.dmap.recovery.speed
            )
        return PlanWorker(self._planners[key], self.realtime, DT)

    def perceive(self, rig: Rig, cfg: EpisodeConfig, namer, instruction: str) -> Perception:
        """Reset-time perception for a configuration that fits the hazard (`fit`, `flow`)."""
        track = flow_tracker_factory(self.dmap) if cfg.hazard == "flow" else None
        k = self.dmap.detector_options.max_hazards
        return reset_perception(rig, self.guard_poser(), self.tel, namer, instruction, k, track)

    def source(
        self, rig: Rig, cfg: EpisodeConfig, perception: Perception | None
    ) -> HazardSource | HazardSet | None:
        """The episode's hazard workload: one source per hazard (the simulator's truth sources see
        every hazard in the world; perception, those it detected), a `HazardSet` when there are
        several; None for an unshielded configuration or a perception that refused."""
        if cfg.hazard is None or (perception is not None and perception.refused is not None):
            return None
        unc = self.dmap.uncertainty if cfg.uncertainty else UncertaintyConfig(enabled=False)
        sources: list[HazardSource]
        if cfg.hazard == "flow":
            if perception is None:
                raise ValueError("hazard 'flow' needs reset-time perception")
            sources = list(self._flow_sources(rig, perception, unc))
        else:
            if cfg.hazard == "fit" and perception is None:
                raise ValueError("hazard 'fit' needs reset-time perception")
            fits = perception.fits if perception is not None else []
            truth = rig.truth_sources(cfg.hazard, unc.fit_radius if unc.enabled else 0.0, fits)
            if truth is None:
                raise ValueError(f"hazard source {cfg.hazard!r} needs the simulator's ground truth")
            sources = truth
        if len(sources) == 1:
            return sources[0]
        return HazardSet(sources, perception.camera if perception is not None else None)

    def _flow_sources(self, rig: Rig, perception: Perception, unc: UncertaintyConfig) -> list[FlowSource]:
        tel = self.tel

        def on_update(r) -> None:
            if self.loop is not None and self.loop.steps_done > 0:
                tel.record_latency("flow", r.ms)
            if not r.accepted:
                tel.event("flow_hold", "flow", r.reason)

        return [
            FlowSource(
                tracker,
                perception.camera,
                self.dmap.flow_stride,
                unc,
                on_update,
                arm_q=rig.arm_q,
                on_fault=lambda why: perception_fault(tel, why),
                on_left_view=lambda why: hazard_left_view(tel, why),
                reacquire=again,
                reacquire_in_background=rig.realtime,  # the loop keeps its period while it detects
                reacquire_latency_s=1e-3 * self.dmap.detector_options.offline_latency_ms,
            )
            for tracker, again in zip(perception.trackers, perception.reacquire, strict=True)
        ]

    def recovery_for(self, cfg: EpisodeConfig, shield: Shield | None) -> StallRecovery | None:
        if not cfg.recovery:
            return None
        return make_recovery(self.dmap, shield, self.plan_worker(shield) if cfg.planner else None)

    def run_episode(
        self,
        rig: Rig,
        cfg: EpisodeConfig,
        shield: Shield | None,
        policy: Policy,
        source: HazardSource | HazardSet | None,
        steps: int,
        recovery: StallRecovery | None = None,
        hooks: EpisodeHooks | None = None,
        cameras: ImageFeed | None = None,
    ) -> EpisodeRun:
        """Drive `steps` steps of the loop on the rig's arm (fewer if it ends early) and leave the
        arm holding its last safe command, whatever ended the episode. `cameras`: the rig's, for
        a policy that takes images (`rig.image_feed()`)."""
        hooks = hooks or EpisodeHooks()
        lc = loop_config(self.dmap, rig.realtime, source.stride if source is not None else 1, cfg.uncertainty)
        passes: list[dict] = []
        held = EstimateHolder(lc.period, lc.extrapolate)  # the chunk pass reads it from the worker
        if cfg.chunk_pass and shield is not None:
            policy = ChunkPassPolicy(
                policy,
                self.chunk_pass_for(shield),
                held,
                self.tel,
                passes,
                recovery_progress(recovery),
                lc.prefetch,
            )
        if self.view is not None:
            self.view.bind_episode(source, shield)
        loop = ControlLoop(
            rig.arm,
            shield,
            policy,
            source if source is not None else no_estimate,
            self.tel,
            lc,
            worker=self.worker,
            recovery=recovery,
            halt=self.halt,
            view=self.view,
            end=self.end,
            holder=held,
            cameras=cameras,
        )
        self.loop = loop
        rig.bind_loop(loop)
        if hooks.on_loop is not None:
            hooks.on_loop(loop)
        forced = False
        try:
            loop.run(steps, hooks.on_step)
        except KeyboardInterrupt:  # a second Ctrl-C forces its way in
            forced = True
        finally:
            try:
                loop.hold()
            except rig.hold_faults:
                pass  # the arm's own fault reaction holds it; the loop has recorded the fault
            loop.close()
            if isinstance(source, FlowSource | HazardSet):
                source.close()  # a detection still running on its thread holds the world: wait for it
            rig.bind_loop(None)
        interrupted = forced or (self.end is not None and self.end.is_set())
        return EpisodeRun(loop, recovery, interrupted, forced, passes)


def loop_config(dmap: DeviceMap, realtime: bool, hazard_stride: int, uncertainty: bool) -> LoopConfig:
    """The loop's configuration from the device map: the same for simulated and real episodes."""
    flow = dmap.flow_options
    return LoopConfig(
        period=dmap.period,
        realtime=realtime,
        hazard_stride=hazard_stride,
        extrapolate=uncertainty and dmap.uncertainty.extrapolate,
        prefetch=dmap.policy_options.prefetch(),
        hazard_min_stride=min(flow.min_stride, hazard_stride),
        hazard_travel=1e-3 * flow.travel_mm,
    )


def flow_tracker(dmap: DeviceMap) -> FlowTracker:
    """The tracker, its displacement gate at the fastest hazard the uncertainty model assumes."""
    from ..perception.flow import FlowConfig, FlowTracker

    base = FlowConfig()
    unc = dmap.uncertainty
    return FlowTracker(
        replace(base, max_speed=max(base.max_speed, 1.2 * unc.max_speed)) if unc.enabled else base
    )


def flow_tracker_factory(dmap: DeviceMap) -> Callable[[], FlowTracker]:
    return lambda: flow_tracker(dmap)


def recovery_progress(recovery: StallRecovery | None) -> float | None:
    """The progress share below which a chunk counts as stalled, where a recovery can act on it."""
    return None if recovery is None else recovery.config.progress_min


def make_recovery(dmap: DeviceMap, shield: Shield | None, planner: PlanWorker | None = None) -> StallRecovery:
    rc = dmap.recovery if dmap.recovery.enabled else RecoveryConfig(enabled=True)
    kin = (shield or probe_shield()).kin
    return StallRecovery(
        replace(rc, enabled=True),
        kin.n,
        dmap.period,
        *pan_frame(shield),
        limits=(kin.lower, kin.upper),
        planner=planner,
    )


def perception_fault(tel: Telemetry, why: str) -> None:
    """A frame the tracker cannot trust: counted, shown in /status, and the estimate goes stale."""
    tel.count("perception_faults")
    tel.event("perception_fault", "flow", f"{why}; the estimate is held and its radius grows")


def hazard_left_view(tel: Telemetry, why: str) -> None:
    """The hazard went out through the image border: counted, shown in /status and the events."""
    tel.count("hazard_left_view")
    tel.event("hazard_left_view", "flow", why)


def pan_frame(shield: Shield | None) -> tuple[tuple[float, float], float, float]:
    """From the model: where the pan axis stands (the shoulder body's origin), and how the arm's
    world bearing about it follows the pan joint (bearing = offset + sign * pan)."""
    kin = (shield or probe_shield()).kin
    kin.update(np.zeros(kin.n))
    origin = kin.data.xpos[kin.body_id("shoulder")][:2].copy()

    def bearing(pan: float) -> float:
        q = np.zeros(kin.n)
        q[0] = pan
        kin.update(q)
        rel = kin.end_effector()[0][:2] - origin
        return float(np.arctan2(rel[1], rel[0]))

    b0 = bearing(0.0)
    sign = float(np.sign(np.remainder(bearing(0.1) - b0 + np.pi, 2 * np.pi) - np.pi))
    return (float(origin[0]), float(origin[1])), sign, b0
