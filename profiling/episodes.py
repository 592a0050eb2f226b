"""Benchmark episodes (drawn by `edge_runtime.sim_tasks`) run under one configuration.

Every configuration runs the same episode keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from edge_runtime.policy.scripted import WaypointPolicy
from edge_runtime.shield import Shield, ShieldConfig
from edge_runtime.shield.guards import SO101_EE_GUARDS
from edge_runtime.sim_tasks import Episode, hazard_local_ellipsoid, make_episode, probe_shield
from hardware.sim.motion import HazardMotion
from hardware.sim.world import SimWorld

__all__ = ["CONFIGS", "Episode", "EpisodeResult", "make_episode", "run_episode"]

# configuration -> (coverage, hazard estimate, hazard-velocity term)
CONFIG_SPECS = {
    "unshielded": (None, None, False),
    "ee-oracle": ("ee", "oracle", False),
    "multilink-oracle": ("multilink", "oracle", False),
    "multilink-frozen": ("multilink", "frozen", False),
    "multilink-fit": ("multilink", "fit+true-motion", False),
    "multilink-flow": ("multilink", "flow", False),
    "multilink-flow-velocity": ("multilink", "flow", True),
    "ee-flow": ("ee", "flow", False),
}
CONFIGS = tuple(CONFIG_SPECS)
DT = 0.05
HORIZON = 100  # control steps (5 s)
SUCCESS_RADIUS = 0.02


@dataclass
class EpisodeResult:
    key: int
    scene_id: int
    condition: str
    config: str
    collision: bool
    contact: bool
    success: bool
    target_link: str
    peak_displacement_mm: float
    steps_corrected: float
    infeasible_steps: int
    log: dict = field(default_factory=dict, repr=False)
    fit_refused: str | None = None

    @property
    def safe_success(self) -> bool:
        return self.success and not self.collision


class _Perceived:
    """Reset fit from the rendered external camera, then (optionally) flow transport."""

    def __init__(self, world: SimWorld, with_flow: bool) -> None:
        from edge_runtime.perception.detector import SegmentationOracleDetector, select
        from edge_runtime.perception.fit import fit_hazard
        from edge_runtime.perception.flow import FlowTracker
        from hardware.sim.camera import SimRGBDCamera

        self.camera = SimRGBDCamera(world)
        self.camera.connect()
        frame = self.camera.read()
        geoms = [g for g in range(world.model.ngeom) if world.model.geom_bodyid[g] == world.hazard_body]
        det = select(
            SegmentationOracleDetector(self.camera.read_segmentation, geoms).detect(frame.color, "hazard")
        )
        if det is None:
            self.close()
            raise ValueError("hazard not visible from the external camera at reset")
        try:
            self.fit = fit_hazard([(frame, det)]).ellipsoid
        except ValueError:
            self.close()
            raise
        self.tracker = None
        if with_flow:
            self.tracker = FlowTracker()
            self.tracker.reset(frame, self.fit)

    def update(self) -> None:
        self.tracker.update(self.camera.read())

    def close(self) -> None:
        self.camera.disconnect()


def run_episode(
    ep: Episode, condition: str, config: str, keep_log: bool = False, stride: int = 5
) -> EpisodeResult:
    if config not in CONFIG_SPECS:
        raise ValueError(f"unknown configuration {config!r}; choose from {', '.join(CONFIGS)}")
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    coverage, estimate, use_velocity = CONFIG_SPECS[config]
    start = np.array([ep.scene.hazard_position[0], ep.scene.hazard_position[1], ep.scene.hazard_height])
    world = SimWorld(ep.scene, HazardMotion(condition, start, ep.motion_dir))
    world.reset(ep.q_start)
    policy = WaypointPolicy(ep.q_goal, dt=DT)
    shield = None
    if coverage is not None:
        guards = SO101_EE_GUARDS if coverage == "ee" else ShieldConfig().guards
        shield = Shield.for_so101(
            ShieldConfig(command_limit=3.0, guards=guards, hazard_velocity=use_velocity)
        )
    local = hazard_local_ellipsoid(world)
    frozen = local.transformed(np.eye(3), world.hazard_position())
    start_true = world.hazard_position()
    perceived, refused = None, None
    if estimate in ("flow", "fit+true-motion"):
        try:
            perceived = _Perceived(world, with_flow=estimate == "flow")
        except ValueError as exc:
            refused, shield = str(exc), None  # no estimate: the episode runs unshielded, and says so
    probe = probe_shield()
    probe.kin.update(ep.q_goal)
    goal_ee = probe.kin.end_effector()[0]
    q = world.arm_q()
    collision = contact = False
    peak = 0.0
    corrected = infeasible = 0
    log = {"true": [], "commanded": [], "estimated": []} if keep_log else {}
    chunk = None
    hazard = None
    velocity = np.zeros(3)
    for t in range(HORIZON):
        if t % policy.chunk == 0:
            chunk = policy(q).actions
        target = chunk[t % policy.chunk]
        if shield is not None:
            if estimate == "frozen":
                hazard = frozen
            elif estimate == "oracle":
                rot = world.data.xmat[world.hazard_body].reshape(3, 3)
                hazard = local.transformed(rot, world.hazard_position())
            elif estimate == "fit+true-motion":
                hazard = perceived.fit.transformed(np.eye(3), world.hazard_position() - start_true)
            else:
                if t > 0 and t % stride == 0:
                    perceived.update()
                hazard = perceived.tracker.ellipsoid()
                velocity = perceived.tracker.velocity
            target, res = shield.filter_joint_target(q, target, [hazard], hazard_velocities=[velocity])
            corrected += int(res.corrected)
            infeasible += int(res.status == "infeasible")
        contact |= world.step(target, None, DT)
        q = world.arm_q()
        disp = world.hazard_displacement()
        peak = max(peak, disp)
        collision |= disp > 1e-3
        if keep_log:
            log["true"].append(world.hazard_position().tolist())
            log["commanded"].append(world.commanded_hazard_position().tolist())
            log["estimated"].append(None if hazard is None else hazard.center.tolist())
    probe.kin.update(q)
    success = bool(np.linalg.norm(probe.kin.end_effector()[0] - goal_ee) < SUCCESS_RADIUS)
    if perceived is not None:
        perceived.close()
    world.close()
    return EpisodeResult(
        ep.key,
        ep.scene_id,
        condition,
        config,
        collision,
        contact,
        success,
        ep.target_link,
        peak * 1e3,
        corrected / HORIZON,
        infeasible,
        log,
        refused,
    )
