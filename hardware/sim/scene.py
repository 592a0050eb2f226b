"""Scene description and MJCF assembly: the SO-101 on a table with a hazard object, and
optionally more, still ones.

The hazard is a free body. Until the robot first touches it, it is carried exactly along its
commanded trajectory (like a hand-held object); from the first robot contact on it is released
to physics (gravity, the table, the arm), so that only the robot can displace it from its command.
Still hazards (`SceneSpec.still`) are free bodies resting on the table from the start. Hazards
collide with the arm and the table, never with each other: the carried one passes through a still
one rather than shove it, so a displaced still hazard is always the robot's doing.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hardware.descriptions import so101_mjcf

HAZARD_SHAPES = ("box", "bottle", "mug")
# Fixed external RGB-D camera: D455-like color intrinsics at 640x480 (fovy ~ 58 degrees).
EXTERNAL_CAMERA = {"pos": (0.55, -0.45, 0.45), "width": 640, "height": 480, "fovy": 58.0}


# Collision bits: the arm's geoms are contype 1 / conaffinity 1 in the SO-101 description.
_TABLE_BITS = (6, 6)  # table: meets both kinds of hazard, not the arm
_HAZARD_BITS = (2, 3)  # the carried hazard: the arm (1) and the table (2)
_STILL_BITS = (4, 5)  # a still hazard: the arm (1) and the table (4); never the carried hazard


@dataclass(frozen=True)
class StillHazard:
    """A hazard that rests where it was put (shape, half extents in m, x and y on the table)."""

    shape: str
    size: tuple[float, float, float]
    position: tuple[float, float]

    def __post_init__(self) -> None:
        _check_shape(self.shape, self.size, "still hazard")


def _check_shape(shape: str, size: tuple[float, float, float], what: str) -> None:
    if shape not in HAZARD_SHAPES:
        raise ValueError(f"{what} shape {shape!r} unknown; choose one of {HAZARD_SHAPES}")
    if len(size) != 3 or any(s <= 0 for s in size):
        raise ValueError(f"{what} size must be three positive half extents, got {size}")


@dataclass(frozen=True)
class SceneSpec:
    hazard_shape: str = "box"
    hazard_size: tuple[float, float, float] = (0.025, 0.025, 0.04)  # half extents (m)
    hazard_position: tuple[float, float] = (0.2, 0.0)  # x, y on the table
    target: tuple[float, float, float] = (0.2, 0.1, 0.1)  # the goal marker (a site: seen, never touched)
    still: tuple[StillHazard, ...] = ()  # further hazards, bodies "hazard1", "hazard2", ...

    def __post_init__(self) -> None:
        _check_shape(self.hazard_shape, self.hazard_size, "hazard")

    @property
    def n_hazards(self) -> int:
        return 1 + len(self.still)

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
    table.contype, table.conaffinity = _TABLE_BITS  # the hazards rest on it; the arm does not collide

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

    _add_hazard_body(
        world, "hazard", scene.hazard_shape, scene.hazard_size, scene.hazard_position, _HAZARD_BITS
    )
    for i, still in enumerate(scene.still, start=1):
        _add_hazard_body(world, f"hazard{i}", still.shape, still.size, still.position, _STILL_BITS)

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


def _add_hazard_body(world, name: str, shape: str, size, position, bits: tuple[int, int]) -> None:
    """A free body named `name` (joint `name`_free, geoms `name`_geom<i>) standing on the table."""
    hz = world.add_body()
    hz.name = name
    hz.pos = [position[0], position[1], size[2]]
    hz.add_freejoint().name = f"{name}_free"
    sx, sy, sz = size
    parts: list[tuple[int, list[float], list[float]]] = []
    if shape == "box":
        parts.append((mujoco.mjtGeom.mjGEOM_BOX, [sx, sy, sz], [0, 0, 0]))
    elif shape == "bottle":
        parts.append((mujoco.mjtGeom.mjGEOM_CYLINDER, [sx, sz * 0.7, 0], [0, 0, -sz * 0.3]))
        parts.append((mujoco.mjtGeom.mjGEOM_CYLINDER, [sx * 0.4, sz * 0.3, 0], [0, 0, sz * 0.7]))
    else:  # mug: a cylinder and a handle
        parts.append((mujoco.mjtGeom.mjGEOM_CYLINDER, [sx, sz, 0], [0, 0, 0]))
        parts.append((mujoco.mjtGeom.mjGEOM_BOX, [0.006, 0.008, sz * 0.6], [sx + 0.006, 0, 0]))
    for i, (gtype, gsize, pos) in enumerate(parts):
        g = hz.add_geom()
        g.name = f"{name}_geom{i}"
        g.type = gtype
        g.size = gsize
        g.pos = pos
        g.material = "hazard_material"  # a geom rgba would override the material's texture
        g.mass = 0.15 / len(parts)
        g.contype, g.conaffinity = bits
        g.friction = [0.6, 0.005, 0.0001]
