"""The arms the runtime ships: each one's `RobotModel` for the shield, read from `hardware`'s
descriptions. The shield package never imports `hardware`; this module is where the two meet."""

from __future__ import annotations

import os
from pathlib import Path

import mujoco

from bounded_yaml import read_yaml_mapping
from hardware.descriptions import SO101_ARM_JOINTS, SO101_EE_SITE, SO101_GUARDS_FILE, so101_mjcf

from .shield import Shield, ShieldConfig
from .shield.guards import GuardSet, GuardSpec, fit_guards
from .shield.robot import RobotModel


def load_guards(path: str | os.PathLike) -> GuardSet:
    """A guard file (`edge-runtime guards ... --write`), read within the YAML limits."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"guard file not found: {path}")
    doc = read_yaml_mapping(path, ("version", "robot", "guards"))  # a YamlInputError is a ValueError
    return GuardSet.from_document(doc, str(path))


def so101(
    guard_file: str | os.PathLike | None = None, model_path: str | os.PathLike | None = None
) -> RobotModel:
    """The SO-101: its MJCF (see `hardware.descriptions.so101_mjcf`), lerobot's joint order, the
    gripper frame and the committed guard file (or the ones given)."""
    guards = load_guards(guard_file if guard_file is not None else SO101_GUARDS_FILE)
    return RobotModel(so101_mjcf(model_path), SO101_ARM_JOINTS, SO101_EE_SITE, guards)


def so101_shield(
    config: ShieldConfig | None = None,
    guard_file: str | os.PathLike | None = None,
    model_path: str | os.PathLike | None = None,
    n_hazards: int = 1,
) -> Shield:
    """The SO-101's shield."""
    return Shield.for_robot(so101(guard_file, model_path), config, n_hazards)


def fitted_robot(
    name: str,
    mjcf: str | os.PathLike,
    joints: tuple[str, ...],
    ee_site: str,
    links: list[GuardSpec],
    margin: float = 0.005,
) -> RobotModel:
    """Another arm's `RobotModel`, its guards fitted now from its model's geometry (one per link
    spec, `margin` m over it): what the SO-101's committed guard file holds, for any MuJoCo arm."""
    path = Path(mjcf)
    model = mujoco.MjModel.from_xml_path(str(path))
    guards = fit_guards(model, links, margin, distal_body=None)
    return RobotModel(path, joints, ee_site, GuardSet(name, guards, margin=margin))
