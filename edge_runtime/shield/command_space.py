"""Command spaces: how the command u maps to the twist of each guarded ellipsoid (G_k)."""

from __future__ import annotations

import numpy as np


class JointVelocitySpace:
    """u = joint velocities (rad/s); G_k = J_k. SO-101 policies command joint positions,
    so a target q* becomes u = (q* - q) / dt and the filtered u becomes q + dt u."""

    name = "joint-velocity"

    def __init__(self, n_joints: int) -> None:
        self.n = n_joints

    def prepare(self, ee_jacobian: np.ndarray) -> None:
        """Nothing to precompute: the command is already in joint space."""

    def map(self, jacobian: np.ndarray) -> np.ndarray:
        """G_k for stacked Jacobians (K, 6, n): the Jacobians themselves."""
        return jacobian

    def joint_velocity(self, u: np.ndarray) -> np.ndarray:
        return u


class EndEffectorTwistSpace:
    """u = end-effector twist [v; w] (world frame, at the end-effector site);
    G_k = J_k J_ee^+ with the damped pseudoinverse V diag(s / (s^2 + lambda^2)) U^T
    (= J^T (J J^T + lambda^2 I)^-1, computed by SVD: J J^T is singular for a 5-joint arm)."""

    name = "ee-twist"
    n = 6

    def __init__(self, damping: float = 1e-3) -> None:
        if damping < 0:
            raise ValueError(f"pseudoinverse damping must be non-negative, got {damping}")
        self.damping = damping
        self._pinv: np.ndarray | None = None

    def prepare(self, ee_jacobian: np.ndarray) -> None:
        u, s, vt = np.linalg.svd(ee_jacobian, full_matrices=False)
        self._pinv = (vt.T * (s / (s**2 + self.damping**2))) @ u.T

    def map(self, jacobian: np.ndarray) -> np.ndarray:
        """G_k = J_k J_ee^+ for stacked Jacobians (K, 6, n) -> (K, 6, 6)."""
        if self._pinv is None:
            raise RuntimeError("EndEffectorTwistSpace.prepare() must run before map()")
        return jacobian @ self._pinv

    def joint_velocity(self, u: np.ndarray) -> np.ndarray:
        if self._pinv is None:
            raise RuntimeError("EndEffectorTwistSpace.prepare() must run before joint_velocity()")
        return self._pinv @ u
