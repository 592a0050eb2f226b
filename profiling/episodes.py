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

CONFIGS = ("unshielded", "ee-oracle", "multilink-oracle", "multilink-frozen")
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

    @property
    def safe_success(self) -> bool:
        return self.success and not self.collision


def run_episode(ep: Episode, condition: str, config: str, keep_log: bool = False) -> EpisodeResult:
    if config not in CONFIGS:
        raise ValueError(f"unknown configuration {config!r}; choose from {', '.join(CONFIGS)}")
    start = np.array([ep.scene.hazard_position[0], ep.scene.hazard_position[1], ep.scene.hazard_height])
    world = SimWorld(ep.scene, HazardMotion(condition, start, ep.motion_dir))
    world.reset(ep.q_start)
    policy = WaypointPolicy(ep.q_goal, dt=DT)
    shield = None
    if config != "unshielded":
        guards = SO101_EE_GUARDS if config == "ee-oracle" else ShieldConfig().guards
        shield = Shield.for_so101(ShieldConfig(command_limit=3.0, guards=guards))
    local = hazard_local_ellipsoid(world)
    frozen = local.transformed(np.eye(3), world.hazard_position())
    probe = probe_shield()
    probe.kin.update(ep.q_goal)
    goal_ee = probe.kin.end_effector()[0]
    q = world.arm_q()
    collision = contact = False
    peak = 0.0
    corrected = infeasible = 0
    log = {"true": [], "commanded": [], "estimated": []} if keep_log else {}
    chunk = None
    for t in range(HORIZON):
        if t % policy.chunk == 0:
            chunk = policy(q).actions
        target = chunk[t % policy.chunk]
        if shield is not None:
            if config == "multilink-frozen":
                hazard = frozen
            else:
                rot = world.data.xmat[world.hazard_body].reshape(3, 3)
                hazard = local.transformed(rot, world.hazard_position())
            target, res = shield.filter_joint_target(q, target, [hazard])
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
            log["estimated"].append(None if shield is None else hazard.center.tolist())
    probe.kin.update(q)
    success = bool(np.linalg.norm(probe.kin.end_effector()[0] - goal_ee) < SUCCESS_RADIUS)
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
    )
