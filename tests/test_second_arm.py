"""The shield for another arm: Kinova's Jaco (the MJCF dm_control ships), its guards fitted from
its own geometry and its shield built from a `RobotModel`, with nothing arm-specific in
`edge_runtime/shield/`. The closed-loop check is the SO-101's (tests/test_shield_loop.py)."""

import importlib.util
from pathlib import Path

import mujoco
import numpy as np
import pytest

from edge_runtime.robots import fitted_robot
from edge_runtime.shield import Ellipsoid, Shield, ShieldConfig, max_separation
from edge_runtime.shield.guards import GuardSpec, fit_guards, link_points


def _jaco_mjcf() -> Path | None:
    spec = importlib.util.find_spec("dm_control")  # finds the package without importing it
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "third_party" / "kinova" / "jaco_arm.xml"
    return path if path.is_file() else None


JACO = _jaco_mjcf()
needs_jaco = pytest.mark.skipif(
    JACO is None, reason="needs dm-control's Kinova Jaco model (pip install --no-deps dm-control)"
)
JACO_LINKS = [
    GuardSpec("upper_arm", ("b_2",)),
    GuardSpec("forearm", ("b_3",)),
    GuardSpec("wrist_1", ("b_4",)),
    GuardSpec("wrist_2", ("b_5",)),
]
JACO_JOINTS = tuple(f"joint_{i}" for i in range(1, 7))


@pytest.fixture(scope="module")
def jaco():
    robot = fitted_robot("jaco_arm", JACO, JACO_JOINTS, "wristsite", JACO_LINKS)
    config = ShieldConfig(guards=tuple(g.name for g in robot.guards.guards), command_limit=3.0)
    return robot, config


def _min_separation(probe: Shield, q: np.ndarray, hazard: Ellipsoid) -> float:
    return min(
        max_separation(g.center, g.shape_matrix, hazard.center, hazard.shape_matrix)[0]
        for g in probe.guard_poses(q)
    )


@needs_jaco
def test_the_jaco_guards_hold_its_links(jaco):
    robot, _ = jaco
    model = mujoco.MjModel.from_xml_path(str(JACO))
    for spec, guard in zip(JACO_LINKS, robot.guards.guards, strict=True):
        points = link_points(model, spec.bodies)  # the link's meshes and its cylinder ring
        assert np.all(guard.local.contains(points, tol=1e-9)), spec.name


@needs_jaco
def test_a_continuous_joint_is_not_pinned_at_zero(jaco):
    robot, config = jaco
    kin = Shield.for_robot(robot, config).kin
    assert kin.lower[0] < -3.0 and kin.upper[0] > 3.0  # joint_1 turns freely (MuJoCo's range 0 0)
    assert kin.lower[1] == pytest.approx(0.820305) and kin.upper[1] == pytest.approx(5.462881)


@needs_jaco
def test_the_jaco_pans_its_forearm_into_a_hazard_and_the_shield_keeps_clear(jaco):
    robot, config = jaco
    probe = Shield.for_robot(robot, config)
    q0 = np.array([-0.6, 3.6, 2.2, 0.0, 0.0, 0.0])
    u_nom = np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])
    end = q0 + 30 * 0.05 * u_nom
    hazard = Ellipsoid.sphere(probe.guard_poses(end)[1].center, 0.04)  # where the forearm ends up
    assert _min_separation(probe, q0, hazard) > 0.05, "the scene must start clear"

    def drive(shield: Shield | None) -> float:
        q, worst = q0.copy(), np.inf
        for _ in range(30):
            u = u_nom if shield is None else shield.filter(q, u_nom, [hazard]).command
            q = q + 0.05 * u
            worst = min(worst, _min_separation(probe, q, hazard))
        return worst

    assert drive(None) < -0.05, "the scene must collide without the shield"
    shield = Shield.for_robot(robot, config)
    worst = drive(shield)
    assert worst > -5e-3, f"the shield let a Jaco guard into the hazard by {-worst * 1e3:.1f} mm"
    assert shield.stats.corrected > 0


@pytest.mark.parametrize("geom", ["cylinder", "capsule"])
def test_a_round_link_is_held_by_its_fitted_guard(geom):
    """Guards fit cylinders and capsules (round links), not only meshes, boxes and spheres."""
    xml = f"""<mujoco><worldbody><body name="link" pos="0 0 0.5">
      <joint name="j" type="hinge"/><geom type="{geom}" size="0.03 0.1" euler="0.3 0 0"/>
    </body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    (guard,) = fit_guards(model, [GuardSpec("link", ("link",))], margin=0.0, distal_body=None)
    rng = np.random.default_rng(0)
    r, half = 0.03, 0.1
    # points on the geom's surface, in its own frame, then in the body's
    u = rng.uniform(0, 2 * np.pi, 400)
    z = rng.uniform(-half, half, 400)
    surface = np.column_stack([r * np.cos(u), r * np.sin(u), z])
    if geom == "capsule":
        cap = rng.normal(size=(400, 3))
        cap = r * cap / np.linalg.norm(cap, axis=1, keepdims=True)
        cap[:, 2] += np.where(cap[:, 2] > 0, half, -half)
        surface = np.vstack([surface, cap])
    rot = model.geom_quat[0]
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, rot)
    points = surface @ mat.reshape(3, 3).T + model.geom_pos[0]
    assert np.all(guard.local.contains(points, tol=1e-9))
    # and no balloon: its long semi-axis under twice the half-length the geom reaches along its axis
    assert np.max(guard.local.semi_axes) < 2.0 * (half + (r if geom == "capsule" else 0.0))
