"""Forward kinematics and world Jacobians from a MuJoCo model, without stepping physics."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class FramePoint:
    """A point rigidly attached to a body: where to evaluate position and Jacobian."""

    body_id: int
    offset: np.ndarray  # in the body frame
    rotation: np.ndarray  # a body-frame orientation to carry along (e.g. an ellipsoid's axes)


class FrameSet:
    """K body-attached frames evaluated together into preallocated buffers (control path)."""

    def __init__(self, frames: Sequence[FramePoint], nv: int, dofs: np.ndarray) -> None:
        self.body_ids = np.array([f.body_id for f in frames], dtype=int)
        self.offsets = np.array([f.offset for f in frames], dtype=float)
        self.rotations = np.array([f.rotation for f in frames], dtype=float)
        k = len(frames)
        self._jac_full = np.zeros((k, 6, nv))
        self._dofs = dofs
        lo = int(dofs[0])
        contiguous = np.array_equal(dofs, np.arange(lo, lo + len(dofs)))
        self._dof_slice = slice(lo, lo + len(dofs)) if contiguous else None


def kinematic_model(path: str | os.PathLike) -> mujoco.MjModel:
    """The model's bodies, joints and sites without its meshes: the same kinematics, ~4 MB
    instead of ~60 MB, and no mesh processing at load."""
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        for geom in list(spec.geoms):
            if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
                spec.delete(geom)
        for mesh in list(spec.meshes):
            spec.delete(mesh)
        # A body whose mass came from its mesh geoms has none left; the kinematics never read it
        spec.compiler.boundmass = max(spec.compiler.boundmass, 1e-6)
        spec.compiler.boundinertia = max(spec.compiler.boundinertia, 1e-12)
        return spec.compile()
    except Exception as exc:  # MuJoCo raises ValueError with the parser's message
        raise ValueError(f"cannot load MuJoCo model {path}: {exc}") from None


class ArmKinematics:
    """Positions, orientations and 6 x n Jacobians ([linear; angular], world frame).

    Columns follow `joints` (the commanded joints, in order). One MjData is owned by the
    instance; call `update(q)` once per control step, then query frames.
    """

    def __init__(
        self,
        model: mujoco.MjModel | str | os.PathLike,
        joints: Sequence[str],
        ee_site: str,
    ) -> None:
        self.model = model if isinstance(model, mujoco.MjModel) else kinematic_model(model)
        self.data = mujoco.MjData(self.model)
        self.joint_names = tuple(joints)
        self.qpos_adr = np.empty(len(joints), dtype=int)  # each joint's qpos index in the model
        self._dof_adr = np.empty(len(joints), dtype=int)
        for i, name in enumerate(joints):
            jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"joint {name!r} not found in the MuJoCo model")
            if int(self.model.jnt_type[jid]) not in (
                int(mujoco.mjtJoint.mjJNT_HINGE),
                int(mujoco.mjtJoint.mjJNT_SLIDE),
            ):
                raise ValueError(f"joint {name!r} must be a hinge or slide joint")
            self.qpos_adr[i] = self.model.jnt_qposadr[jid]
            self._dof_adr[i] = self.model.jnt_dofadr[jid]
        # an unlimited joint (a continuous one: MuJoCo keeps range 0 0) has a full turn either way
        ids = [self._jid(n) for n in joints]
        limited = np.array([bool(self.model.jnt_limited[j]) for j in ids])
        ranges = np.array([self.model.jnt_range[j] for j in ids], dtype=float).reshape(len(ids), 2)
        self.lower = np.where(limited, ranges[:, 0], -2 * np.pi)
        self.upper = np.where(limited, ranges[:, 1], 2 * np.pi)
        self.ee_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, ee_site)
        if self.ee_site < 0:
            raise ValueError(f"end-effector site {ee_site!r} not found in the MuJoCo model")
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))

    def _jid(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)

    @property
    def n(self) -> int:
        return len(self.joint_names)

    def body_id(self, name: str) -> int:
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            raise ValueError(f"body {name!r} not found in the MuJoCo model")
        return bid

    def update(self, q: np.ndarray) -> None:
        """Set the commanded joints and run forward kinematics."""
        self.data.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    def frame_set(self, frames: Sequence[FramePoint]) -> FrameSet:
        return FrameSet(frames, self.model.nv, self._dof_adr)

    def points(self, fs: FrameSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World positions (K, 3), rotations (K, 3, 3), Jacobians (K, 6, n)."""
        xmat = self.data.xmat[fs.body_ids].reshape(-1, 3, 3)
        pos = self.data.xpos[fs.body_ids] + np.matvec(xmat, fs.offsets)
        full = fs._jac_full
        for k in range(len(fs.body_ids)):
            mujoco.mj_jac(self.model, self.data, full[k, :3], full[k, 3:], pos[k], fs.body_ids[k])
        jac = full[:, :, fs._dof_slice] if fs._dof_slice is not None else full[:, :, fs._dofs]
        return pos, xmat @ fs.rotations, jac

    def end_effector(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World position, rotation and 6 x n Jacobian of the end-effector site."""
        sid = self.ee_site
        pos = self.data.site_xpos[sid].copy()
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, sid)
        jac = np.vstack((self._jacp[:, self._dof_adr], self._jacr[:, self._dof_adr]))
        return pos, self.data.site_xmat[sid].reshape(3, 3).copy(), jac
