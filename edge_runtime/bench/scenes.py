"""The seeded scene generator shared by `edge-runtime run` and `edge-runtime evaluate`.

A scene is a joint-space sweep of the SO-101 low over the table, from a start pose to a goal pose,
with one hazard placed near one link's path. Everything is drawn from (seed, scene id); an
episode adds a start perturbation and the hazard's approach, drawn from (seed, scene id, key),
and runs at a hazard speed (`Episode.speed`, m/s; the paper's 0.05 by default).

- Scene kinds (`SCENE_KINDS`): `blocked`, the unshielded sweep hits the hazard; and `clear`, the
  hazard stands beside the gripper's sweep, on its outer side, and the unshielded sweep misses it,
  with 1 to 5 cm between the nearest guard and the hazard's exact ellipsoid at closest approach
  (`Scene.clearance`). Every third scene (ids 2, 5, 8, ...) is clear: what the shield costs where
  it should do nothing (`scene_layout`).
- Scene types of the blocked scenes (`SCENE_TYPES`, in turn): `gripper`, `forearm` (the wrist or
  one of the three forearm guards) and `upper_arm` (the hazard close to the base, against the upper
  arm).
- Placements (`PLACEMENTS`, alternating every three blocked scenes): `beside`, a tall hazard beside the
  link's sweep overlapping its guard by 1 to 3.5 cm, so the way past is sideways or around; and
  `passage`, a short hazard under the link's sweep whose top is 1 to 3 cm above the guard's lowest
  point, so the way past is over it. Upper-arm scenes are always `beside`: the upper arm never
  sweeps low enough to pass over a hazard.
- Approaches (`APPROACHES`, per episode), the direction of the hazard's commanded motion at the
  point where the link would meet it: `head-on` (against the sweep), `receding` (along it),
  `lateral` (across the sweep, radially away from the base: a hazard on the inner side crosses the
  link's path, one on the outer side backs off it) and `crossing` (diagonally, half against the
  sweep and half radially outward). Nothing is carried into the robot's fixed base. A clear scene's
  hazard moves `head-on` or `receding`: along the tangent of the sweep's arc, on its outer side, so
  that it only gets farther from the arc (and stays in the external camera's view).

Every scene is checked at generation, from both of its initial states, in physics: a blocked
scene's unshielded sweep past the still hazard pushes it by at least 1 cm; a clear scene's does
not touch it.

Two-hazard scenes (`make_scene(..., hazards=2)`) are the same scenes (same draws) with a second,
still hazard added beside the gripper's sweep, outside or inside its arc, at another point of the
sweep (before or after the first hazard). The unshielded sweep misses it by 1 to 5 cm, as in a
clear scene; by up to 10 cm, then 30 cm, where no such spot is in view apart from the first
hazard; where none is found at all, the scene is drawn anew (it then differs from its one-hazard
twin). What it tests is that a detour around the moving hazard does not run into the still one.
It stands at least 12 cm from the first hazard's start, wholly in the external camera's view,
neither image box's center inside the other's, so that both are detected and fitted apart.

An episode ends at success (as LIBERO's do) or at the horizon: three times the nominal sweep's
duration (the scripted policy at its top speed), and at least `MIN_HORIZON_S`. Whether a
collision-free path exists is decided per episode, condition and speed by `edge_runtime.bench.feasibility`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from hardware.sim.motion import SPEED, HazardMotion
from hardware.sim.scene import HAZARD_SHAPES, SceneSpec, StillHazard

from ..robots import so101_shield
from ..shield import Ellipsoid, Shield, ShieldConfig, fit_mvee, max_separation
from .scene_cache import SceneCache, cache_dir
from .visibility import boxes_overlap, image_box

SCENE_TYPES = ("gripper", "forearm", "upper_arm")
PLACEMENTS = ("beside", "passage")
APPROACHES = ("head-on", "receding", "lateral", "crossing")
SCENE_KINDS = ("blocked", "clear")
CLEARANCE_RANGE = (0.01, 0.05)  # m: a clear scene's guard-to-hazard gap at closest approach
INITS_PER_SCENE = 2
MAX_HAZARDS = 2  # hazards a benchmark scene can hold: the moving one and a still one
STILL_APART = 0.12  # m: a still hazard's least distance from the moving one's start
POLICY_SPEED = 0.8  # rad/s, the scripted policy's top joint speed
MIN_HORIZON_S = 8.0
DT = 0.05
SUCCESS_RADIUS = 0.02  # m, end effector to its goal position
ALL_GUARDS = ("gripper", "wrist", "forearm_distal", "forearm_mid", "forearm_proximal", "upper_arm")
_GUARD_OF_TYPE = {"gripper": (0,), "forearm": (1, 2, 3, 4), "upper_arm": (5,)}


@dataclass(frozen=True)
class Scene:
    seed: int
    scene_id: int
    kind: str  # one of SCENE_TYPES
    placement: str  # one of PLACEMENTS
    guard: str  # the guard the hazard was placed against
    spec: SceneSpec
    q_start: np.ndarray  # the unperturbed start pose
    q_goal: np.ndarray
    sweep: np.ndarray  # (2,) unit direction of the link's motion where it meets the hazard
    outward: np.ndarray  # (2,) unit radial direction at the hazard, away from the base
    clear: bool = False  # the unshielded sweep misses the hazard
    clearance: float | None = None  # m: a clear scene's smallest guard-to-hazard gap on its sweeps
    still_clearance: float | None = None  # m: the same gap to the still hazard (two-hazard scenes)

    @property
    def scene_kind(self) -> str:
        return "clear" if self.clear else "blocked"


@dataclass(frozen=True)
class Episode:
    """One initial state of a scene and the hazard's approach; the same for every configuration."""

    key: int
    scene: Scene
    q_start: np.ndarray
    approach: str
    speed: float = SPEED  # m/s: the hazard's commanded speed in every moving condition

    @property
    def scene_id(self) -> int:
        return self.scene.scene_id

    @property
    def q_goal(self) -> np.ndarray:
        return self.scene.q_goal

    @property
    def motion_dir(self) -> np.ndarray:
        s, out = self.scene.sweep, self.scene.outward
        d = {
            "head-on": -s,
            "receding": s,
            "lateral": out,
            "crossing": (out - s) / math.sqrt(2.0),
        }[self.approach]
        return d / np.linalg.norm(d)

    @property
    def nominal_s(self) -> float:
        """How long the scripted policy takes from start to goal with nothing in the way."""
        return float(np.max(np.abs(self.q_goal - self.q_start)) / POLICY_SPEED)

    @property
    def horizon_steps(self) -> int:
        return math.ceil(max(MIN_HORIZON_S, 3.0 * self.nominal_s) / DT)

    def motion(self, condition: str) -> HazardMotion:
        start = np.array([*self.scene.spec.hazard_position, self.scene.spec.hazard_height])
        return HazardMotion(condition, start, self.motion_dir, self.speed)

    def at_speed(self, speed: float) -> Episode:
        """The same episode with the hazard commanded at `speed` (m/s)."""
        return replace(self, speed=float(speed))

    def describe(self) -> dict:
        return {
            "key": self.key,
            "scene": self.scene_id,
            "type": self.scene.kind,
            "kind": self.scene.scene_kind,
            "placement": self.scene.placement,
            "guard": self.scene.guard,
            "approach": self.approach,
            "hazard_speed": self.speed,
            "hazard_shape": self.scene.spec.hazard_shape,
            "hazards": self.scene.spec.n_hazards,
            "horizon_s": round(self.horizon_steps * DT, 2),
        } | ({} if self.scene.clearance is None else {"clearance_mm": round(1e3 * self.scene.clearance, 1)})


_PROBE: Shield | None = None


def probe_shield() -> Shield:
    """A shield with every fitted guard, used only for geometry (never to filter a command)."""
    global _PROBE
    if _PROBE is None:
        # geometry only: the numpy step, so building it compiles (or loads) no kernel
        _PROBE = so101_shield(ShieldConfig(guards=ALL_GUARDS, step="numpy"))
    return _PROBE


def end_effector_position(q: np.ndarray) -> np.ndarray:
    kin = probe_shield().kin
    kin.update(np.asarray(q, dtype=float))
    return kin.end_effector()[0].copy()


def hazard_local_ellipsoid(model: mujoco.MjModel, body: int) -> Ellipsoid:
    """Exact geometry: the MVEE of the hazard's geoms in its body frame (the oracle's shape)."""
    pts = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body:
            continue
        size, pos = model.geom_size[g], model.geom_pos[g]
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * size
        else:
            ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
            ring = np.column_stack((size[0] * np.cos(ang), size[0] * np.sin(ang)))
            corners = np.vstack([np.column_stack((ring, np.full(24, s * size[1]))) for s in (-1, 1)])
        pts.append(corners + pos)
    return fit_mvee(np.vstack(pts)).ellipsoid


def _guards_clear(q: np.ndarray, hazard: Ellipsoid, margin: float) -> bool:
    return all(
        max_separation(g.center, g.shape_matrix, hazard.center, hazard.shape_matrix)[0] > margin
        for g in probe_shield().guard_poses(q)
    )


def _bottom(ell: Ellipsoid) -> float:
    return float(ell.center[2] - np.linalg.norm(ell.shape_matrix[2]))


def is_clear(scene_id: int) -> bool:
    """Every third scene (ids 2, 5, 8, ...) is clear."""
    return scene_id % 3 == 2


def scene_layout(scene_id: int) -> tuple[str, str, bool]:
    """(type, placement, clear) of a scene id. Blocked scenes take the types in turn and alternate
    placements every three; a clear scene stands beside the gripper's sweep, on its outer side (the
    arm's outermost guard: beside any other link, the gripper's own sweep would hit it)."""
    if is_clear(scene_id):
        return "gripper", "beside", True
    blocked = 2 * (scene_id // 3) + scene_id % 3  # the scene's place among the blocked ones
    kind = SCENE_TYPES[blocked % len(SCENE_TYPES)]
    placement = PLACEMENTS[(blocked // len(SCENE_TYPES)) % len(PLACEMENTS)]
    if kind == "upper_arm":
        placement = "beside"  # the upper arm never sweeps low enough to pass over anything
    return kind, placement, False


def make_scene(seed: int, scene_id: int, hazards: int = 1) -> Scene:
    """Deterministic in (seed, scene_id); with `hazards=2` the one-hazard scene plus a still one."""
    if not 1 <= hazards <= MAX_HAZARDS:
        raise ValueError(f"hazards must be 1 to {MAX_HAZARDS}, got {hazards}")
    if hazards == 1:
        return _one_hazard_scene(seed, scene_id)
    for variant in range(8):  # a scene with no room for a second hazard in view is drawn anew
        two = _with_still_hazard(_one_hazard_scene(seed, scene_id, variant))
        if two is not None:
            return two
    raise RuntimeError(f"could not place a still hazard in scene {scene_id} for seed {seed}")


def _one_hazard_scene(seed: int, scene_id: int, variant: int = 0) -> Scene:
    probe = probe_shield()
    kin = probe.kin
    kind, placement, clear = scene_layout(scene_id)
    rng = np.random.default_rng([seed, scene_id, 7919] + ([variant] if variant else []))
    for _ in range(5000):
        side = rng.choice([-1.0, 1.0])
        pan0 = side * rng.uniform(0.5, 1.1)
        if kind == "upper_arm":  # the upper arm reaches low only with the shoulder pitched forward
            pose = [rng.uniform(0.9, 1.5), rng.uniform(-1.2, 0.2), rng.uniform(-0.5, 1.2), 0.0]
        else:
            pose = [rng.uniform(-0.2, 0.9), rng.uniform(-0.3, 1.0), rng.uniform(0.2, 1.3), 0.0]
        q_start = np.array([pan0, *pose])
        guards = probe.guard_poses(q_start)
        if min(_bottom(g) for g in guards) < 0.005 or not (0.03 < guards[0].center[2] < 0.16):
            continue
        q_goal = q_start.copy()
        q_goal[0] = pan0 - side * rng.uniform(1.0, 1.6)
        q_goal[1:4] += rng.normal(scale=0.08, size=3)
        if np.any(q_goal < kin.lower) or np.any(q_goal > kin.upper):
            continue
        if min(_bottom(g) for g in probe.guard_poses(q_goal)) < 0.005:
            continue
        gi = int(rng.choice(_GUARD_OF_TYPE[kind]))
        f = rng.uniform(0.4, 0.6)
        q_mid = q_start + f * (q_goal - q_start)
        link = probe.guard_poses(q_mid)[gi]
        center = link.center
        r_xy = float(np.linalg.norm(center[:2]))
        if center[2] > 0.3 or r_xy < 0.06:
            continue
        shape = str(rng.choice(HAZARD_SHAPES))
        width = rng.uniform(0.02, 0.035)
        radial = np.array([center[0], center[1], 0.0]) / r_xy
        reach = 1.0 / np.linalg.norm(link.inverse_shape_matrix @ radial)
        if clear:
            # Beside the sweep on its outer side, its near face a few centimetres past the guard.
            half_h = float(np.clip((center[2] + 0.05) / 2.0, 0.04, 0.15))
            xy = center[:2] + (reach + width + rng.uniform(0.02, 0.05)) * radial[:2]
        elif placement == "beside":
            # Tall enough that going over is not the way; overlapping the guard sideways.
            half_h = float(np.clip((center[2] + 0.05) / 2.0, 0.04, 0.15))
            offset = rng.choice([-1.0, 1.0]) * (reach + width - rng.uniform(0.01, 0.035))
            xy = center[:2] + offset * radial[:2]
        else:
            # Under the sweep; its top 1 to 3 cm above the guard's lowest point.
            top = _bottom(link) + rng.uniform(0.01, 0.03)
            half_h = top / 2.0
            if half_h < 0.02:
                continue
            offset = rng.uniform(-0.5, 0.5) * width
            xy = center[:2] + offset * radial[:2]
        if np.linalg.norm(xy) < 0.07 + width:  # keep clear of the base
            continue
        gx, gy, gz = (float(v) for v in end_effector_position(q_goal))  # the rendered goal site
        goal_mark = (gx, gy, gz)
        spec = SceneSpec(shape, (width, width, half_h), (float(xy[0]), float(xy[1])), target=goal_mark)
        hz = Ellipsoid(
            np.array([xy[0], xy[1], half_h]), np.eye(3), np.array([width * 1.5, width * 1.5, half_h * 1.3])
        )
        if not (_guards_clear(q_start, hz, 0.03) and _guards_clear(q_goal, hz, 0.03)):
            continue
        # ...and the unshielded sweep must reach it (some guard overlaps it mid-sweep), or, in a
        # clear scene, pass it.
        if _guards_clear(q_mid, hz, -0.003) != clear:
            continue
        ahead = probe.guard_poses(q_mid + (q_goal - q_start) * 1e-3)[gi].center
        sweep = ahead[:2] - center[:2]
        sweep = sweep / np.linalg.norm(sweep)
        outward = xy / np.linalg.norm(xy)
        scene = Scene(
            seed, scene_id, kind, placement, probe.guards[gi].name, spec, q_start, q_goal, sweep, outward,
            clear,
        )  # fmt: skip
        if not clear and _direct_sweep_touches(scene):
            return scene
        if clear:
            gap = _direct_sweep_clearance(scene)
            if gap is not None and CLEARANCE_RANGE[0] <= gap <= CLEARANCE_RANGE[1]:
                return replace(scene, clearance=gap)
    raise RuntimeError(f"could not draw scene {scene_id} ({kind}, {placement}) for seed {seed}")


def _with_still_hazard(scene: Scene) -> Scene | None:
    """The scene plus a still hazard 1 to 5 cm outside the gripper's unshielded sweep (checked in
    physics from both initial states), elsewhere on the sweep than the first hazard; None when
    there is no room for one."""
    probe = probe_shield()
    rng = np.random.default_rng([scene.seed, scene.scene_id, 7919, 2])
    first = np.array(scene.spec.hazard_position)
    first_box = image_box((*scene.spec.hazard_position, scene.spec.hazard_height), scene.spec.hazard_size)
    for attempt in range(400):
        # 1 to 5 cm from the sweep first; where the camera cannot see such a spot apart from the
        # first hazard, up to 10 cm, then 30 (`Scene.still_clearance` says how far it stands)
        widest = CLEARANCE_RANGE[1] if attempt < 200 else 2 * CLEARANCE_RANGE[1] if attempt < 300 else 0.3
        f = rng.uniform(0.05, 0.95)
        grip = probe.guard_poses(scene.q_start + f * (scene.q_goal - scene.q_start))[0]
        c = grip.center
        r_xy = float(np.linalg.norm(c[:2]))
        if c[2] > 0.3 or r_xy < 0.06:
            continue
        radial = np.array([c[0], c[1], 0.0]) / r_xy
        reach = 1.0 / np.linalg.norm(grip.inverse_shape_matrix @ radial)
        width = rng.uniform(0.02, 0.035)
        half_h = float(np.clip((c[2] + 0.05) / 2.0, 0.04, 0.15))
        side = 1.0 if rng.random() < 0.5 else -1.0  # outside the sweep's arc, or inside it
        xy = c[:2] + side * (reach + width + rng.uniform(0.02, widest)) * radial[:2]
        if np.linalg.norm(xy - first) < STILL_APART or np.linalg.norm(xy) < 0.07 + width:
            continue
        box = image_box((xy[0], xy[1], half_h), (width, width, half_h))
        if box is None or first_box is None or boxes_overlap(box, first_box):
            continue  # the camera must see both, apart
        still = StillHazard(
            str(rng.choice(HAZARD_SHAPES)), (width, width, half_h), (float(xy[0]), float(xy[1]))
        )
        hz = Ellipsoid(
            np.array([xy[0], xy[1], half_h]), np.eye(3), np.array([width * 1.5, width * 1.5, half_h * 1.3])
        )
        if not (_guards_clear(scene.q_start, hz, 0.03) and _guards_clear(scene.q_goal, hz, 0.03)):
            continue
        two = replace(scene, spec=replace(scene.spec, still=(still,)))
        gap = _direct_sweep_clearance(two, body=1)
        if gap is not None and CLEARANCE_RANGE[0] <= gap <= widest:
            return replace(two, still_clearance=gap)
    return None


def _direct_sweep_touches(scene: Scene, min_displacement: float = 0.01) -> bool:
    """From both of the scene's initial states, the unshielded sweep pushes the still hazard by at
    least `min_displacement` (run in physics): a clear hit, not a graze that timing decides."""
    from hardware.sim.world import SimWorld

    for key in range(INITS_PER_SCENE * scene.scene_id, INITS_PER_SCENE * (scene.scene_id + 1)):
        ep = _episode(scene, key)
        world = SimWorld(scene.spec, ep.motion("stationary"))
        world.reset(ep.q_start)
        peak = 0.0
        for q in timed_path([ep.q_start, ep.q_goal], 0.0, ep.horizon_steps):
            world.step(q, None, DT)
            peak = max(peak, world.hazard_displacement())
            if peak >= min_displacement:
                break  # a running peak: the rest of the sweep cannot undo the hit
        world.close()
        if peak < min_displacement:
            return False
    return True


def _direct_sweep_clearance(scene: Scene, body: int = 0) -> float | None:
    """A clear scene's check: from both initial states, the smallest barrier h between any guard
    and hazard `body`'s exact ellipsoid (0: the first hazard, standing still here) along the
    unshielded sweep (until the goal is reached), or None when the sweep touches a hazard in physics."""
    from hardware.sim.world import SimWorld

    probe = probe_shield()
    goal = end_effector_position(scene.q_goal)
    gap = math.inf
    for key in range(INITS_PER_SCENE * scene.scene_id, INITS_PER_SCENE * (scene.scene_id + 1)):
        ep = _episode(scene, key)
        world = SimWorld(scene.spec, ep.motion("stationary"))
        world.reset(ep.q_start)
        local = hazard_local_ellipsoid(world.model, world.hazard_bodies[body])
        hazard = local.transformed(np.eye(3), world.hazard_positions()[body])
        for q in timed_path([ep.q_start, ep.q_goal], 0.0, ep.horizon_steps):
            world.step(q, None, DT)
            for g in probe.guard_poses(q):
                h = max_separation(g.center, g.shape_matrix, hazard.center, hazard.shape_matrix)[0]
                gap = min(gap, float(h))
            # a still hazard settles on the table by about 0.1 mm: its bar is the collision one
            if world.hazard_displacements()[body] > (1e-4 if body == 0 else 1e-3):
                world.close()
                return None
            if np.linalg.norm(end_effector_position(q) - goal) < SUCCESS_RADIUS:
                break
        world.close()
    return gap


def _episode(scene: Scene, key: int) -> Episode:
    rng = np.random.default_rng([scene.seed, scene.scene_id, key])
    q0 = scene.q_start + rng.normal(scale=0.03, size=5)
    q0[4] = 0.0
    approach = APPROACHES[int(rng.integers(len(APPROACHES)))]
    if scene.clear:  # along the sweep's tangent, either way: off the sweep's arc, and in view
        approach = APPROACHES[int(rng.integers(2))]
    return Episode(key, scene, q0, approach)


_SCENES: dict[tuple[int, int, int], Scene] = {}
_DISK: SceneCache | None = None


def cached_scene(seed: int, scene_id: int, hazards: int = 1) -> Scene:
    """`make_scene`, kept for the process and on disk (edge_runtime/scene_cache.py)."""
    global _DISK
    scene = _SCENES.get((seed, scene_id, hazards))
    if scene is not None:
        return scene
    if _DISK is None or _DISK.directory != cache_dir():
        _DISK = SceneCache(Scene, cache_dir())
    scene = _DISK.get(seed, scene_id, hazards)
    if scene is None:
        scene = make_scene(seed, scene_id, hazards)
        _DISK.put(scene, hazards)
    return _SCENES.setdefault((seed, scene_id, hazards), scene)


def make_episode(seed: int, key: int, speed: float = SPEED, hazards: int = 1) -> Episode:
    """Deterministic in (seed, key): the scene from (seed, key // INITS_PER_SCENE) with `hazards`
    hazards; the (first) hazard commanded at `speed` (m/s)."""
    return _episode(cached_scene(seed, key // INITS_PER_SCENE, hazards), key).at_speed(speed)


def timed_path(waypoints: list[np.ndarray], wait_s: float, steps: int) -> np.ndarray:
    """Joint targets per control step: hold, then each segment at the policy's top speed."""
    out = [waypoints[0]] * round(wait_s / DT)
    max_step = POLICY_SPEED * DT
    for a, b in itertools.pairwise(waypoints):
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / max_step)))
        out.extend(a + (b - a) * (i / n) for i in range(1, n + 1))
    out = out[:steps]
    out.extend([waypoints[-1]] * (steps - len(out)))
    return np.array(out)
