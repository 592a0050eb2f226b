import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless software rendering; before mujoco loads

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """exp([w]x) by Rodrigues."""
    theta = np.linalg.norm(w)
    if theta < 1e-15:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx
