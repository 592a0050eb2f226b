"""The one episode driver: run and evaluate agree, stored paths are real, the shield holds and recovers."""

import json

import numpy as np
import pytest

from edge_runtime.app.cli import main as cli_main
from edge_runtime.bench.feasibility import execute_path, find_path
from edge_runtime.bench.scenes import make_episode
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.loop.recovery import StallRecovery
from edge_runtime.loop.recovery_config import RecoveryConfig
from edge_runtime.policy.worker import ChunkSchedule
from edge_runtime.robots import so101_shield
from edge_runtime.shield import Ellipsoid, ShieldConfig, max_separation
from edge_runtime.shield.hazard_input import HazardInput
from hardware.sim.motion import CONDITIONS
from profiling.episodes import run_episode

pytestmark = pytest.mark.slow  # minutes of export, install or real-time runs


def test_run_and_evaluate_send_identical_commands(tmp_path):
    """`edge-runtime run --no-realtime`'s first episode is evaluate's `deployed` on key 0."""
    code = cli_main(["run", "--episodes", "1", "--no-realtime", "--no-server", "--log-dir", str(tmp_path)])
    assert code == 0
    (run_dir,) = tmp_path.iterdir()  # runs/<run-id>/
    run_log = json.loads((run_dir / "episode_0000.json").read_text())
    bench = run_episode(0, 0, CONDITIONS[0], "deployed", keep_log=True)
    assert len(run_log["targets"]) == len(bench.log["targets"]) <= make_episode(0, 0).horizon_steps
    assert np.array_equal(np.array(run_log["targets"]), np.array(bench.log["targets"]))
    assert run_log["collision"] == bench.collision and run_log["success"] == bench.success
    # what each step did: the policy's command or which part of a recovery
    assert run_log["phase"] == bench.log["phase"] and len(bench.log["phase"]) == len(bench.log["targets"])
    assert set(bench.log["phase"]) <= {"policy", "planning", "waiting", "following"}


@pytest.mark.parametrize("condition", ["stationary", "orbit25", "escape300"])
def test_every_feasible_episode_has_a_stored_path_that_is_clear_and_reaches_the_goal(condition):
    """Every scene type and both placements (keys 0-10 of seed 5): re-execute each stored path."""
    flags = []
    for key in range(0, 12, 2):
        ep = make_episode(5, key)
        f = find_path(ep, condition)
        flags.append(f.guard)
        assert f.guard <= f.real  # guard-feasible implies feasible for the robot's own geometry
        if f.real:
            assert f.path.shape == (ep.horizon_steps, 5)
            clear, reached = execute_path(ep, condition, f.path)
            assert clear and reached, (key, f.method)
        else:
            assert f.path is None and f.method == "none"
    assert any(flags)


def test_scenes_cover_every_type_placement_and_approach_and_move_nothing_into_the_base():
    from edge_runtime.bench.scenes import APPROACHES, CLEARANCE_RANGE, PLACEMENTS, SCENE_TYPES

    eps = [make_episode(5, key) for key in range(0, 24, 2)]
    assert [e.scene.clear for e in eps[:6]] == [False, False, True] * 2  # every third is clear
    blocked = [e for e in eps if not e.scene.clear]
    assert [e.scene.kind for e in blocked[:3]] == list(SCENE_TYPES)
    for e in eps:
        if e.scene.clear:  # beside the gripper's sweep, missed by 1 to 5 cm, moving along it
            assert CLEARANCE_RANGE[0] <= e.scene.clearance <= CLEARANCE_RANGE[1]
            assert e.scene.kind == "gripper" and e.approach in ("head-on", "receding")
    assert {e.scene.placement for e in eps} == set(PLACEMENTS)
    assert all(e.scene.placement == "beside" for e in eps if e.scene.kind == "upper_arm")
    assert {e.approach for e in eps} <= set(APPROACHES) and len({e.approach for e in eps}) >= 3
    for e in eps:
        start = np.array(e.scene.spec.hazard_position)
        d = e.motion_dir
        assert abs(np.linalg.norm(d) - 1.0) < 1e-9
        if e.approach in ("lateral", "crossing"):
            assert d @ start > 0  # radially outward: never carried into the base


def test_the_rendered_goal_marker_stands_where_the_episode_succeeds():
    """The scene's `target` site is the episode's goal (the end effector at q_goal), not a fixed
    point: a policy that reads the image sees where it must go."""
    from edge_runtime.bench.scenes import end_effector_position
    from hardware.sim.scene import build_model

    goals = []
    for key in (0, 4):
        ep = make_episode(5, key)
        site = build_model(ep.scene.spec).site("target").pos
        np.testing.assert_allclose(site, end_effector_position(ep.q_goal), atol=1e-9)
        goals.append(site.copy())
    assert np.linalg.norm(goals[0] - goals[1]) > 0.01  # each episode its own goal


def _drive_into_sphere(hazard_velocity: bool, speed_hazard: float, margin: float = 0.0):
    """Kinematic closed loop: the gripper driven at 0.2 m/s into a 30 mm sphere (q += dt u)."""
    shield = so101_shield(ShieldConfig(command_space="joint-velocity", hazard_velocity=hazard_velocity))
    q = np.array([0.0, 0.3, 0.3, 0.6, 0.0])
    shield.kin.update(q)
    ee, _, jac = shield.kin.end_effector()
    toward = np.array([0.0, 1.0, 0.0])
    center = ee + 0.09 * toward
    v_o = -speed_hazard * toward
    worst = np.inf
    for _ in range(200):
        shield.kin.update(q)
        _, _, jac = shield.kin.end_effector()
        u_nom = np.linalg.pinv(jac[:3]) @ (0.2 * toward)
        hazard = Ellipsoid.sphere(center, 0.03)
        r = shield.filter(q, u_nom, [HazardInput(hazard, v_o, margin)])
        q = q + shield.config.dt * r.command
        center = center + shield.config.dt * v_o
        for g in shield.guard_poses(q):
            worst = min(worst, max_separation(g.center, g.shape_matrix, center, 0.03 * np.eye(3))[0])
    return worst


def test_no_penetration_of_a_static_sphere():
    assert _drive_into_sphere(False, 0.0) >= -1e-4


def test_no_penetration_of_an_approaching_sphere_with_the_velocity_term():
    assert _drive_into_sphere(True, 0.1) >= -1e-4


def test_the_margin_keeps_that_much_distance():
    assert _drive_into_sphere(False, 0.0, margin=0.02) >= 0.02 - 1e-4


def test_estimate_ages_and_extrapolates():
    ell = Ellipsoid.sphere([0.2, 0.0, 0.05], 0.03)
    est = HazardEstimate(ell, np.array([0.05, 0.0, 0.0]), radius=0.01, growth_mps=0.05, max_radius=0.03)
    later = est.at(0.2, extrapolate=True)
    assert np.allclose(later.ellipsoid.center, [0.21, 0.0, 0.05])
    assert later.radius == pytest.approx(0.02)
    assert est.at(5.0, extrapolate=False).radius == pytest.approx(0.26)  # grown, never capped
    assert est.at(5.0, extrapolate=False).too_uncertain and not later.too_uncertain
    assert np.allclose(est.at(0.2, extrapolate=False).ellipsoid.center, ell.center)


def test_stall_detection_and_detour_plan():
    rec = StallRecovery(RecoveryConfig(enabled=True, stall_steps=3), 5, 0.05)
    q = np.array([0.5, 0.4, 0.6, 0.3, 0.0])
    nominal = q + np.array([-0.04, 0.0, 0.0, 0.0, 0.0])  # turning toward negative pan
    assert not rec.observe(q, nominal, nominal, True)  # full progress is no stall
    stalled = [rec.observe(q, nominal, q + 0.1 * (nominal - q), True) for _ in range(3)]
    assert stalled == [False, False, True]
    rec.start(q, nominal, hazard_center=np.array([0.25, 0.05, 0.05]), hazard_radius=0.03)
    tuck, swung = rec.waypoints
    assert tuck[0] == q[0] and tuck[1] == pytest.approx(-0.3) and tuck[2] == pytest.approx(-1.45)
    bearing = np.arctan2(0.05, 0.25)
    assert swung[0] < bearing - 0.3  # past the hazard's bearing, on the side the policy was turning to
    target = rec.target(q)
    assert np.max(np.abs(target - q)) <= rec.config.speed * 0.05 + 1e-12  # speed-capped
    # a hazard moving the way the arm swings is swung past where it will be
    rec.start(q, nominal, np.array([0.25, 0.05, 0.05]), 0.03, hazard_velocity=np.array([0.0, -0.05, 0.0]))
    assert rec.waypoints[1][0] < swung[0] - 0.1


def _crawl(config: RecoveryConfig, through_every: int, steps: int, rows_every: int = 1) -> int | None:
    """Feed a crawl: every `through_every`th step passes whole, the rest are held back to 10 %;
    a row is active on every `rows_every`th step. The step at which a stall is declared, or None."""
    rec = StallRecovery(config, 5, 0.05)
    q = np.array([0.5, 0.4, 0.6, 0.3, 0.0])
    nominal = q + np.array([0.04, 0.0, 0.0, 0.0, 0.0])
    for k in range(steps):
        sent = nominal if k % through_every == 0 else q + 0.1 * (nominal - q)
        if rec.observe(q, nominal, sent, k % rows_every == 0):
            return k
    return None


def test_a_crawl_the_consecutive_count_misses_is_a_stall_over_the_window():
    """A circling hazard lets one step in five through: the consecutive count restarts each time,
    while the arm makes a fraction of the progress asked for until the episode runs out."""
    window = RecoveryConfig(enabled=True, stall_steps=10, stall_window=20, progress_min=0.3)
    consecutive = RecoveryConfig(enabled=True, stall_steps=10, stall_window=0, progress_min=0.3)
    # one step in five through: (1 + 4 * 0.1) / 5 = 28 % of the progress asked for, under 30 %
    assert _crawl(consecutive, 5, 200) is None
    assert _crawl(window, 5, 200) == 19  # the first full window
    # one in three through: 40 %, progress enough
    assert _crawl(window, 3, 200) is None
    # rows active on under half the window's steps: the shield is not what holds the arm
    assert _crawl(window, 5, 200, rows_every=3) is None


def _follow(follow_progress: float, creep: float, steps: int = 60) -> int | None:
    """A detour whose arm the barrier lets move `creep` rad a step toward its first waypoint:
    the step at which that waypoint is given up for the next, or None."""
    config = RecoveryConfig(enabled=True, follow_progress=follow_progress)
    rec = StallRecovery(config, 5, 0.05)
    q = np.array([0.5, 0.4, 0.6, 0.3, 0.0])
    nominal = q + np.array([-0.04, 0.0, 0.0, 0.0, 0.0])
    rec.start(q, nominal, hazard_center=np.array([0.25, 0.05, 0.05]), hazard_radius=0.03)
    first = rec.waypoints[0].copy()
    for k in range(steps):
        target = rec.target(q)
        if not np.allclose(rec.waypoints[0], first):
            return k
        q = q + creep * np.sign(target - q)  # the barrier passes `creep` of each step
    return None


def test_a_waypoint_the_arm_only_creeps_toward_is_given_up_after_a_second():
    """Under the shield a detour's arm may gain a milliradian or two a step behind a hazard that
    moves along its path: with `follow_progress`, that is no progress, and after 20 steps the
    waypoint is given up as one the arm is held off is; a real advance keeps it."""
    assert _follow(0.0, 0.002) is None  # 2 mrad a step counted as getting closer: kept
    assert _follow(0.2, 0.002) == 20  # under 20 % of the 60 mrad asked: given up after 1 s
    assert _follow(0.2, 0.03) is None  # half the step asked: following, kept until reached
    with pytest.raises(ValueError, match="follow_progress"):
        RecoveryConfig.from_dict({"follow_progress": 1.5})


def test_the_so101_pan_turns_clockwise_and_recovery_knows_it():
    from edge_runtime.bench.scenes import end_effector_position
    from edge_runtime.loop.assembly import pan_frame

    origin, sign, offset = pan_frame(None)
    assert sign == -1.0 and abs(offset) < 1e-3  # pan 0 points along +x
    ee = end_effector_position(np.array([0.5, 0.0, 0.0, 0.0, 0.0]))
    assert np.arctan2(ee[1] - origin[1], ee[0] - origin[0]) == pytest.approx(offset + sign * 0.5, abs=1e-6)
    rec = StallRecovery(RecoveryConfig(enabled=True), 5, 0.05, origin, sign, offset)
    q = np.array([0.9, 0.4, 0.6, 0.3, 0.0])
    hazard = end_effector_position(np.array([0.6, 0.4, 0.6, 0.3, 0.0]))  # where the arm heads, at pan 0.6
    rec.start(q, q - np.array([0.04, 0, 0, 0, 0]), hazard, 0.03)
    assert rec.waypoints[-1][0] < 0.6 - 0.3  # swung past it, in pan coordinates


def test_restart_drops_the_old_chunk_and_plans_from_the_new_state():
    calls = []

    def policy(obs):
        calls.append(obs.q.copy())
        return np.tile(obs.q, (10, 1)) + np.arange(1, 11)[:, None] * 0.01

    sched = ChunkSchedule(policy, background=False)
    sched.target(0, np.zeros(5))
    sched.restart(3, np.ones(5))
    t = sched.target(3, np.ones(5))
    assert np.allclose(calls[-1], 1.0) and np.allclose(t, 1.01)


def test_deployed_recovers_where_the_plain_shield_deadlocks():
    """A forearm scene beside a still hazard: the plain shield stalls, recovery gets through."""
    plain = run_episode(1, 2, "stationary", "multilink-oracle")
    rec = run_episode(1, 2, "stationary", "multilink-oracle-recovery")
    assert not plain.collision and not plain.success
    assert rec.recoveries >= 1 and rec.success and not rec.collision


def test_a_clear_scene_is_missed_by_the_unshielded_sweep_and_costs_the_shield_nothing():
    """Scene 2 of a seed is clear: unshielded, the sweep passes the still hazard without touching
    it, as its stated clearance says; shielded, the same episode arrives as fast."""
    from profiling.episodes import run_episode

    ep = make_episode(5, 4)
    assert ep.scene.clear and 0.01 <= ep.scene.clearance <= 0.05
    free = run_episode(5, 4, "stationary", "unshielded")
    assert free.success and not free.collision and not free.contact and free.peak_displacement_mm < 0.1
    shielded = run_episode(5, 4, "stationary", "deployed")
    assert shielded.success and not shielded.collision and shielded.recoveries == 0
    assert shielded.time_to_success_s <= 1.1 * free.time_to_success_s
