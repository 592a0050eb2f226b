"""The planned way around: paths clear in physics, the same path every time, the fallbacks."""

import dataclasses
import itertools
import math

import numpy as np
import pytest

from edge_runtime.bench.scenes import DT, hazard_local_ellipsoid, make_episode, probe_shield, timed_path
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.loop.assembly import make_recovery
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.loop.plan_worker import PlanProcess, PlanWorker
from edge_runtime.loop.planner import JointPathPlanner, PlannerConfig
from edge_runtime.shield import Ellipsoid, max_separation
from hardware.sim.world import SimWorld

DMAP = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")


@pytest.fixture(scope="module")
def planner():
    kin = probe_shield().kin
    return JointPathPlanner(DMAP.shield, PlannerConfig(enabled=True), kin.lower, kin.upper)


def _blocked(seed: int = 5, key: int = 0):
    """A blocked scene's start, goal and its still hazard's exact ellipsoid as a tracked estimate."""
    ep = make_episode(seed, key)
    assert not ep.scene.clear
    world = SimWorld(ep.scene.spec, ep.motion("stationary"))
    world.reset(ep.q_start)
    ell = hazard_local_ellipsoid(world.model, world.hazard_body).transformed(
        np.eye(3), world.hazard_position()
    )
    return ep, world, HazardEstimate(ell, np.zeros(3), 0.01, 0.02)


def test_a_found_path_passes_the_hazard_in_physics(planner):
    ep, world, est = _blocked()
    plan = planner.plan(ep.q_start, ep.q_goal, est)
    assert plan.found and plan.checks > 0 and plan.length_rad > 0
    assert np.allclose(plan.waypoints[-1], np.clip(ep.q_goal, planner.lower, planner.upper))
    path = timed_path([ep.q_start, *plan.waypoints], 0.0, ep.horizon_steps)
    probe = probe_shield()
    hz = est.ellipsoid
    worst = np.inf
    for q in path:
        world.step(q, None, DT)
        for g in probe.guard_poses(q):
            worst = min(worst, max_separation(g.center, g.shape_matrix, hz.center, hz.shape_matrix)[0])
    assert world.hazard_displacement() < 1e-4 and not world.touched  # the hazard was never touched
    assert worst > 0.0  # every guard kept clear of the hazard's exact ellipsoid all the way
    # ...where the straight sweep it replaces runs into it
    direct = timed_path([ep.q_start, ep.q_goal], 0.0, ep.horizon_steps)
    assert (
        min(
            max_separation(g.center, g.shape_matrix, hz.center, hz.shape_matrix)[0]
            for q in direct
            for g in probe.guard_poses(q)
        )
        < 0.0
    )


def test_the_same_request_gives_the_same_path_after_other_plans(planner):
    ep, _, est = _blocked()
    first = planner.plan(ep.q_start, ep.q_goal, est)
    other, _, other_est = _blocked(key=2)
    planner.plan(other.q_start, other.q_goal, other_est)
    again = planner.plan(ep.q_start, ep.q_goal, est)
    assert first.found and again.found
    assert np.array_equal(first.waypoints, again.waypoints) and first.checks == again.checks


def test_a_goal_inside_the_hazard_is_refused(planner):
    ep, _, est = _blocked()
    goal = ep.q_goal.copy()
    probe = probe_shield()
    center = probe.guard_poses(goal)[0].center  # the hazard moved onto the goal's gripper
    inside = dataclasses.replace(
        est, ellipsoid=est.ellipsoid.transformed(np.eye(3), center - est.ellipsoid.center)
    )
    no_search = dataclasses.replace(planner.config, goal_search_rad=0.0)
    refusing = JointPathPlanner(DMAP.shield, no_search, planner.lower - 0.02, planner.upper + 0.02)
    assert refusing.plan(ep.q_start, goal, inside).status == "invalid goal"


def test_a_covered_goal_is_replaced_by_the_nearest_clear_pose_within_the_search(planner):
    """A receding hazard that comes to rest by the goal: the plan ends at a clear pose near it."""
    ep, _, est = _blocked()
    goal = ep.q_goal.copy()
    center = probe_shield().guard_poses(goal)[0].center + np.array([0.05, 0.0, 0.0])  # 5 cm off
    inside = dataclasses.replace(
        est, ellipsoid=est.ellipsoid.transformed(np.eye(3), center - est.ellipsoid.center)
    )
    plan = planner.plan(ep.q_start, goal, inside)
    assert plan.found and 0.0 < plan.goal_moved_rad <= planner.config.goal_search_rad + 1e-9
    end = plan.waypoints[-1]
    assert np.max(np.abs(end - goal)) == pytest.approx(plan.goal_moved_rad)
    assert planner._clearance(end) >= 0.0  # clear of the hazard with the planner's clearance
    assert planner._clearance(goal) < 0.0


def test_no_path_within_the_budget_falls_back_to_the_tuck_detour():
    ep, _, est = _blocked()
    kin = probe_shield().kin
    starved = JointPathPlanner(
        DMAP.shield, PlannerConfig(enabled=True, max_checks=10, attempts=1), kin.lower, kin.upper
    )
    rec = make_recovery(DMAP, None, PlanWorker(starved, realtime=False))
    rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
    assert rec.planning
    target = rec.target(ep.q_start)  # 10 checks: the plan lands after one held step
    assert rec.planning and np.array_equal(target, ep.q_start)
    target = rec.target(ep.q_start)  # and found nothing
    assert not rec.planning and rec.fallbacks == 1 and rec.plans[-1].status == "no path"
    assert rec.active and rec.waypoints  # the tuck detour runs instead
    assert np.max(np.abs(target - ep.q_start)) > 0  # and moves the arm toward the tuck pose


def test_off_the_clock_the_arm_holds_for_the_steps_its_checks_would_take(planner):
    """The benchmark charges planning: the plan is handed over after checks x check_cost_s."""
    ep, _, est = _blocked()
    worker = PlanWorker(planner, realtime=False, step_s=0.05)
    rec = make_recovery(DMAP, None, worker)
    rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
    held = 0
    while np.array_equal(rec.target(ep.q_start), ep.q_start) and rec.planning:
        held += 1
        assert held < 1000
    plan = rec.plans[-1]
    assert plan.found and plan.checks > 1000
    assert held == math.ceil(plan.checks * planner.config.check_cost_s / 0.05 - 1e-9)


def test_in_real_time_the_arm_holds_while_the_planner_thread_works(planner):
    ep, _, est = _blocked()
    worker = PlanWorker(planner, realtime=True)
    rec = make_recovery(DMAP, None, worker)
    rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
    held = rec.target(ep.q_start)
    if worker.busy:  # still planning: the arm holds where it is
        assert np.array_equal(held, ep.q_start) and rec.planning
    worker._thread.join(timeout=60)
    assert not worker.busy
    nxt = rec.target(ep.q_start)
    assert not rec.planning and len(rec.plans) == 1
    assert rec.plans[-1].found == (not rec.fallbacks)
    assert np.max(np.abs(nxt - ep.q_start)) > 0


def test_closing_the_worker_ends_a_plan_in_progress(planner):
    """OMPL calls back into Python from the planner thread: an episode that ends (or a run that
    exits) must stop it and wait for it, never leave it running into the interpreter's exit."""
    ep, _, est = _blocked()
    endless = PlannerConfig(enabled=True, budget_s=30.0, max_checks=10**6, attempts=100)
    slow = JointPathPlanner(DMAP.shield, endless, planner.lower - 0.02, planner.upper + 0.02)
    worker = PlanWorker(slow, realtime=True)
    worker.submit(ep.q_start, ep.q_goal, est)
    thread = worker._thread
    worker.close(timeout=30)
    assert not thread.is_alive() and worker.poll() is None


def test_the_validity_check_is_the_chunk_pass_geometry_against_every_hazard_and_the_table(planner):
    """One kernel call per check (kinematics once, no gradients) gives what `evaluate` gives on
    copies of the pose, over two hazards' time samples and the table."""
    _, _, est = _blocked()
    other = HazardEstimate(
        est.ellipsoid.transformed(np.eye(3), [0.0, 0.12, 0.0]), np.array([0.1, 0.0, 0.0]), 0.01, 0.3
    )
    planner._set_hazards([planner.predicted(e, planner.margin) for e in (est, other)])
    geo = planner.geometry
    for q in np.random.default_rng(1).uniform(planner.lower, planner.upper, (25, len(planner.lower))):
        least = np.inf
        for hz in (*planner._hazards, planner._table):
            h, _, _ = geo.evaluate(np.ascontiguousarray(np.broadcast_to(q, (len(hz.centers), len(q)))), hz)
            least = min(least, float(np.min(h - hz.margins[:, None])))
        assert planner._clearance(q) == pytest.approx(least, abs=1e-12)
        # The early-stopping check gives the full search's answer on either side of the least h.
        centers, shapes, margins = planner._rows
        for floor in (least - 1e-9, least + 1e-9, least - 0.05, least + 0.05, 0.0):
            assert geo.pose_is_clear(q, centers, shapes, margins, floor) == (least >= floor), floor


def test_the_planner_process_gives_the_inline_path_and_ends_cleanly(planner):
    """In real time the planner runs in a process of its own (its checks never share the loop's
    interpreter): the same request gives the same path as inline, and a cancelled plan's answer is
    dropped."""
    ep, _, est = _blocked()
    roomy = dataclasses.replace(planner.config, budget_s=30.0)
    proc = PlanProcess(DMAP.shield, roomy, planner.lower - 0.02, planner.upper + 0.02)
    try:
        inline = JointPathPlanner(DMAP.shield, roomy, planner.lower - 0.02, planner.upper + 0.02)
        expected = inline.plan(ep.q_start, ep.q_goal, est)
        assert proc.submit(ep.q_start, ep.q_goal, est) and not proc.submit(ep.q_start, ep.q_goal, est)
        got = proc.poll(timeout=120)
        assert got is not None and got.found and got.checks == expected.checks
        assert np.allclose(got.waypoints, expected.waypoints)
        worker = PlanWorker(None, True, process=proc)
        rec = make_recovery(DMAP, None, worker)
        rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
        assert rec.planning and worker.busy
        worker.close(timeout=30)  # the episode ends: the plan is cancelled, its answer dropped
        assert not worker.busy and worker.poll() is None
        assert proc.submit(ep.q_start, ep.q_goal, est)  # the process serves the next episode
        assert proc.poll(timeout=120).found
    finally:
        proc.close()
    assert not proc._proc.is_alive()


def test_a_planner_process_that_dies_gives_failed_plans_and_the_tuck_detour(planner):
    ep, _, est = _blocked()
    proc = PlanProcess(DMAP.shield, planner.config, planner.lower - 0.02, planner.upper + 0.02)
    try:
        proc._proc.kill()
        proc._proc.join(10)
        rec = make_recovery(DMAP, None, PlanWorker(None, True, process=proc))
        rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
        target = rec.target(ep.q_start)
        assert not rec.planning and rec.fallbacks == 1
        assert rec.plans[-1].status.startswith("error: the planner process ended")
        assert rec.waypoints and np.max(np.abs(target - ep.q_start)) > 0  # the tuck detour runs
    finally:
        proc.close()


def _quick_recovery(planner, planning=None, **recovery):
    """A recovery whose plans land at once (no charged hold), with the recovery options given
    (and the planner's, `planning`)."""
    kin = probe_shield().kin
    quick = JointPathPlanner(
        DMAP.shield,
        dataclasses.replace(planner.config, check_cost_s=0.0, **(planning or {})),
        kin.lower,
        kin.upper,
    )
    worker = PlanWorker(quick, realtime=False)
    asked = []
    submit = worker.submit
    worker.submit = lambda q0, goal, estimate: (asked.append(np.array(q0)), submit(q0, goal, estimate))
    dmap = dataclasses.replace(DMAP, recovery=dataclasses.replace(DMAP.recovery, **recovery))
    return make_recovery(dmap, None, worker), asked


def test_a_planned_path_the_arm_is_held_off_is_planned_again_from_where_the_arm_is(planner):
    """The hazard moved into the path: after replan_steps with no progress the recovery asks for
    a new path from the arm's state against the estimate it is given, up to `replans` times."""
    ep, _, est = _blocked()
    rec, asked = _quick_recovery(planner, replans=2)
    cfg = rec.config
    rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
    rec.target(ep.q_start, est)
    assert rec.plans and rec.plans[-1].found and rec.waypoints
    stuck = ep.q_start + 0.01  # the barrier program holds the arm here
    steps = 0
    while rec.replans == 0:
        target = rec.target(stuck, est)
        steps += 1
        assert steps <= cfg.replan_steps + 1
    assert steps == cfg.replan_steps + 1  # one step to set the best gap, then replan_steps without progress
    assert rec.planning and np.array_equal(target, stuck)  # the arm holds while the new plan is made
    assert np.array_equal(asked[-1], stuck) and len(asked) == 2
    rec.target(stuck, est)
    assert len(rec.plans) == 2 and rec.plans[-1].found and rec.waypoints
    for _ in range(200):  # held off for good: replans run out, then waypoints are skipped as before
        if not rec.active:
            break
        rec.target(stuck, est)
    assert rec.replans == cfg.replans and len(asked) == 1 + cfg.replans
    assert not rec.active and rec.handed_back


def test_no_replan_without_an_estimate_or_with_replans_zero(planner):
    ep, _, est = _blocked()
    for recovery, estimate in (({"replans": 2}, None), ({}, est)):  # the default is 0
        rec, asked = _quick_recovery(planner, **recovery)
        rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
        rec.target(ep.q_start, estimate)
        for _ in range(200):
            if not rec.active:
                break
            rec.target(ep.q_start + 0.01, estimate)
        assert rec.replans == 0 and len(asked) == 1 and not rec.active


def _stalled_start(planner, est, q, level=-0.004):
    """The estimate moved toward the gripper at q until q's clearance is `level` (a stalled arm on
    the shield's boundary: inside the planner's clearance, outside the shield's margin)."""
    gripper = probe_shield().guard_poses(q)[0].center
    start = est.ellipsoid.center
    lo, hi = 0.0, 1.0
    planner._set_hazards([planner.predicted(est, planner.margin)])
    for _ in range(40):  # bisection along the line from the hazard to the gripper
        mid = 0.5 * (lo + hi)
        moved = dataclasses.replace(
            est, ellipsoid=est.ellipsoid.transformed(np.eye(3), mid * (gripper - start))
        )
        planner._set_hazards([planner.predicted(moved, planner.margin)])
        lo, hi = (mid, hi) if planner._clearance(q) > level else (lo, mid)
    return moved


def test_a_path_from_the_boundary_regains_the_clearance_within_escape_rad(planner):
    """A stalled arm sits closer to the hazard than the planner's clearance: the path may start
    there, but must gain clearance as it leaves, reaching the full clearance escape_rad away (on
    this scene a flat floor slides along the boundary, 3.6 mm under the funnel)."""
    ep, _, est = _blocked(key=1)
    near = _stalled_start(planner, est, ep.q_start)
    plan = planner.plan(ep.q_start, ep.q_goal, near)
    start_clear = planner._clearance(ep.q_start)
    assert plan.found and -0.01 < start_clear < 0.0 and planner._clearance(plan.waypoints[-1]) >= 0.0
    escape, states = planner.config.escape_rad, [ep.q_start, *plan.waypoints]
    for a, b in itertools.pairwise(states):
        for q in a + (b - a) * np.linspace(0.0, 1.0, 40)[:, None]:  # checked every 0.03 rad
            away = min(float(np.max(np.abs(q - ep.q_start))) / escape, 1.0)
            assert planner._clearance(q) >= start_clear * (1.0 - away) - 1e-3 - 1.5e-3


def test_no_way_through_the_funnel_leaves_the_later_attempts_the_flat_floor(planner, monkeypatch):
    ep, _, est = _blocked()
    near = _stalled_start(planner, est, ep.q_start)
    funnel = JointPathPlanner(DMAP.shield, planner.config, planner.lower - 0.02, planner.upper + 0.02)
    floors = []
    attempt = funnel._attempt

    def first_fails(q0, goal, seed, late):
        floors.append(funnel._ends is not None)
        return None if len(floors) == 1 else attempt(q0, goal, seed, late)

    monkeypatch.setattr(funnel, "_attempt", first_fails)
    plan = funnel.plan(ep.q_start, ep.q_goal, near)
    assert plan.found and floors[0] and not any(floors[1:]) and len(floors) == funnel.config.attempts
    flat = dataclasses.replace(planner.config, escape_rad=0.0)
    assert JointPathPlanner(DMAP.shield, flat, planner.lower - 0.02, planner.upper + 0.02)._ends is None


def _covering(est, q):
    """The estimate moved onto the gripper at pose q."""
    center = probe_shield().guard_poses(q)[0].center
    return dataclasses.replace(
        est, ellipsoid=est.ellipsoid.transformed(np.eye(3), center - est.ellipsoid.center)
    )


def _waiting_recovery(planner, **recovery):
    """No search for a clear pose near a covered goal: the plan says "invalid goal"."""
    return _quick_recovery(planner, {"goal_search_rad": 0.0}, **recovery)


def test_a_covered_goal_is_waited_for_then_planned_again_against_the_newest_estimate(planner):
    """A receding hazard has come to rest on the goal: the arm holds goal_wait_steps, and the
    path is planned again against the estimate it is given then (the hazard has moved on)."""
    ep, _, est = _blocked()
    covered = _covering(est, ep.q_goal)
    rec, asked = _waiting_recovery(planner)
    cfg = rec.config
    rec.start(ep.q_start, ep.q_goal, covered.ellipsoid.center, 0.04, np.zeros(3), covered, ep.q_goal)
    held = [rec.target(ep.q_start, covered)]
    assert rec.plans[-1].status == "invalid goal" and rec.waiting == cfg.goal_wait_steps - 1
    assert rec.goal_waits == 1 and rec.fallbacks == 0 and rec.active
    while rec.waiting:
        held.append(rec.target(ep.q_start, est))  # the hazard left the goal meanwhile
    assert all(np.array_equal(t, ep.q_start) for t in held)  # the arm held all along
    assert len(held) == cfg.goal_wait_steps and len(asked) == 2 and rec.planning
    rec.target(ep.q_start, est)
    assert rec.plans[-1].found and rec.waypoints and rec.fallbacks == 0


def test_a_goal_that_stays_covered_ends_in_the_tuck_detour_after_goal_waits(planner):
    ep, _, est = _blocked()
    covered = _covering(est, ep.q_goal)
    rec, asked = _waiting_recovery(planner, goal_waits=2)
    rec.start(ep.q_start, ep.q_goal, covered.ellipsoid.center, 0.04, np.zeros(3), covered, ep.q_goal)
    for _ in range(200):
        rec.target(ep.q_start, covered)
        if rec.waypoints:
            break
    assert rec.goal_waits == 2 and len(asked) == 3 and rec.fallbacks == 1  # waited twice, then tucked
    assert [p.status for p in rec.plans] == ["invalid goal"] * 3
    rec, _ = _waiting_recovery(planner, goal_waits=0)  # 0: the tuck at once, as before
    rec.start(ep.q_start, ep.q_goal, covered.ellipsoid.center, 0.04, np.zeros(3), covered, ep.q_goal)
    rec.target(ep.q_start, covered)
    assert rec.fallbacks == 1 and rec.goal_waits == 0 and rec.waypoints


def _attempts_seen(planner, monkeypatch) -> list[tuple[int, float | None]]:
    """Each attempt's checks (search and shortcutting) and its path's length (None: no path)."""
    seen = []
    attempt = planner._attempt

    def recorded(q0, goal, seed, late):
        found = attempt(q0, goal, seed, late)
        seen.append((planner.checks, None if found is None else found[1]))
        return found

    monkeypatch.setattr(planner, "_attempt", recorded)
    return seen


@pytest.mark.parametrize("speed", [0.3, 1.2, 50.0])
def test_attempts_stop_once_one_no_longer_pays_for_its_checks(planner, monkeypatch, speed):
    """With the recovery's speed the planner stops after the first attempt that shortened the
    best path by less time than its checks cost (the arm holds while they run)."""
    ep, _, est = _blocked()
    every = JointPathPlanner(DMAP.shield, planner.config, planner.lower - 0.02, planner.upper + 0.02)
    seen_all = _attempts_seen(every, monkeypatch)
    full = every.plan(ep.q_start, ep.q_goal, est)
    assert full.found and len(seen_all) == planner.config.attempts  # no speed: every attempt runs
    expected, best = len(seen_all), math.inf
    for i, (checks, length) in enumerate(seen_all, 1):
        before = best
        best = min(best, math.inf if length is None else length)
        if math.isfinite(before) and (before - best) / speed < checks * planner.config.check_cost_s:
            expected = i
            break
    paying = JointPathPlanner(
        DMAP.shield, planner.config, planner.lower - 0.02, planner.upper + 0.02, follow_speed=speed
    )
    seen = _attempts_seen(paying, monkeypatch)
    plan = paying.plan(ep.q_start, ep.q_goal, est)
    assert len(seen) == expected and seen == seen_all[:expected]  # the same attempts, cut short
    assert plan.found and plan.checks == sum(c for c, _ in seen) <= full.checks
    assert plan.length_rad == min(length for _, length in seen if length is not None) >= full.length_rad
    if speed == 50.0:  # a saved radian is worth almost nothing: the second attempt is the last
        assert len(seen) == 2 and plan.checks < full.checks


def test_the_planner_predicts_the_hazard_as_the_chunk_pass_does_from_the_estimates_age(planner):
    """Both ask `PredictedHazard.at_times`: the planner at its horizon's samples, with its clearance;
    an estimate already aged when the plan starts has grown by then."""
    from edge_runtime.shield.chunk_pass import PredictedHazard

    est = HazardEstimate(Ellipsoid.sphere([0.2, 0.0, 0.05], 0.03), np.zeros(3), 0.01, 0.4, age_s=0.2)
    cfg = planner.config
    times = np.linspace(0.0, cfg.horizon_s, cfg.samples)
    expected = 0.02 + cfg.clearance + 0.01 + 0.4 * (0.2 + np.minimum(times, cfg.remeasure_s))
    np.testing.assert_allclose(planner.predicted(est, 0.02).margins, expected)
    chunk = PredictedHazard.along(est, 10, 0.05, 0.02, remeasure_s=cfg.remeasure_s)
    waypoints = 0.05 * np.arange(1, 11)
    np.testing.assert_allclose(
        chunk.margins, 0.02 + 0.01 + 0.4 * (0.2 + np.minimum(waypoints, cfg.remeasure_s))
    )


def _held(rec, q, nominal, steps):
    """Feed `steps` held steps (10 % of the progress asked, a row active); True once a stall is
    declared."""
    for _ in range(steps):
        if rec.observe(q, nominal, q + 0.1 * (nominal - q), True):
            return True
    return False


def test_a_suspected_stall_asks_for_the_path_early_and_the_confirmed_stall_takes_it(planner):
    """With plan_ahead the path is asked for after that many held steps; when the stall is
    confirmed the recovery follows that plan at once instead of planning (and holding) again."""
    ep, _, est = _blocked()
    rec, asked = _quick_recovery(planner, plan_ahead=4, stall_steps=10, stall_window=0)
    q, nominal = ep.q_start, ep.q_start + 0.04 * np.sign(ep.q_goal - ep.q_start)
    assert not _held(rec, q, nominal, 3) and not rec.wants_plan_ahead
    assert not _held(rec, q, nominal, 1) and rec.wants_plan_ahead
    rec.plan_ahead(q, ep.q_goal, est)
    assert len(asked) == 1 and not rec.wants_plan_ahead  # one plan ahead at a time
    assert not _held(rec, q, nominal, 5)
    assert _held(rec, q, nominal, 1)  # the tenth held step confirms the stall
    rec.start(q, nominal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
    assert len(asked) == 1 and rec.ahead_taken == 1  # no second request
    assert not rec.planning and rec.waypoints and rec.plans[-1].found
    assert np.max(np.abs(rec.target(q, est) - q)) > 0  # moving on the first step, no hold


def test_a_plan_asked_ahead_is_dropped_when_the_arm_moves_on_or_leaves_its_start(planner):
    ep, _, est = _blocked()
    q, nominal = ep.q_start, ep.q_start + 0.04 * np.sign(ep.q_goal - ep.q_start)
    # the suspicion lapses: the arm makes its progress again
    rec, asked = _quick_recovery(planner, plan_ahead=4, stall_steps=10, stall_window=0)
    _held(rec, q, nominal, 4)
    rec.plan_ahead(q, ep.q_goal, est)
    for _ in range(4):
        rec.observe(q, nominal, nominal, True)
    assert rec.ahead_dropped == 1 and rec.wants_plan_ahead is False
    # the arm crept farther from the plan's start than plan_ahead_tol: the stall plans afresh
    rec, asked = _quick_recovery(planner, plan_ahead=4, stall_steps=10, stall_window=0, plan_ahead_tol=0.05)
    _held(rec, q, nominal, 4)
    rec.plan_ahead(q, ep.q_goal, est)
    moved = q + 0.06
    assert _held(rec, moved, moved + (nominal - q), 6)
    assert rec.ahead_dropped == 1
    rec.start(moved, nominal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
    assert len(asked) == 2 and np.array_equal(asked[-1], moved) and rec.ahead_taken == 0


def test_a_plan_asked_ahead_still_computing_is_waited_for_and_charged(planner):
    """Off the clock the plan asked ahead is handed over after the steps its checks take, counted
    from the request: the held steps before the stall pay for part of it."""
    ep, _, est = _blocked()
    worker = PlanWorker(planner, realtime=False, step_s=0.05)
    dmap = dataclasses.replace(
        DMAP, recovery=dataclasses.replace(DMAP.recovery, plan_ahead=2, stall_steps=3, stall_window=0)
    )
    rec = make_recovery(dmap, None, worker)
    q, nominal = ep.q_start, ep.q_start + 0.04 * np.sign(ep.q_goal - ep.q_start)
    _held(rec, q, nominal, 2)
    rec.plan_ahead(q, ep.q_goal, est)
    assert _held(rec, q, nominal, 1)
    rec.start(q, nominal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
    assert rec.planning and rec.ahead_taken == 1
    polls = 0
    while rec.planning:
        target = rec.target(q, est)
        polls += 1
        assert polls < 1000
        if rec.planning:
            assert np.array_equal(target, q)  # the arm holds for the rest of the plan
    plan = rec.plans[-1]
    assert plan.found and plan.checks > 1000
    # the plan comes on the poll after its charged steps: one poll came while the stall was being
    # confirmed, the rest after it
    assert 1 + polls == math.ceil(plan.checks * planner.config.check_cost_s / 0.05 - 1e-9) + 1


def test_in_real_time_a_dropped_plan_ahead_never_blocks_the_loop_and_the_stall_plans_afresh(planner):
    """The arm crept away from a plan asked ahead while its search still ran: the loop abandons
    it without waiting, and the confirmed stall asks for a new path once the old search has
    ended, from where the arm is then."""
    ep, _, est = _blocked()
    endless = PlannerConfig(enabled=True, budget_s=30.0, max_checks=10**6, attempts=100)
    slow = JointPathPlanner(DMAP.shield, endless, planner.lower - 0.02, planner.upper + 0.02)
    worker = PlanWorker(slow, realtime=True)
    asked = []
    submit = worker.submit
    worker.submit = lambda q0, goal, estimate: (asked.append(np.array(q0)), submit(q0, goal, estimate))
    options = {"plan_ahead": 2, "stall_steps": 4, "stall_window": 0, "plan_ahead_tol": 0.05}
    dmap = dataclasses.replace(DMAP, recovery=dataclasses.replace(DMAP.recovery, **options))
    rec = make_recovery(dmap, None, worker)
    q, nominal = ep.q_start, ep.q_start + 0.04 * np.sign(ep.q_goal - ep.q_start)
    try:
        _held(rec, q, nominal, 2)
        rec.plan_ahead(q, ep.q_goal, est)
        first = worker._thread
        assert worker.busy
        moved = q + 0.06
        assert not _held(rec, moved, moved + (nominal - q), 1)  # left its start: dropped at once
        assert rec.ahead_dropped == 1 and worker.abandoned
        assert _held(rec, moved, moved + (nominal - q), 1)
        rec.start(moved, nominal, est.ellipsoid.center, 0.04, np.zeros(3), est, ep.q_goal)
        assert rec.planning and len(asked) == 1  # no second search beside the ending one
        first.join(timeout=30)
        assert not first.is_alive()  # the abandoned search stopped at its next check
        assert np.array_equal(rec.target(moved, est), moved)
        assert len(asked) == 2 and np.array_equal(asked[-1], moved) and rec.planning
    finally:
        worker.close(timeout=30)
