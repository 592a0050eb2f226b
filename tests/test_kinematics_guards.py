"""Kinematics from the MuJoCo model, command spaces, and the committed guard file."""

import mujoco
import numpy as np
import pytest
from conftest import rotvec_matrix

from edge_runtime.robots import load_guards, so101_shield
from edge_runtime.shield.command_space import EndEffectorTwistSpace
from edge_runtime.shield.guards import SO101_GUARD_SPECS, fit_guards, link_points
from edge_runtime.shield.kinematics import ArmKinematics, FramePoint
from hardware.descriptions import (
    SO101_ARM_JOINTS,
    SO101_EE_SITE,
    SO101_GUARDS_FILE,
    ModelNotFoundError,
    file_sha256,
    so101_mjcf,
)


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics(so101_mjcf(), SO101_ARM_JOINTS, SO101_EE_SITE)


@pytest.fixture(scope="module")
def guard_set():
    return load_guards(SO101_GUARDS_FILE)


def _random_q(kin, rng):
    mid, half = (kin.lower + kin.upper) / 2, (kin.upper - kin.lower) / 2
    return mid + 0.8 * half * rng.uniform(-1, 1, kin.n)


def _point(kin, frame):
    pos, rot, jac = kin.points(kin.frame_set([frame]))
    return pos[0].copy(), rot[0].copy(), jac[0].copy()


def test_point_jacobian_is_world_frame_linear_then_angular(kin, rng):
    frame = FramePoint(kin.body_id("lower_arm"), np.array([-0.07, 0.01, 0.02]), np.eye(3))
    for _ in range(5):
        q = _random_q(kin, rng)
        kin.update(q)
        p0, r0, jac = _point(kin, frame)
        qdot = rng.normal(size=kin.n)
        eps = 1e-6
        kin.update(q + eps * qdot)
        p1, r1, _ = _point(kin, frame)
        kin.update(q - eps * qdot)
        pm, rm, _ = _point(kin, frame)
        v_fd = (p1 - pm) / (2 * eps)
        # dR/dt = [w]x R  =>  [w]x = dR/dt R^T (world angular velocity).
        wx = (r1 - rm) / (2 * eps) @ r0.T
        w_fd = np.array([wx[2, 1], wx[0, 2], wx[1, 0]])
        assert np.allclose(jac[:3] @ qdot, v_fd, atol=1e-6)
        assert np.allclose(jac[3:] @ qdot, w_fd, atol=1e-6)
        kin.update(q)
        pos, _rot, jacs = kin.points(kin.frame_set([frame, frame]))
        assert np.allclose(pos[1], p0) and np.allclose(jacs[1], jac)


def test_ee_twist_space_maps_through_the_pseudoinverse(kin, rng):
    space = EndEffectorTwistSpace(damping=1e-6)
    frame = FramePoint(kin.body_id("wrist"), np.zeros(3), np.eye(3))
    q = _random_q(kin, rng)
    kin.update(q)
    j_ee = kin.end_effector()[2]
    space.prepare(j_ee)
    _, _, j_k = _point(kin, frame)
    qdot = rng.normal(size=kin.n)
    twist = j_ee @ qdot  # a realizable end-effector twist
    assert np.allclose(space.map(j_k) @ twist, j_k @ qdot, atol=1e-6)
    assert np.allclose(space.joint_velocity(twist), qdot, atol=1e-6)


def test_committed_guard_file_matches_the_installed_model(guard_set):
    assert guard_set.model_sha256 == file_sha256(so101_mjcf())
    names = [g.name for g in guard_set.guards]
    for needed in ("gripper", "wrist", "forearm_distal", "forearm_mid", "forearm_proximal"):
        assert needed in names


@pytest.mark.parametrize(
    "spec_name, guard_names",
    [
        ("gripper", ["gripper"]),
        ("wrist", ["wrist"]),
        ("forearm", ["forearm_distal", "forearm_mid", "forearm_proximal"]),
        ("upper_arm", ["upper_arm"]),
    ],
)
def test_each_guard_contains_its_link_vertices(guard_set, spec_name, guard_names):
    model = mujoco.MjModel.from_xml_path(str(so101_mjcf()))
    spec = next(s for s in SO101_GUARD_SPECS if s.name == spec_name)
    pts = link_points(model, spec.bodies, spec.sweep_joint, spec.sweep_samples)
    guards = guard_set.select(guard_names)
    inside = np.zeros(len(pts), dtype=bool)
    for g in guards:
        inside |= g.local.contains(pts, tol=1e-9)
    assert inside.all(), f"{(~inside).sum()} vertices of {spec.bodies} outside {guard_names}"


def test_forearm_segments_are_ordered_and_overlap(guard_set):
    d, m, p = guard_set.select(["forearm_distal", "forearm_mid", "forearm_proximal"])
    model = mujoco.MjModel.from_xml_path(str(so101_mjcf()))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    la = model.body("lower_arm").id
    wrist_local = (data.xpos[model.body("wrist").id] - data.xpos[la]) @ data.xmat[la].reshape(3, 3)
    dist = [np.linalg.norm(g.local.center - wrist_local) for g in (d, m, p)]
    assert dist[0] < dist[1] < dist[2]
    midpoint = (d.local.center + m.local.center) / 2
    assert d.local.contains(midpoint[None])[0] and m.local.contains(midpoint[None])[0]


def test_fit_is_reproducible_from_the_model(guard_set):
    model = mujoco.MjModel.from_xml_path(str(so101_mjcf()))
    spec = next(s for s in SO101_GUARD_SPECS if s.name == "wrist")
    fresh = fit_guards(model, [spec], margin=guard_set.margin)[0]
    stored = guard_set.select(["wrist"])[0]
    # MuJoCo 3 and 4 process the same mesh files slightly differently (up to 0.05 mm here): a tenth
    # of a millimetre is far inside the guards' 5 mm margin, and far below any hand edit.
    assert np.allclose(fresh.local.center, stored.local.center, atol=1e-4)
    assert np.allclose(np.sort(fresh.local.semi_axes), np.sort(stored.local.semi_axes), atol=1e-4)


def test_guard_file_errors(tmp_path, guard_set):
    with pytest.raises(FileNotFoundError, match="guard file not found"):
        load_guards(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("guards: [unclosed")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_guards(bad)
    bad.write_text("version: 1\nrobot: so101\n")
    with pytest.raises(ValueError, match="missing key 'guards'"):
        load_guards(bad)
    text = guard_set.to_yaml().replace("semi_axes: [", "semi_axes: [-", 1)
    bad.write_text(text)
    with pytest.raises(ValueError, match=r"guards\[0\].*semi_axes must lie in"):
        load_guards(bad)
    with pytest.raises(ValueError, match="unknown guard"):
        guard_set.select(["elbow_of_nowhere"])


def test_model_errors(tmp_path, monkeypatch):
    with pytest.raises(ModelNotFoundError, match="not found"):
        so101_mjcf(tmp_path / "nope.xml")
    monkeypatch.setenv("EDGE_RUNTIME_SO101_MJCF", str(tmp_path / "nope.xml"))
    with pytest.raises(ModelNotFoundError):
        so101_mjcf()
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ValueError, match="cannot load MuJoCo model"):
        ArmKinematics(broken, SO101_ARM_JOINTS, SO101_EE_SITE)
    with pytest.raises(ValueError, match="joint 'elbow' not found"):
        monkeypatch.delenv("EDGE_RUNTIME_SO101_MJCF")
        ArmKinematics(so101_mjcf(), ["elbow"], SO101_EE_SITE)


def test_guard_poses_follow_the_links():
    shield = so101_shield()
    q = np.zeros(5)
    before = shield.guard_poses(q)
    q2 = q.copy()
    q2[0] = 0.5  # shoulder pan turns every guard about the pan joint's world axis
    after = shield.guard_poses(q2)
    kin = shield.kin
    jid = kin.model.joint("shoulder_pan").id
    anchor, axis = kin.data.xanchor[jid].copy(), kin.data.xaxis[jid].copy()
    rot = rotvec_matrix(axis * 0.5)
    for b, a in zip(before, after, strict=True):
        assert np.allclose(a.center - anchor, rot @ (b.center - anchor), atol=1e-9)
        assert np.allclose(a.rotation, rot @ b.rotation, atol=1e-9)
