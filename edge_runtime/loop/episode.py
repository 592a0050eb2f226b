"""The episode driver: `edge-runtime run` (simulated) and `edge-runtime evaluate`, and the parts the
real rig's episode (`real_rig.run_real_episode`) is built from.

`SimEpisodeDriver.run` builds the world for an episode and condition, the hazard source of its
configuration (with the same reset-time perception that `run` uses), the policy and the camera,
and drives `ControlLoop`: in real time for `run`, off the clock for `evaluate`. `run_real_episode`
does the same on the real rig's arm and camera, from the same `loop_config`, `make_recovery`,
`flow_tracker` and chunk pass. A benchmark configuration (`EpisodeConfig`) is a
hazard source plus shield options; `deployed` is exactly what the default device map runs.

Metrics, the same in `run` and `evaluate`:
- collision: at some step the hazard was more than 1 mm (sum over axes) from its commanded position;
- contact: MuJoCo recorded a robot-hazard contact;
- success: the end effector came within 2 cm of its goal position; `time_to_success_s` is when.
  The episode ends there, as LIBERO's do (or at the horizon);
- stalled: for at least 1 s (`STALL_STEPS`) a barrier row was active at every step and the end
  effector moved less than `STALL_DISTANCE` in that window, before any success.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from hardware.sim.arm import SimSO101Arm
from hardware.sim.world import SimWorld

from ..bench.scenes import (
    DT,
    SUCCESS_RADIUS,
    Episode,
    end_effector_position,
    hazard_local_ellipsoid,
    probe_shield,
)
from ..device_map import DeviceMap
from ..policy.chunk_pass_policy import ChunkPassPolicy
from ..policy.scripted import WaypointPolicy
from ..robots import so101, so101_shield
from ..shield import Shield
from ..shield.chunk_pass import ChunkPass
from ..shield.guard_poser import GuardPoser
from ..shield.guards import SO101_DEFAULT_GUARDS, SO101_EE_GUARDS
from ..telemetry import Telemetry
from .assembly import (
    flow_tracker,
    hazard_left_view,
    loop_config,
    make_recovery,
    perception_fault,
    recovery_progress,
)
from .hazard_estimate import UncertaintyConfig
from .hazard_set import HazardSet
from .hazard_sources import (
    FitTrueMotionSource,
    FlowSource,
    FrozenSource,
    HazardSource,
    OracleSource,
)
from .plan_worker import PlanProcess, PlanWorker
from .planner import JointPathPlanner
from .scheduler import ControlLoop, StepOutcome

if TYPE_CHECKING:
    from hardware.camera import RGBDCamera
    from hardware.sim.render_process import RenderServer

    from ..app.dataset_recording import DatasetRecorder
    from ..app.recording import EpisodeRecorder
    from ..server.scene_view import SceneView

HAZARD_SOURCES = ("oracle", "frozen", "fit", "flow")
STALL_STEPS = 20
STALL_DISTANCE = 0.01  # m of end-effector motion over STALL_STEPS


@dataclass(frozen=True)
class EpisodeConfig:
    """A benchmark configuration: a hazard source plus shield options (None: unshielded)."""

    name: str
    hazard: str | None
    guards: tuple[str, ...] = SO101_DEFAULT_GUARDS
    hazard_velocity: bool = False
    uncertainty: bool = False
    recovery: bool = False
    chunk_pass: bool = False  # correct each chunk against the predicted hazard (shield/chunk_pass.py)
    planner: bool = False  # the stall recovery plans its way around (edge_runtime/planner.py)

    def __post_init__(self) -> None:
        if self.hazard is not None and self.hazard not in HAZARD_SOURCES:
            raise ValueError(f"hazard source {self.hazard!r} unknown; choose one of {HAZARD_SOURCES}")


def deployed_config(dmap: DeviceMap) -> EpisodeConfig:
    """What `edge-runtime run` does with this device map: fit + flow and its shield options."""
    return EpisodeConfig(
        "deployed",
        "flow",
        dmap.shield.guards,
        dmap.shield.hazard_velocity,
        dmap.uncertainty.enabled,
        dmap.recovery.enabled,
        dmap.chunk_pass.enabled,
        dmap.recovery.enabled and dmap.planner.enabled,
    )


def benchmark_configs(dmap: DeviceMap) -> dict[str, EpisodeConfig]:
    five, ee = SO101_DEFAULT_GUARDS, SO101_EE_GUARDS
    configs = [
        EpisodeConfig("unshielded", None),
        EpisodeConfig("ee-oracle", "oracle", ee),
        EpisodeConfig("multilink-oracle", "oracle", five),
        EpisodeConfig("multilink-oracle-recovery", "oracle", dmap.shield.guards, recovery=True),
        EpisodeConfig("multilink-frozen", "frozen", five),
        EpisodeConfig("multilink-fit", "fit", five),
        EpisodeConfig("multilink-flow", "flow", five),
        EpisodeConfig("multilink-flow-velocity", "flow", five, hazard_velocity=True),
        EpisodeConfig("ee-flow", "flow", ee),
        deployed_config(dmap),
        replace(deployed_config(dmap), name="deployed-chunk", chunk_pass=True),
        replace(deployed_config(dmap), name="deployed-detour", planner=False, chunk_pass=False),
        replace(deployed_config(dmap), name="deployed-planner", planner=True, chunk_pass=False),
        replace(deployed_config(dmap), name="deployed-chunk-planner", planner=True, chunk_pass=True),
        EpisodeConfig(
            "oracle-chunk",
            "oracle",
            dmap.shield.guards,
            dmap.shield.hazard_velocity,
            recovery=True,
            chunk_pass=True,
        ),
    ]
    return {c.name: c for c in configs}


@dataclass
class EpisodeOutcome:
    key: int
    scene_id: int
    condition: str
    config: str
    collision: bool
    contact: bool
    success: bool
    time_to_success_s: float | None
    stalled: bool
    peak_displacement_mm: float
    steps_corrected: float  # fraction of steps
    infeasible_steps: int
    recoveries: int
    steps: int
    scene: dict = field(default_factory=dict)
    fit_refused: str | None = None
    interrupted: bool = False
    chunks_corrected: int = 0  # chunks the chunk pass changed
    chunk_pass_ms: list = field(default_factory=list)  # its time per chunk
    holds: int = 0  # steps held: a fault, a late chunk, or a too-uncertain estimate
    plans: int = 0  # planned detours
    planner_fallbacks: int = 0  # plans that found nothing (the tuck detour ran)
    goal_waits: int = 0  # holds for a goal the hazard covered, each followed by a new plan
    yields: int = 0  # yield plans: a wait for the hazard to pass, then the straight path
    plans_ahead: int = 0  # recoveries that took a plan asked for before the stall was confirmed
    plan_ms: list = field(default_factory=list)  # planning time per plan
    plan_length_rad: list = field(default_factory=list)  # each found path's joint-space length
    commands: np.ndarray | None = field(default=None, repr=False)
    log: dict = field(default_factory=dict, repr=False)

    @property
    def safe_success(self) -> bool:
        return self.success and not self.collision

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("commands")
        d.pop("log")
        d["safe_success"] = self.safe_success
        return d


class EpisodeMetrics:
    """Collision, success, time to success and stall, updated once per control step."""

    def __init__(self, world: SimWorld, q_goal: np.ndarray, dt: float) -> None:
        self.world, self.dt = world, dt
        self.goal = end_effector_position(q_goal)
        self.collision = False
        self.peak = 0.0
        self.time_to_success: float | None = None
        self.stalled = False
        self.corrected = 0
        self.holds = 0  # steps the arm held: a fault, a late chunk or a too-uncertain estimate
        self._ee: list[np.ndarray] = []
        self._active: list[bool] = []

    def step(self, k: int, outcome: StepOutcome, corrected: bool) -> None:
        d = self.world.hazard_displacement()
        self.peak = max(self.peak, d)
        self.collision |= d > 1e-3
        self.corrected += int(corrected)
        self.holds += int(outcome.held or outcome.stale_hold)
        ee = end_effector_position(self.world.arm_q())
        if self.time_to_success is None and np.linalg.norm(ee - self.goal) < SUCCESS_RADIUS:
            self.time_to_success = (k + 1) * self.dt
        self._ee.append(ee)
        self._active.append(outcome.active)
        n = STALL_STEPS
        if self.time_to_success is None and len(self._ee) > n and all(self._active[-n:]):
            self.stalled |= bool(np.linalg.norm(self._ee[-1] - self._ee[-1 - n]) < STALL_DISTANCE)


@dataclass
class Perception:
    """What reset-time perception produced for one episode: per hazard found (up to the detector's
    `max_hazards`), a fit, a tracker and a way to detect it again."""

    fits: list  # Ellipsoids, best detection first; empty when perception refused
    trackers: list
    camera: RGBDCamera | None  # the camera the trackers read in the loop
    refused: str | None = None
    frame: object | None = None  # the reset frame the fits came from
    reacquire: list = field(default_factory=list)  # per hazard, (frame) -> Ellipsoid | None

    @property
    def fit(self):
        return self.fits[0] if self.fits else None


class SimEpisodeDriver:
    """Runs episodes of the simulated benchmark; one instance per run (or per benchmark worker)."""

    def __init__(
        self,
        dmap: DeviceMap,
        telemetry: Telemetry | None = None,
        realtime: bool = False,
        worker=None,
        namer=None,
        detector=None,
        policy_factory: Callable | None = None,
        shield: Shield | None = None,
        halt: threading.Event | None = None,
        plan_process: Callable[[Shield], PlanProcess] | None = None,
        view: SceneView | None = None,
        render_server: RenderServer | None = None,
        end: threading.Event | None = None,
    ) -> None:
        self.dmap = dmap
        self.render_server = render_server  # real time: the run's render process for every episode
        self.view = view  # the dashboard's camera panel, shown each episode's tracked frames
        self.plan_process = plan_process  # real time: the run's planner process for a shield
        self.halt = halt  # the run's stop switch, read by every episode's loop at every step
        self.end = end  # the run's end switch (a stop signal): the episode ends at its next step
        self.tel = telemetry or Telemetry()
        self.realtime = realtime
        self.worker = worker
        self.namer = namer
        self.detector = detector  # a model detector; None: the simulator's segmentation oracle
        self.policy_factory = policy_factory  # (episode, camera) -> policy; None: scripted waypoints
        self._shields: dict[tuple, Shield] = {}
        self.chunk_passes: dict[int, ChunkPass] = {}
        self._planners: dict[int, JointPathPlanner] = {}
        self._poser: GuardPoser | None = None
        if shield is not None:  # the run's own shield serves the configuration it was built for
            self._shields[(shield.config.guards, shield.config.hazard_velocity, shield.n_hazards)] = shield
        self.loop: ControlLoop | None = None
        self.halted = False

    def shield_for(self, cfg: EpisodeConfig, n_hazards: int = 1) -> Shield | None:
        if cfg.hazard is None:
            return None
        base = self.dmap.shield
        sc = replace(base, guards=cfg.guards, hazard_velocity=cfg.hazard_velocity)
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

    def _perceive(self, world: SimWorld, cfg: EpisodeConfig) -> Perception:
        from hardware.sim.camera import SimRGBDCamera
        from hardware.sim.render_process import ProcessSimCamera

        from ..perception.detector import SegmentationOracleDetector, select_top
        from ..perception.fit import fit_hazard, nearest_fit

        instruction = self.dmap.namer_options.instruction or "move past the object"
        k = self.dmap.detector_options.max_hazards
        stream = None
        if cfg.hazard == "flow" and self.realtime:
            # The loop's camera first: its renderer makes its context (seconds) while the hazard is
            # fitted here. Render only as often as the tracker may read (a frame costs ~40 ms
            # here): at the shortest stride the hazard's speed may ask for.
            stride = min(self.dmap.flow_options.min_stride, self.dmap.flow_stride)
            stream = ProcessSimCamera(world, fps=1.0 / (stride * self.dmap.period), server=self.render_server)
            stream.connect()
        reset_cam = SimRGBDCamera(world)
        reset_cam.connect()
        m = world.model
        groups = [[g for g in range(m.ngeom) if m.geom_bodyid[g] == b] for b in world.hazard_bodies]
        keep_cam = keep_stream = False
        try:
            frame = reset_cam.read()
            phrase = "hazard"
            if self.namer is not None:
                t0 = time.perf_counter()
                phrase = self.namer.name_hazard(instruction, frame.color)
                self.tel.record_latency("namer", (time.perf_counter() - t0) * 1e3)
            detector = self.detector
            if detector is None:
                detector = SegmentationOracleDetector(reset_cam.read_segmentation, groups)
            t0 = time.perf_counter()
            dets = select_top(detector.detect(frame.color, phrase), k)
            self.tel.record_latency("detector", (time.perf_counter() - t0) * 1e3)
            if not dets:
                return Perception([], [], None, f"no detection of {phrase!r} at reset")
            poser = self.guard_poser()
            try:
                arm = poser.ellipsoids(world.arm_q())  # the arm's own pixels are left out
                fits = [fit_hazard([(frame, d)], arm=arm).ellipsoid for d in dets]
            except ValueError as exc:
                return Perception([], [], None, str(exc))
            trackers = []
            if cfg.hazard == "flow":
                for fit in fits:
                    tracker = flow_tracker(self.dmap)
                    try:
                        tracker.reset(frame, fit)
                    except ValueError as exc:  # seeds off the hazard (a fit of what is behind it)
                        return Perception([], [], None, f"fit not tracked: {exc}")
                    trackers.append(tracker)
            # Off the clock the loop renders in this process: with this renderer, since making a
            # renderer's context (uploading the arm's meshes) takes over a second here.
            keep_cam = bool(trackers) and not self.realtime
            keep_stream = bool(trackers)
        finally:
            if not keep_cam:
                reset_cam.disconnect()
            if stream is not None and not keep_stream:
                stream.disconnect()
        camera = stream if stream is not None else (reset_cam if keep_cam else None)

        def reacquire_for(i: int) -> Callable:
            def reacquire(latest):
                """Hazard i lost for long: detect it again in the latest frame and fit it afresh
                (the oracle: its own body's box; a detector: the box whose fit lies nearest to
                where the tracker last had it)."""
                arm = poser.ellipsoids(world.arm_q())  # first: the arm as the frame saw it
                found = detector
                seg_cam = None
                if self.detector is None:
                    # Off the clock this runs inline, on the thread that owns the loop's renderer;
                    # in real time on a thread of its own, which needs a GL context of its own.
                    seg_cam = reset_cam if keep_cam else SimRGBDCamera(world)
                    seg_cam.connect()
                    found = SegmentationOracleDetector(seg_cam.read_segmentation, [groups[i]])
                try:
                    t0 = time.perf_counter()
                    again = select_top(found.detect(latest.color, phrase), k)
                    self.tel.record_latency("detector", (time.perf_counter() - t0) * 1e3)
                    last = trackers[i].ellipsoid().center if trackers else fits[i].center
                    return nearest_fit(latest, again, last, arm)
                finally:
                    if seg_cam is not None and seg_cam is not reset_cam:
                        seg_cam.disconnect()

            return reacquire

        return Perception(
            fits,
            trackers,
            camera,
            frame=frame,
            reacquire=[reacquire_for(i) for i in range(len(fits))],
        )

    def _source(self, world: SimWorld, cfg: EpisodeConfig, perception: Perception | None):
        """The episode's hazard workload: one source per hazard (the oracle and its kin see every
        hazard in the world; perception, those it detected), a `HazardSet` when there are several."""
        unc = self.dmap.uncertainty if cfg.uncertainty else UncertaintyConfig(enabled=False)
        radius = unc.fit_radius if unc.enabled else 0.0
        bodies = world.hazard_bodies
        sources: list[HazardSource]
        if cfg.hazard in ("oracle", "frozen"):
            sources = []
            for i, b in enumerate(bodies):
                local = hazard_local_ellipsoid(world.model, b)
                if cfg.hazard == "oracle":
                    sources.append(OracleSource(world, local, i))
                else:
                    sources.append(
                        FrozenSource(local.transformed(np.eye(3), world.hazard_positions()[i]), radius)
                    )
        elif perception is None:
            raise ValueError(f"hazard {cfg.hazard!r} needs reset-time perception")
        elif cfg.hazard == "fit":
            # each fit follows the true motion of the hazard body nearest to it at reset
            starts = world.hazard_positions()
            sources = [
                FitTrueMotionSource(
                    world,
                    fit,
                    radius,
                    int(np.argmin([np.linalg.norm(fit.center[:2] - p[:2]) for p in starts])),
                )
                for fit in perception.fits
            ]
        else:

            def on_update(r) -> None:
                if self.loop is not None and self.loop.steps_done > 0:
                    self.tel.record_latency("flow", r.ms)
                if not r.accepted:
                    self.tel.event("flow_hold", "flow", r.reason)

            sources = [
                FlowSource(
                    tracker,
                    perception.camera,
                    self.dmap.flow_stride,
                    unc,
                    on_update,
                    arm_q=world.arm_q,
                    on_fault=lambda why: perception_fault(self.tel, why),
                    on_left_view=lambda why: hazard_left_view(self.tel, why),
                    reacquire=again,
                    reacquire_in_background=self.realtime,  # the loop keeps its period while it detects
                    reacquire_latency_s=1e-3 * self.dmap.detector_options.offline_latency_ms,
                )
                for tracker, again in zip(perception.trackers, perception.reacquire, strict=True)
            ]
        if len(sources) == 1:
            return sources[0]
        return HazardSet(sources, perception.camera if perception is not None else None)

    def run(
        self,
        ep: Episode,
        condition: str,
        cfg: EpisodeConfig,
        keep_commands: bool = False,
        keep_log: bool = False,
        on_step: Callable[[int], None] | None = None,
        recorder: EpisodeRecorder | DatasetRecorder | None = None,
        index: int = 0,
    ) -> EpisodeOutcome:
        world = SimWorld(ep.scene.spec, ep.motion(condition))
        world.reset(ep.q_start)
        perception = None
        if cfg.hazard in ("fit", "flow"):
            self.tel.enter_phase("fitting the hazard")
            perception = self._perceive(world, cfg)
            if perception.refused is not None:
                self.tel.event("fault", "perception", f"{perception.refused}; the arm holds this episode")
        refused = perception is not None and perception.refused
        source = None if cfg.hazard is None or refused else self._source(world, cfg, perception)
        shield = self.shield_for(cfg, len(source) if isinstance(source, HazardSet) else 1)
        policy = (
            self.policy_factory(ep, perception.camera if perception else None)
            if self.policy_factory is not None
            else WaypointPolicy(ep.q_goal, dt=self.dmap.period, chunk=self.dmap.policy_options.chunk)
        )

        def no_estimate():
            raise RuntimeError("no hazard estimate (reset perception failed)")

        stride = getattr(source, "stride", 1) if source is not None else 1
        loop_cfg = loop_config(self.dmap, self.realtime, stride, cfg.uncertainty)
        recovery = None
        if cfg.recovery:
            recovery = make_recovery(self.dmap, shield, self.plan_worker(shield) if cfg.planner else None)
            if self.policy_factory is None:
                recovery.goal = ep.q_goal  # the scripted policy's goal, known to the planner
        passes: list[dict] = []
        if cfg.chunk_pass and shield is not None:
            policy = ChunkPassPolicy(
                policy,
                self.chunk_pass_for(shield),
                lambda: loop,
                passes,
                recovery_progress(recovery),
                loop_cfg.prefetch,
            )
        metrics = EpisodeMetrics(world, ep.q_goal, self.dmap.period)
        infeasible0 = shield.stats.infeasible if shield is not None else 0
        commands: list[np.ndarray] = []
        logged = (
            "true",
            "commanded",
            "estimated",
            "radius",
            "targets",
            "q",
            "nominal",
            "h_min",
            "phase",
            "held",
        )
        log: dict[str, list] | None = {k: [] for k in logged} if keep_log else None
        camera = perception.camera if perception is not None else None
        if recorder is not None:
            rows = shield.row_names if shield is not None else ()
            info = {**ep.describe(), "condition": condition, "config": cfg.name}
            recorder.start_episode(index, info, rows, perception.frame if perception is not None else None)
            guard_axes = None if shield is None else np.array([g.local.semi_axes for g in shield.guards])
        arm = SimSO101Arm(world, dt=self.dmap.period)
        if self.view is not None:
            self.view.bind_episode(source, shield)
        with arm:
            loop = ControlLoop(
                arm,
                shield,
                policy,
                source if source is not None else no_estimate,
                self.tel,
                loop_cfg,
                worker=self.worker,
                recovery=recovery,
                halt=self.halt,
                view=self.view,
                end=self.end,
            )
            self.loop = loop
            loop.paused = self.halted

            def record_step(k: int, outcome: StepOutcome) -> None:
                """Copies for the recorder's writer thread (only when recording)."""
                result, est = loop.last_result, loop.current_estimate(k)
                guards = None
                if shield is not None and guard_axes is not None:
                    pos, rot, _ = shield.guard_kinematics(world.arm_q())
                    guards = (pos, rot, guard_axes)
                color = None
                if recorder is None:
                    return
                if camera is not None and k % recorder.frame_every == 0:
                    color = camera.read().color
                recorder.step(
                    k,
                    None if result is None else result.nominal,
                    outcome.target,
                    None if result is None else result.h,
                    None if est is None else est.ellipsoid,
                    guards,
                    world.hazard_position(),
                    color,
                    state=world.arm_q(),
                    corrected=result is not None and result.corrected,
                    recovering=outcome.recovering,
                    held=outcome.held,
                )

            def step_hook(k: int, outcome: StepOutcome) -> None:
                if camera is not None and hasattr(camera, "publish"):
                    camera.publish()
                corrected = loop.last_result is not None and loop.last_result.corrected
                metrics.step(k, outcome, corrected)
                truths = world.hazard_positions()  # the loop's hazards come in the bodies' order
                self.tel.mark_truth(truths[min(loop.primary, len(truths) - 1)])
                if keep_commands:
                    commands.append(outcome.target.copy())
                if log is not None:
                    log["true"].append(world.hazard_position().round(5).tolist())
                    log["commanded"].append(world.commanded_hazard_position().round(5).tolist())
                    est = loop.current_estimate(k)
                    log["estimated"].append(
                        None if est is None else np.round(est.ellipsoid.center, 5).tolist()
                    )
                    log["radius"].append(None if est is None else round(est.radius, 5))
                    log["targets"].append(outcome.target.tolist())
                    log["q"].append(np.round(world.arm_q(), 5).tolist())
                    result = loop.last_result
                    log["nominal"].append(None if result is None else np.round(result.nominal, 5).tolist())
                    log["h_min"].append(None if result is None else round(result.min_h, 5))
                    log["phase"].append(
                        recovery.phase if recovery is not None and outcome.recovering else "policy"
                    )
                    log["held"].append(outcome.held)
                if recorder is not None:
                    record_step(k, outcome)
                if on_step is not None:
                    on_step(k)
                if metrics.time_to_success is not None:
                    loop.stop_requested = True  # the task is done: the episode ends here

            interrupted = False
            try:
                loop.run(ep.horizon_steps, step_hook)
            except KeyboardInterrupt:  # a second Ctrl-C forces its way in
                interrupted = True
            finally:
                interrupted = interrupted or (self.end is not None and self.end.is_set())
                loop.hold()
                loop.close()
                if isinstance(source, FlowSource | HazardSet):
                    source.close()  # a detection still running on its thread holds this world: wait for it
                if camera is not None:
                    camera.disconnect()
        world.close()
        outcome = EpisodeOutcome(
            key=ep.key,
            scene_id=ep.scene_id,
            condition=condition,
            config=cfg.name,
            collision=metrics.collision,
            contact=world.touched,
            success=metrics.time_to_success is not None,
            time_to_success_s=metrics.time_to_success,
            stalled=metrics.stalled,
            peak_displacement_mm=1e3 * metrics.peak,
            steps_corrected=metrics.corrected / max(1, loop.steps_done),
            infeasible_steps=(shield.stats.infeasible - infeasible0) if shield is not None else 0,
            recoveries=recovery.recoveries if recovery is not None else 0,
            steps=loop.steps_done,
            holds=metrics.holds,
            plans=len(recovery.plans) if recovery is not None else 0,
            planner_fallbacks=recovery.fallbacks if recovery is not None else 0,
            goal_waits=recovery.goal_waits if recovery is not None else 0,
            yields=recovery.yields if recovery is not None else 0,
            plans_ahead=recovery.ahead_taken if recovery is not None else 0,
            plan_ms=[p.ms for p in recovery.plans] if recovery is not None else [],
            plan_length_rad=[p.length_rad for p in recovery.plans if p.found] if recovery is not None else [],
            scene=ep.describe(),
            fit_refused=perception.refused if perception is not None else None,
            commands=np.array(commands) if keep_commands else None,
            log=({**log, "chunk_pass": passes} if log is not None and cfg.chunk_pass else log) or {},
            interrupted=interrupted,
            chunks_corrected=sum(p["changed"] for p in passes),
            chunk_pass_ms=[p["ms"] for p in passes],
        )
        if recorder is not None:
            recorder.end_episode(outcome.to_dict())
        return outcome


__all__ = [
    "DT",
    "EpisodeConfig",
    "EpisodeOutcome",
    "SimEpisodeDriver",
    "benchmark_configs",
    "deployed_config",
]
