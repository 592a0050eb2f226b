import os
import subprocess

os.environ.setdefault("MUJOCO_GL", "egl")  # headless software rendering; before mujoco loads
if "EDGE_RUNTIME_CACHE" not in os.environ:  # the tests' scenes in a folder of their own, not ~/.cache
    import atexit
    import shutil
    import tempfile

    os.environ["EDGE_RUNTIME_CACHE"] = tempfile.mkdtemp(prefix="edge-runtime-test-cache-")
    atexit.register(shutil.rmtree, os.environ["EDGE_RUNTIME_CACHE"], ignore_errors=True)

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation matrix."""
    return Rotation.random(random_state=rng).as_matrix()


@pytest.fixture
def spawn():
    """`subprocess.Popen` whose children are killed when the test ends, passed or failed."""
    children: list[subprocess.Popen] = []

    def start(*args, **kwargs) -> subprocess.Popen:
        child = subprocess.Popen(*args, **kwargs)
        children.append(child)
        return child

    yield start
    for child in children:
        if child.poll() is None:
            child.kill()
        child.wait(timeout=30)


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
