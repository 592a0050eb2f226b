"""The simulated episode: `edge-runtime run` (simulated) and `edge-runtime evaluate`.

`SimEpisodeDriver.run` builds the world for an episode and condition on a `SimRig`, perceives and
builds the hazard source of its configuration, the policy and the loop through the same
`EpisodeAssembly` the real rig's episode uses (`app.real_rig.run_real_episode`), and drives it: in
real time for `run`, off the clock for `evaluate`. A configuration (`EpisodeConfig`) is a hazard
source plus shield options; `deployed` is exactly what the default device map runs.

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
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from hardware.sim.world import SimWorld

from ..bench.scenes import DT, SUCCESS_RADIUS, Episode, end_effector_position
from ..device_map import DeviceMap
from ..policy.scripted import WaypointPolicy
from ..shield import Shield
from ..telemetry import Telemetry
from .assembly import EpisodeAssembly, EpisodeHooks, EpisodeRun
from .episode_config import HAZARD_SOURCES, EpisodeConfig, deployed_config
from .hazard_set import HazardSet
from .plan_worker import PlanProcess
from .rig import Perception
from .scheduler import ControlLoop, StepOutcome
from .sim_rig import SimRig

if TYPE_CHECKING:
    from hardware.sim.render_process import RenderServer

    from ..app.dataset_recording import DatasetRecorder
    from ..app.recording import EpisodeRecorder
    from ..server.scene_view import SceneView

STALL_STEPS = 20
STALL_DISTANCE = 0.01  # m of end-effector motion over STALL_STEPS
LOGGED = ("true", "commanded", "estimated", "radius", "targets", "q", "nominal", "h_min", "phase", "held")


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


class EpisodeLog:
    """What an episode keeps of each step beyond its metrics, where asked: the targets sent
    (`keep_commands`), the per-step log of `run --log-dir` and `evaluate --log-dir`
    (`keep_log`), and the recorder's stream (rerun or a lerobot dataset)."""

    def __init__(
        self,
        world: SimWorld,
        shield: Shield | None,
        keep_commands: bool,
        keep_log: bool,
        recorder: EpisodeRecorder | DatasetRecorder | None,
    ) -> None:
        self.world, self.shield, self.recorder = world, shield, recorder
        self.commands: list[np.ndarray] | None = [] if keep_commands else None
        self.log: dict[str, list] | None = {k: [] for k in LOGGED} if keep_log else None
        self.guard_axes = None if shield is None else np.array([g.local.semi_axes for g in shield.guards])

    def step(self, k: int, outcome: StepOutcome, loop: ControlLoop, camera, phase: str) -> None:
        if self.commands is not None:
            self.commands.append(outcome.target.copy())
        if self.log is not None:
            self._log(k, outcome, loop, phase)
        if self.recorder is not None:
            self._record(k, outcome, loop, camera)

    def _log(self, k: int, outcome: StepOutcome, loop: ControlLoop, phase: str) -> None:
        log, world = self.log, self.world
        assert log is not None
        log["true"].append(world.hazard_position().round(5).tolist())
        log["commanded"].append(world.commanded_hazard_position().round(5).tolist())
        est = loop.current_estimate(k)
        log["estimated"].append(None if est is None else np.round(est.ellipsoid.center, 5).tolist())
        log["radius"].append(None if est is None else round(est.radius, 5))
        log["targets"].append(outcome.target.tolist())
        log["q"].append(np.round(world.arm_q(), 5).tolist())
        result = loop.last_result
        log["nominal"].append(None if result is None else np.round(result.nominal, 5).tolist())
        log["h_min"].append(None if result is None else round(result.min_h, 5))
        log["phase"].append(phase)
        log["held"].append(outcome.held)

    def _record(self, k: int, outcome: StepOutcome, loop: ControlLoop, camera) -> None:
        """Copies for the recorder's writer thread."""
        recorder, world, shield = self.recorder, self.world, self.shield
        assert recorder is not None
        result, est = loop.last_result, loop.current_estimate(k)
        guards = None
        if shield is not None and self.guard_axes is not None:
            pos, rot, _ = shield.guard_kinematics(world.arm_q())
            guards = (pos, rot, self.guard_axes)
        color = None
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


class SimEpisodeDriver(EpisodeAssembly):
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
        policy_takes_goal: bool = False,
    ) -> None:
        """`policy_takes_goal`: the learned policy is given each episode's goal (a goal-conditioned
        checkpoint), so the stall recovery's planner may head for it too, as it does for the
        scripted policy's; otherwise it plans to where the policy's chunk was heading."""
        super().__init__(
            dmap, telemetry or Telemetry(), realtime, worker, halt, end, view, plan_process, shield
        )
        self.render_server = render_server  # real time: the run's render process for every episode
        self.namer = namer
        self.detector = detector  # a model detector; None: the simulator's segmentation oracle
        self.policy_factory = policy_factory  # (episode) -> policy; None: scripted waypoints
        self.policy_takes_goal = policy_factory is None or policy_takes_goal
        self.halted = False

    def rig(self, world: SimWorld) -> SimRig:
        """The episode's rig. Its tracker's camera renders only as often as the tracker may read
        (a frame costs ~40 ms here): at the shortest stride the hazard's speed may ask for."""
        stride = min(self.dmap.flow_options.min_stride, self.dmap.flow_stride)
        fps = 1.0 / (stride * self.dmap.period)
        return SimRig(world, self.dmap.period, self.realtime, self.detector, fps, self.render_server)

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
        linger_steps: int = 0,
    ) -> EpisodeOutcome:
        """One episode; it ends at success, or `linger_steps` later (a demonstration that shows a
        policy staying at its goal), or at the horizon."""
        world = SimWorld(ep.scene.spec, ep.motion(condition))
        world.reset(ep.q_start)
        rig = self.rig(world)
        try:
            perception = None
            if cfg.hazard in ("fit", "flow"):
                self.tel.enter_phase("fitting the hazard")
                instruction = self.dmap.namer_options.instruction or "move past the object"
                perception = self.perceive(rig, cfg, self.namer, instruction)
                if perception.refused is not None:
                    self.tel.event("fault", "perception", f"{perception.refused}; the arm holds this episode")
            source = self.source(rig, cfg, perception)
            shield = self.shield_for(cfg, len(source) if isinstance(source, HazardSet) else 1)
            policy = (
                self.policy_factory(ep)
                if self.policy_factory is not None
                else WaypointPolicy(ep.q_goal, dt=self.dmap.period, chunk=self.dmap.policy_options.chunk)
            )
            recovery = self.recovery_for(cfg, shield)
            if recovery is not None and self.policy_takes_goal:
                recovery.goal = ep.q_goal  # the goal the policy is given, known to the planner
            metrics = EpisodeMetrics(world, ep.q_goal, self.dmap.period)
            infeasible0 = shield.stats.infeasible if shield is not None else 0
            log = EpisodeLog(world, shield, keep_commands, keep_log, recorder)
            if recorder is not None:
                rows = shield.row_names if shield is not None else ()
                info = {**ep.describe(), "condition": condition, "config": cfg.name}
                info["q_goal"] = ep.q_goal.tolist()  # radians: a goal-conditioned dataset's input
                recorder.start_episode(
                    index, info, rows, perception.frame if perception is not None else None
                )

            def on_loop(loop: ControlLoop) -> None:
                loop.paused = self.halted

            def step_hook(k: int, outcome: StepOutcome) -> None:
                loop, camera = self.loop, rig.loop_camera
                assert loop is not None
                rig.publish_frame()
                metrics.step(k, outcome, loop.last_result is not None and loop.last_result.corrected)
                truths = world.hazard_positions()  # the loop's hazards come in the bodies' order
                self.tel.mark_truth(truths[min(loop.primary, len(truths) - 1)])
                phase = recovery.phase if recovery is not None and outcome.recovering else "policy"
                log.step(k, outcome, loop, camera, phase)
                if on_step is not None:
                    on_step(k)
                done = metrics.time_to_success
                if done is not None and k + 1 >= round(done / self.dmap.period) + linger_steps:
                    loop.stop_requested = True  # the task is done: the episode ends here

            hooks = EpisodeHooks(on_loop, step_hook)
            cameras = rig.image_feed() if self.policy_factory is not None else None  # scripted: none
            with rig.arm:
                run = self.run_episode(
                    rig, cfg, shield, policy, source, ep.horizon_steps, recovery, hooks, cameras
                )
        finally:
            rig.close()
        infeasible = (shield.stats.infeasible - infeasible0) if shield is not None else 0
        outcome = self._outcome(ep, condition, cfg, run, metrics, world, log, perception, infeasible)
        if recorder is not None:
            recorder.end_episode(outcome.to_dict())
        return outcome

    @staticmethod
    def _outcome(
        ep: Episode,
        condition: str,
        cfg: EpisodeConfig,
        run: EpisodeRun,
        metrics: EpisodeMetrics,
        world: SimWorld,
        log: EpisodeLog,
        perception: Perception | None,
        infeasible: int,
    ) -> EpisodeOutcome:
        loop, recovery, passes = run.loop, run.recovery, run.passes
        plans = recovery.plans if recovery is not None else []
        steps_log = log.log
        if steps_log is not None and cfg.chunk_pass:
            steps_log = {**steps_log, "chunk_pass": passes}
        return EpisodeOutcome(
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
            infeasible_steps=infeasible,
            recoveries=recovery.recoveries if recovery is not None else 0,
            steps=loop.steps_done,
            holds=metrics.holds,
            plans=len(plans),
            planner_fallbacks=recovery.fallbacks if recovery is not None else 0,
            goal_waits=recovery.goal_waits if recovery is not None else 0,
            yields=recovery.yields if recovery is not None else 0,
            plans_ahead=recovery.ahead_taken if recovery is not None else 0,
            plan_ms=[p.ms for p in plans],
            plan_length_rad=[p.length_rad for p in plans if p.found],
            scene=ep.describe(),
            fit_refused=perception.refused if perception is not None else None,
            commands=np.array(log.commands) if log.commands is not None else None,
            log=steps_log or {},
            interrupted=run.interrupted,
            chunks_corrected=sum(p["changed"] for p in passes),
            chunk_pass_ms=[p["ms"] for p in passes],
        )


__all__ = [
    "DT",
    "HAZARD_SOURCES",
    "EpisodeConfig",
    "EpisodeLog",
    "EpisodeMetrics",
    "EpisodeOutcome",
    "SimEpisodeDriver",
    "deployed_config",
]
