"""Simulated tasks: SO-101 sweeps past a hazard, drawn deterministically from (seed, key).

A scene is a joint-space sweep of the arm low over the table (start and goal pose) with a
hazard beside the path of the gripper or of the forearm, so that an unshielded sweep touches
it with either link. Both the robot loop (`edge-runtime run`) and the benchmark
(`edge-runtime evaluate`) draw their episodes here.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hardware.sim.scene import HAZARD_SHAPES, SceneSpec
from hardware.sim.world import SimWorld

from .shield import Ellipsoid, Shield, fit_mvee, max_separation

INITS_PER_SCENE = 4


@dataclass(frozen=True)
class Episode:
    key: int
    scene_id: int
    scene: SceneSpec
    q_start: np.ndarray
    q_goal: np.ndarray
    motion_dir: np.ndarray
    target_link: str


_PROBE: Shield | None = None


def probe_shield() -> Shield:
    global _PROBE
    if _PROBE is None:
        _PROBE = Shield.for_so101()
    return _PROBE


def hazard_local_ellipsoid(world: SimWorld) -> Ellipsoid:
    """Exact geometry: the MVEE of the hazard's geoms in its body frame (the oracle's shape)."""
    m = world.model
    pts = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != world.hazard_body:
            continue
        size, pos = m.geom_size[g], m.geom_pos[g]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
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


def make_episode(seed: int, key: int) -> Episode:
    """Deterministic in (seed, key): the scene from (seed, scene id), the start from the key."""
    scene_id = key // INITS_PER_SCENE
    probe = probe_shield()
    kin = probe.kin
    srng = np.random.default_rng([seed, scene_id])
    # Alternate the link the hazard threatens, so that half the scenes are forearm scenes.
    link = "forearm" if scene_id % 2 == 0 else "gripper"
    for _ in range(5000):
        side = srng.choice([-1.0, 1.0])
        pan0 = side * srng.uniform(0.5, 1.1)
        pose = np.array([srng.uniform(-0.2, 0.9), srng.uniform(-0.3, 1.0), srng.uniform(0.2, 1.3), 0.0])
        q_start = np.concatenate(([pan0], pose))
        guards = probe.guard_poses(q_start)
        if not (0.03 < guards[0].center[2] < 0.14) or min(g.center[2] for g in guards) < 0.02:
            continue
        q_goal = q_start.copy()
        q_goal[0] = pan0 - side * srng.uniform(1.0, 1.6)
        q_goal[1:4] += srng.normal(scale=0.08, size=3)
        if np.any(q_goal < kin.lower) or np.any(q_goal > kin.upper):
            continue
        gi = 0 if link == "gripper" else 3
        f = srng.uniform(0.4, 0.6)
        q_mid = q_start + f * (q_goal - q_start)
        link_ell = probe.guard_poses(q_mid)[gi]
        center = link_ell.center
        if center[2] > 0.3:
            continue
        shape = str(srng.choice(HAZARD_SHAPES))
        half_h = float(np.clip((center[2] + 0.03) / 2.0, 0.03, 0.15))
        width = srng.uniform(0.02, 0.035)
        # Beside the link's sweep, overlapping its guard by 1 to 4 cm: the unshielded sweep
        # clips the hazard, and there is room to pass it.
        radial = np.array([center[0], center[1], 0.0]) / np.linalg.norm(center[:2])
        reach = 1.0 / np.linalg.norm(link_ell.inverse_shape_matrix @ radial)
        overlap = srng.uniform(0.01, 0.04)
        xy = center[:2] + srng.choice([-1.0, 1.0]) * radial[:2] * (reach + width - overlap)
        scene = SceneSpec(shape, (width, width, half_h), (float(xy[0]), float(xy[1])))
        hz = Ellipsoid(np.array([xy[0], xy[1], half_h]), np.eye(3), [width * 1.5, width * 1.5, half_h * 1.3])
        if not (_guards_clear(q_start, hz, 0.03) and _guards_clear(q_goal, hz, 0.03)):
            continue
        # The hazard moves toward the oncoming link (against its sweep), so it stays in the path.
        dq = (q_goal - q_start) * 1e-3
        ahead = probe.guard_poses(q_mid + dq)[gi].center
        sweep = ahead[:2] - center[:2]
        direction = -sweep / np.linalg.norm(sweep)
        break
    else:  # pragma: no cover - the sampler always finds a scene in practice
        raise RuntimeError(f"could not draw scene {scene_id} for seed {seed}")
    irng = np.random.default_rng([seed, scene_id, key])
    q0 = q_start + irng.normal(scale=0.03, size=5)
    q0[4] = 0.0
    return Episode(key, scene_id, scene, q0, q_goal, direction, link)
