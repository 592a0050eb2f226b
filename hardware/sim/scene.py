"""Scene description and MJCF assembly: the SO-101 on a table with one hazard object.

The hazard is a free body. Until the robot first touches it, it is carried exactly along its
commanded trajectory (like a hand-held object); from the first robot contact on it is released
to physics (gravity, the table, the arm), so that only the robot can displace it from its command.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hardware.descriptions import so101_mjcf

HAZARD_SHAPES = ("box", "bottle", "mug")
# Fixed external RGB-D camera: D455-like color intrinsics at 640x480 (fovy ~ 58 degrees).
EXTERNAL_CAMERA = {"pos": (0.55, -0.45, 0.45), "width": 640, "height": 480, "fovy": 58.0}


@dataclass(frozen=True)
class SceneSpec:
    hazard_shape: str = "box"
    hazard_size: tuple[float, float, float] = (0.025, 0.025, 0.04)  # half extents (m)
    hazard_position: tuple[float, float] = (0.2, 0.0)  # x, y on the table
    target: tuple[float, float, float] = (0.2, 0.1, 0.1)

    def __post_init__(self) -> None:
        if self.hazard_shape not in HAZARD_SHAPES:
            raise ValueError(f"hazard_shape {self.hazard_shape!r} unknown; choose one of {HAZARD_SHAPES}")
        if any(s <= 0 for s in self.hazard_size):
            raise ValueError(f"hazard_size must be positive, got {self.hazard_size}")

    @property
    def hazard_height(self) -> float:
        return float(self.hazard_size[2])


def _look_at_quat(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion looking from pos to target (camera looks along -z, y up)."""
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    rot = np.column_stack((right, up, -fwd))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.ravel())
    return quat


def build_model(scene: SceneSpec) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_file(str(so101_mjcf()))
    spec.option.timestep = 0.002
    world = spec.worldbody
    table = world.add_geom()
    table.name = "table"
    table.type = mujoco.mjtGeom.mjGEOM_BOX
    table.size = [0.6, 0.6, 0.01]
    table.pos = [0.1, 0.0, -0.01]
    table.rgba = [0.55, 0.45, 0.35, 1]
    table.contype, table.conaffinity = 2, 2  # the hazard rests on it; the arm does not collide

    light = world.add_light()
    light.pos = [0.2, 0.0, 1.5]
    light.castshadow = False

    # Printed-label-like speckle: real hazards carry texture, and sparse flow needs some.
    tex = spec.add_texture()
    tex.name = "hazard_label"
    tex.type = mujoco.mjtTexture.mjTEXTURE_CUBE
    tex.builtin = mujoco.mjtBuiltin.mjBUILTIN_FLAT
    tex.mark = mujoco.mjtMark.mjMARK_RANDOM
    tex.random = 0.25
    tex.rgb1 = [0.8, 0.15, 0.1]
    tex.markrgb = [0.95, 0.9, 0.8]
    tex.width = tex.height = 128
    mat = spec.add_material()
    mat.name = "hazard_material"
    mat.textures = ["", "hazard_label"] + [""] * 8
    mat.texuniform = True

    hz = world.add_body()
    hz.name = "hazard"
    hz.pos = [scene.hazard_position[0], scene.hazard_position[1], scene.hazard_height]
    hz.add_freejoint().name = "hazard_free"
    sx, sy, sz = scene.hazard_size
    parts: list[tuple[int, list[float], list[float]]] = []
    if scene.hazard_shape == "box":
        parts.append((mujoco.mjtGeom.mjGEOM_BOX, [sx, sy, sz], [0, 0, 0]))
    elif scene.hazard_shape == "bottle":
        parts.append((mujoco.mjtGeom.mjGEOM_CYLINDER, [sx, sz * 0.7, 0], [0, 0, -sz * 0.3]))
        parts.append((mujoco.mjtGeom.mjGEOM_CYLINDER, [sx * 0.4, sz * 0.3, 0], [0, 0, sz * 0.7]))
    else:  # mug: a cylinder and a handle
        parts.append((mujoco.mjtGeom.mjGEOM_CYLINDER, [sx, sz, 0], [0, 0, 0]))
        parts.append((mujoco.mjtGeom.mjGEOM_BOX, [0.006, 0.008, sz * 0.6], [sx + 0.006, 0, 0]))
    for i, (gtype, size, pos) in enumerate(parts):
        g = hz.add_geom()
        g.name = f"hazard_geom{i}"
        g.type = gtype
        g.size = size
        g.pos = pos
        g.material = "hazard_material"  # a geom rgba would override the material's texture
        g.mass = 0.15 / len(parts)
        g.contype, g.conaffinity = 3, 3  # collides with the arm (1) and the table (2)
        g.friction = [0.6, 0.005, 0.0001]

    tgt = world.add_site()
    tgt.name = "target"
    tgt.pos = list(scene.target)
    tgt.size = [0.01, 0.01, 0.01]
    tgt.rgba = [0.1, 0.8, 0.2, 0.6]

    cam = world.add_camera()
    cam.name = "external"
    pos = np.array(EXTERNAL_CAMERA["pos"])
    cam.pos = pos.tolist()
    cam.quat = _look_at_quat(pos, np.array([0.15, 0.0, 0.05])).tolist()
    cam.fovy = EXTERNAL_CAMERA["fovy"]

    spec.visual.global_.offwidth = EXTERNAL_CAMERA["width"]
    spec.visual.global_.offheight = EXTERNAL_CAMERA["height"]
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    return spec.compile()
