"""Ellipsoids E = {y : |A^-1 (y - p)| <= 1} with A = R diag(q) R^T."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

# What an ellipsoid near a tabletop arm can be: anything past these is a broken estimate, and
# would overflow the barrier's arithmetic (a centre at 1e200 m makes h = inf - inf = NaN).
MAX_EXTENT_M = 100.0  # |centre coordinate| and semi-axis
MIN_SEMI_AXIS_M = 1e-6


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


def _as_vector3(value, what: str) -> np.ndarray:
    arr = np.array(value, dtype=float)  # a copy: the caller's array stays the caller's
    if arr.shape != (3,):
        raise ValueError(f"{what} must have shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr.tolist()}")
    return arr


def _as_rotation(value, what: str) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (3, 3):
        raise ValueError(f"{what} must have shape (3, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite")
    if not np.allclose(arr.T @ arr, np.eye(3), atol=1e-6) or np.linalg.det(arr) < 0:
        raise ValueError(f"{what} must be a proper rotation matrix (R^T R = I, det R = +1)")
    return arr


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid by center, rotation (columns are the principal axes) and semi-axes.

    Validated once, then immutable: the arrays are read-only copies, so nothing written later
    (a NaN from a broken estimate) can bypass the checks."""

    center: np.ndarray
    rotation: np.ndarray
    semi_axes: np.ndarray

    def __post_init__(self) -> None:
        center = _as_vector3(self.center, "ellipsoid center")
        if np.any(np.abs(center) > MAX_EXTENT_M):
            raise ValueError(f"ellipsoid center {center.tolist()} is beyond {MAX_EXTENT_M} m")
        axes = _as_vector3(self.semi_axes, "ellipsoid semi_axes")
        if np.any(axes < MIN_SEMI_AXIS_M) or np.any(axes > MAX_EXTENT_M):
            raise ValueError(
                f"ellipsoid semi_axes must lie in [{MIN_SEMI_AXIS_M}, {MAX_EXTENT_M}] m, got {axes.tolist()}"
            )
        object.__setattr__(self, "center", _frozen(center))
        object.__setattr__(self, "rotation", _frozen(_as_rotation(self.rotation, "ellipsoid rotation")))
        object.__setattr__(self, "semi_axes", _frozen(axes))

    @classmethod
    def sphere(cls, center, radius: float) -> Ellipsoid:
        return cls(center, np.eye(3), np.full(3, float(radius)))

    @cached_property
    def shape_matrix(self) -> np.ndarray:
        """A = R diag(q) R^T (symmetric positive definite); computed once, read-only."""
        return _frozen((self.rotation * self.semi_axes) @ self.rotation.T)

    @cached_property
    def inverse_shape_matrix(self) -> np.ndarray:
        return _frozen((self.rotation / self.semi_axes) @ self.rotation.T)

    @property
    def volume(self) -> float:
        return float(4.0 / 3.0 * np.pi * np.prod(self.semi_axes))

    def normalized(self, points: np.ndarray) -> np.ndarray:
        """Map world points to normalized coordinates A^-1 (y - p); norm <= 1 means inside."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        return ((pts - self.center) @ self.rotation) / self.semi_axes

    def contains(self, points: np.ndarray, tol: float = 0.0) -> np.ndarray:
        return np.linalg.norm(self.normalized(points), axis=1) <= 1.0 + tol

    def surface_points(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """Points on the surface, uniform in the normalized sphere (for sampled distances)."""
        rng = np.random.default_rng(0) if rng is None else rng
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return self.center + (u * self.semi_axes) @ self.rotation.T

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> Ellipsoid:
        """The ellipsoid under y -> rotation @ y + translation (e.g. link frame -> world)."""
        rot = np.asarray(rotation, dtype=float)
        return Ellipsoid(
            rot @ self.center + np.asarray(translation, dtype=float),
            rot @ self.rotation,
            self.semi_axes,
        )

    def inflated(self, margin: float) -> Ellipsoid:
        """Every semi-axis grown by `margin` metres (contains the original)."""
        if margin < 0:
            raise ValueError(f"margin must be non-negative, got {margin}")
        return Ellipsoid(self.center, self.rotation, self.semi_axes + margin)

    def to_dict(self) -> dict:
        return {
            "center": [float(v) for v in self.center],
            "rotation": [[float(v) for v in row] for row in self.rotation],
            "semi_axes": [float(v) for v in self.semi_axes],
        }

    @classmethod
    def from_dict(cls, data: dict, where: str = "ellipsoid") -> Ellipsoid:
        missing = {"center", "rotation", "semi_axes"} - set(data)
        if missing:
            raise ValueError(f"{where}: missing keys {sorted(missing)}")
        try:
            return cls(data["center"], data["rotation"], data["semi_axes"])
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


def proper_rotation(basis: np.ndarray) -> np.ndarray:
    """Flip the last column of an orthonormal basis if needed so that det = +1."""
    out = np.array(basis, dtype=float)
    if np.linalg.det(out) < 0:
        out[:, -1] *= -1.0
    return out
