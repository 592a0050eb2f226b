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


def require_lerobot_async() -> None:
    """Skip unless lerobot's async inference (and grpc) import here: lerobot 0.6 on Python 3.12."""
    try:
        import grpc  # noqa: F401
        from lerobot.async_inference import helpers  # noqa: F401  (policy_server would set up logging)
    except Exception as exc:  # ImportError, or a torchvision that does not match torch
        pytest.skip(f"lerobot's async inference is not importable here: {type(exc).__name__}: {exc}")


@pytest.fixture(scope="session")
def tiny_act(tmp_path_factory):
    """A random-weight lerobot ACT for the SO-101 (chunks of 20), saved with lerobot's own writer."""
    import sys
    from pathlib import Path

    require_lerobot_async()
    out = tmp_path_factory.mktemp("tiny-act")
    script = Path(__file__).resolve().parents[1] / "scripts" / "lerobot_tiny_policy.py"
    subprocess.run([sys.executable, str(script), "--out", str(out), "--chunk", "20"], check=True, timeout=300)
    return out
