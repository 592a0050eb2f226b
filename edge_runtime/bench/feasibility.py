"""Does a collision-free way to the goal exist within the horizon? A coarse joint-space search.

For one episode under one motion condition, candidate paths are tried in a fixed order:
1. the direct sweep, after an initial wait of 0, 1, 2 or 4 s;
2. the direct sweep with a via pose at its middle, lifted or pulled in (shoulder lift, elbow and
   wrist flex offsets from a small grid);
3. the tuck route: fold to an upright pose near the base, turn the pan joint, unfold at the goal.

Each path is piecewise linear in joint space at the scripted policy's top speed and sampled at
every control step against the hazard's commanded trajectory, until the end effector is within
2 cm of its goal (an episode ends at success) or the horizon, with two tests at each step:
- real geometry: MuJoCo's contacts between the robot's collision geoms and the hazard's;
- guard geometry: every guarded ellipsoid (all six fitted guards) keeps a positive barrier h to
  every hazard's exact ellipsoid (a still one's where it stands). h at any plane is a lower bound
  on the distance, so a pass is a proof.
Every guard must also stay above the table. The first path that passes the guard test is stored
(`Feasibility.path`); failing that, the first that passes the real test. A pass is then confirmed by
executing the path in the physics simulator (`execute_path`): a path whose physics run touches or
displaces the hazard before its end effector reaches the goal does not count.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import mujoco
import numpy as np

from hardware.sim.world import SimWorld

from ..loop.recovery_config import SO101_TUCK
from ..shield.barrier import separation_barriers
from .scenes import (
    DT,
    SUCCESS_RADIUS,
    Episode,
    end_effector_position,
    probe_shield,
    timed_path,
)

WAITS_S = (0.0, 1.0, 2.0, 4.0)
VIA_OFFSETS = (-0.5, 0.0, 0.5)


@dataclass(frozen=True)
class Feasibility:
    real: bool  # a path exists that the robot's own geometry can take
    guard: bool  # ... and that the guarded ellipsoids can take (what the shield needs)
    path: np.ndarray | None  # (horizon, 5) joint targets per control step, or None
    method: str  # which candidate passed, or "none"

    def to_dict(self) -> dict:
        return {"real": self.real, "guard": self.guard, "method": self.method}


def _candidates(ep: Episode, steps: int):
    q0, q1 = ep.q_start, ep.q_goal
    for w in WAITS_S:
        yield f"direct, wait {w:g} s", timed_path([q0, q1], w, steps)
    mid = 0.5 * (q0 + q1)
    for d in itertools.product(VIA_OFFSETS, repeat=3):
        if d == (0.0, 0.0, 0.0):
            continue
        via = mid.copy()
        via[1:4] += d
        yield f"via {d}", timed_path([q0, via, q1], 0.0, steps)
    t0, t1 = q0.copy(), q1.copy()
    for t, src in ((t0, q0), (t1, q1)):
        for j, v in enumerate(SO101_TUCK):
            t[j] = src[j] if v is None else v
    for w in (0.0, 2.0):
        yield f"tuck route, wait {w:g} s", timed_path([q0, t0, t1, q1], w, steps)


class PathChecker:
    """Kinematic checks of a path against the commanded hazard, on a scratch copy of the world."""

    def __init__(self, ep: Episode, condition: str) -> None:
        from .scenes import hazard_local_ellipsoid

        world = SimWorld(ep.scene.spec, ep.motion(condition))
        self.world = world
        self.model = world.model
        self.data = mujoco.MjData(world.model)
        self.motion = ep.motion(condition)
        self.local = hazard_local_ellipsoid(world.model, world.hazard_body)
        self.hazard_geoms = {
            g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in world.hazard_bodies
        }
        # still hazards stand where the scene put them (this scratch data never moves them)
        self.still = [
            (hazard_local_ellipsoid(world.model, b).shape_matrix, np.array([*h.position, h.size[2]]))
            for b, h in zip(world.hazard_bodies[1:], ep.scene.spec.still, strict=True)
        ]
        self.shield = probe_shield()
        self.goal = end_effector_position(ep.q_goal)

    def _pose(self, q: np.ndarray, t: float) -> None:
        d, w = self.data, self.world
        d.qpos[w.arm_qadr] = q
        a = w.hazard_qadr
        d.qpos[a : a + 3] = self.motion.position(t)
        d.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_collision(self.model, d)

    def _contact(self) -> bool:
        m, d, hz = self.model, self.data, self.hazard_geoms
        for i in range(d.ncon):
            g1, g2 = d.contact[i].geom
            if (g1 in hz) != (g2 in hz):
                other = g2 if g1 in hz else g1
                if m.geom_bodyid[other] in self.world.robot_bodies:
                    return True
        return False

    def check(self, path: np.ndarray) -> tuple[bool, bool]:
        """(real-geometry clear, guard-geometry clear) until the path reaches the goal."""
        shield = self.shield
        k = len(shield.guards)
        zs: list[np.ndarray | None] = [None] * (1 + len(self.still))
        real = guard = True
        shape = self.local.shape_matrix
        for i, q in enumerate(path):
            t = (i + 1) * DT
            if real:
                self._pose(q, t)
                real = not self._contact()
            if guard:
                pos, rot, _ = shield.guard_kinematics(q)
                axes = np.array([g.local.semi_axes for g in shield.guards])
                inv = (rot / axes[:, None, :]) @ rot.transpose(0, 2, 1)
                bottoms = (
                    pos[:, 2]
                    - np.linalg.norm((rot * axes[:, None, :]) @ rot.transpose(0, 2, 1), axis=2)[:, 2]
                )
                guard = bool(np.all(bottoms > -0.002))
                for j, (hshape, center) in enumerate([(shape, self.motion.position(t)), *self.still]):
                    hc = np.tile(center, (k, 1))
                    hs = np.broadcast_to(hshape, (k, 3, 3))
                    if zs[j] is None:
                        z = np.linalg.solve(inv, (hc - pos)[..., None])[..., 0]
                        zs[j] = z / np.linalg.norm(z, axis=1, keepdims=True)
                    zs[j], h = _ascend(pos, inv, hc, hs, zs[j])
                    guard = guard and bool(np.all(h > 0.0))
            if not (real or guard):
                break
            if np.linalg.norm(end_effector_position(q) - self.goal) < SUCCESS_RADIUS:
                return real, guard and real
        return False, False  # never reached the goal within the horizon


def _ascend(pos, inv, hc, hs, z, iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A few projected-gradient steps of every row's h over z (warm-started along the path)."""
    step = np.full(len(z), 0.3)
    c = separation_barriers(pos, inv, hc, hs, z)
    for _ in range(iterations):
        g = c.z_rate - np.vecdot(c.z_rate, z)[:, None] * z
        gn = np.linalg.norm(g, axis=1)
        trial = z + (step / np.maximum(gn, 1e-12))[:, None] * g
        trial /= np.linalg.norm(trial, axis=1, keepdims=True)
        ct = separation_barriers(pos, inv, hc, hs, trial)
        better = np.asarray(ct.h) > np.asarray(c.h)
        z = np.where(better[:, None], trial, z)
        h = np.where(better, ct.h, c.h)
        step = np.where(better, np.minimum(step * 1.5, 1.0), step * 0.5)
        c = separation_barriers(pos, inv, hc, hs, z) if better.any() else c
        if np.all(h > 0.0) or np.all(step < 1e-4):
            break
    return z, np.asarray(c.h)


def execute_path(ep: Episode, condition: str, path: np.ndarray) -> tuple[bool, bool]:
    """Run the path in physics: (no hazard contact or displacement, reached the goal), until the
    end effector reaches its goal, as an episode would."""
    world = SimWorld(ep.scene.spec, ep.motion(condition))
    world.reset(ep.q_start)
    goal = end_effector_position(ep.q_goal)
    clear = reached = False
    for q in path:
        contact = world.step(q, None, DT)
        if contact or world.hazard_displacement() > 1e-3:
            break
        if np.linalg.norm(end_effector_position(world.arm_q()) - goal) < SUCCESS_RADIUS:
            clear = reached = True
            break
    world.close()
    return clear, reached


def find_path(ep: Episode, condition: str) -> Feasibility:
    steps = ep.horizon_steps
    checker = PathChecker(ep, condition)
    real_only: tuple[str, np.ndarray] | None = None
    for name, path in _candidates(ep, steps):
        real, guard = checker.check(path)
        if guard:
            ok, reached = execute_path(ep, condition, path)
            if ok and reached:
                return Feasibility(True, True, path, name)
        elif real and real_only is None:
            real_only = (name, path)
    if real_only is not None:
        ok, reached = execute_path(ep, condition, real_only[1])
        if ok and reached:
            return Feasibility(True, False, real_only[1], real_only[0])
    return Feasibility(False, False, None, "none")
