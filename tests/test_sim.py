"""The simulated world, hazard motion, episodes and the `evaluate` command."""

import numpy as np
import pytest

from edge_runtime.bench.scenes import make_episode
from edge_runtime.loop.episode import EpisodeOutcome
from hardware.arm import ARM_KEYS, Arm
from hardware.sim.arm import SimSO101Arm
from hardware.sim.motion import CONDITIONS, SPEED, HazardMotion
from hardware.sim.scene import SceneSpec
from hardware.sim.world import SimWorld
from profiling.episodes import run_episode
from profiling.evaluate import aggregate, holm, main, min_p, permutation_p


@pytest.mark.parametrize("condition", CONDITIONS)
def test_hazard_follows_its_command_without_contact(condition):
    start = np.array([0.25, 0.15, 0.04])
    motion = HazardMotion(condition, start, np.array([1.0, 0.0]))  # away from the arm
    world = SimWorld(SceneSpec(hazard_position=(0.25, 0.15)), motion)
    world.reset(np.array([0.0, -1.5, 1.5, 0.5, 0.0]))  # folded arm, far from the hazard
    worst = 0.0
    for _ in range(160):
        world.step(world.arm_q(), None, 0.05)
        worst = max(worst, float(np.abs(world.hazard_position() - world.commanded_hazard_position()).max()))
    assert not world.touched
    assert worst < 2e-4


def test_motion_conditions_have_the_specified_geometry():
    start, d = np.zeros(3), np.array([1.0, 0.0])
    esc = HazardMotion("escape150", start, d)
    assert np.allclose(esc.position(1.0), [SPEED, 0, 0]) and np.allclose(esc.position(10.0), [0.15, 0, 0])
    assert np.allclose(esc.velocity(10.0), 0)
    sh = HazardMotion("shuttle300", start, d)
    assert np.allclose(sh.position(6.0), [0.3, 0, 0]) and np.allclose(sh.position(12.0), 0, atol=1e-12)
    orb = HazardMotion("orbit25", start, d)
    radii = [np.linalg.norm(orb.position(t)[:2] - [0.025, 0]) for t in np.linspace(0, 5, 20)]
    assert np.allclose(radii, 0.025)
    assert np.allclose([np.linalg.norm(orb.velocity(t)) for t in (0.3, 2.0)], SPEED)
    with pytest.raises(ValueError, match="unknown condition"):
        HazardMotion("teleport", start, d)


def test_pushed_hazard_counts_as_collision():
    """A scripted push: drive the arm through a stationary hazard; displacement flags it."""
    r = run_episode(0, 0, "stationary", "unshielded")
    assert r.contact and r.collision and r.peak_displacement_mm > 1.0


def test_sim_arm_speaks_lerobot_keys_and_advances_sim_time():
    world = SimWorld(SceneSpec())
    world.reset(np.zeros(5))
    with SimSO101Arm(world) as arm:
        assert isinstance(arm, Arm)
        obs = arm.get_observation()
        assert set(ARM_KEYS) <= set(obs) and "gripper.pos" in obs
        t0 = world.time
        arm.send_action({"shoulder_pan.pos": 10.0})
        assert np.isclose(world.time - t0, 0.05)
        for _ in range(20):
            arm.send_action({"shoulder_pan.pos": 10.0})
        assert abs(arm.get_observation()["shoulder_pan.pos"] - 10.0) < 1.0
        with pytest.raises(ValueError, match="not finite"):
            arm.send_action({"elbow_flex.pos": float("nan")})
    with pytest.raises(RuntimeError, match="not connected"):
        arm.get_observation()


def test_episode_keys_are_deterministic():
    a, b = make_episode(3, 5), make_episode(3, 5)
    assert np.array_equal(a.q_start, b.q_start) and a.scene is b.scene and a.approach == b.approach
    assert make_episode(3, 5).scene == make_episode(3, 4).scene  # same scene, other start
    assert not np.array_equal(make_episode(3, 5).q_start, make_episode(3, 4).q_start)
    r1 = run_episode(3, 5, "escape50", "multilink-oracle")
    r2 = run_episode(3, 5, "escape50", "multilink-oracle")
    assert (r1.collision, r1.success, r1.peak_displacement_mm) == (
        r2.collision,
        r2.success,
        r2.peak_displacement_mm,
    )


def _outcome(key, scene, collision, success, config="unshielded", kind="gripper"):
    return EpisodeOutcome(
        key,
        scene,
        "stationary",
        config,
        collision,
        True,
        success,
        1.0 if success else None,
        False,
        5.0,
        0.0,
        0,
        0,
        160,
        {"type": kind, "approach": "head-on"},
    )


def test_metrics_arithmetic_and_statistics():
    rs = [_outcome(k, k // 2, k % 2 == 0, True) for k in range(4)]
    feasible = {(k, "stationary"): {"guard": k < 2, "real": True} for k in range(4)}
    s = aggregate(rs, ["stationary"], ["unshielded"], feasible)["unshielded"]
    assert s["stationary"]["collision"] == 50.0 and s["stationary"]["safe_success"] == 50.0
    assert s["mean"]["success"] == 100.0 and s["stationary"]["episodes"] == 4
    assert s["stationary"]["scenes"] == 2 and s["stationary"]["feasible"]["episodes"] == 2
    assert s["stationary"]["feasible"]["collision"] == 50.0
    assert s["by_type"]["gripper"]["collision"] == 50.0
    rng = np.random.default_rng(0)
    assert permutation_p(np.array([1.0, 1.0, 1.0, 1.0, 1.0]), rng) == pytest.approx(2 / 32)
    assert permutation_p(np.array([1.0, -1.0]), rng) == 1.0
    assert permutation_p(np.ones(20), rng) == pytest.approx(1 / 20001)  # random flips: never 0
    assert min_p(5) == pytest.approx(2 / 32) and min_p(6) < 0.05 < min_p(5)
    adj = holm({"a": 0.01, "b": 0.04, "c": 0.03})
    assert adj == {"a": 0.03, "c": 0.06, "b": 0.06}


@pytest.mark.parametrize(
    "args, message",
    [
        (["--conditions", "teleport"], "unknown condition"),
        (["--configs", "magic"], "unknown configuration"),
        (["--episodes", "0"], "at least 1"),
    ],
)
def test_evaluate_bad_arguments(args, message, capsys):
    assert main(args) == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_json(tmp_path):
    out = tmp_path / "r.json"
    assert (
        main(
            [
                "--conditions",
                "stationary",
                "--configs",
                "unshielded,ee-oracle",
                "--episodes",
                "2",
                "--workers",
                "1",
                "--json",
                str(out),
                "--log-dir",
                str(tmp_path / "logs"),
            ]
        )
        == 0
    )
    import json

    doc = json.loads(out.read_text())
    entry = doc["results"]["unshielded"]["stationary"]
    assert set(entry) >= {
        "collision",
        "contact",
        "success",
        "safe_success",
        "episodes",
        "stalled",
        "time_to_success_s",
        "feasible",
    }
    assert "mean" in doc["results"]["ee-oracle"]
    assert doc["scenes"] == 1 and len(doc["scene_entries"]) == 1
    scene = doc["scene_entries"][0]
    assert scene["type"] == "gripper" and set(scene["episodes"]) == {"0", "1"}
    flags = scene["episodes"]["0"]["conditions"]["stationary"]
    assert set(flags["feasible"]) == {"real", "guard", "method"}
    assert set(flags["outcomes"]) == {"unshielded", "ee-oracle"}
    logs = sorted((tmp_path / "logs").iterdir())
    assert len(logs) == 4
    log = json.loads(logs[0].read_text())
    horizon = make_episode(0, 0).horizon_steps
    assert 0 < len(log["true"]) == len(log["commanded"]) == len(log["targets"]) <= horizon


def test_rendering_rgb_depth_segmentation():
    from hardware.camera import RGBDCamera
    from hardware.sim.camera import SimRGBDCamera

    world = SimWorld(SceneSpec(hazard_position=(0.25, 0.0)))
    world.reset(np.zeros(5))
    with SimRGBDCamera(world) as cam:
        assert isinstance(cam, RGBDCamera)
        frame = cam.read()
        seg = cam.read_segmentation()
    rgb, depth = frame.color, frame.depth
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    hazard_geoms = [g for g in range(world.model.ngeom) if world.model.geom_bodyid[g] == world.hazard_body]
    mask = np.isin(seg, hazard_geoms)
    assert mask.sum() > 100, "the hazard must be visible from the external camera"
    cam = world.data.cam_xpos[world.model.camera("external").id]
    dist = np.linalg.norm(cam - world.hazard_position())
    # Depth is metres along the optical axis: at most the Euclidean distance to the center, and close to it.
    assert 0.5 * dist < np.median(depth[mask]) < 1.05 * dist


def test_the_segmentation_renderer_renders_on_its_own_thread_for_any_caller():
    """Real time's re-detections read segmentation from a renderer made before the loop starts, on
    a thread of its own: the same image as a camera in the caller's thread, asked from any thread,
    and its thread ends with it."""
    import threading

    from hardware.sim.camera import SegmentationRenderer, SimRGBDCamera

    world = SimWorld(SceneSpec(hazard_position=(0.25, 0.0)))
    world.reset(np.zeros(5))
    with SimRGBDCamera(world) as cam:
        expected = cam.read_segmentation()
    seg = SegmentationRenderer(world)
    try:
        names = {t.name for t in threading.enumerate()}
        assert any(n.startswith("sim-segmentation") for n in names)
        got: list = []
        caller = threading.Thread(target=lambda: got.append(seg.read_segmentation()))
        caller.start()
        caller.join(60)
        np.testing.assert_array_equal(got[0], expected)
        np.testing.assert_array_equal(seg.read_segmentation(), expected)
    finally:
        seg.close()
    assert not any(t.name.startswith("sim-segmentation") for t in threading.enumerate())
