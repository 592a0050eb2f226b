"""A planned detour whose premise fails: the hazard leaves the course the plan assumed, or the
plan could only reach a clear pose near a covered goal."""

import dataclasses

import numpy as np
import pytest
from test_planner import _blocked, _quick_recovery
from test_planner import planner as planner  # the module's fixture, shared

from edge_runtime.bench.scenes import probe_shield

pytestmark = pytest.mark.usefixtures("planner")


def test_a_stuck_path_is_planned_again_once_the_hazard_leaves_its_predicted_course(planner):
    """`replans` is 0: a path held off by a hazard where the plan's course put it is given up as
    before; one held off by a hazard 3 cm from that course is planned again, against the hazard
    as it is, up to `course_replans` times."""
    ep, _, est = _blocked()
    moving = dataclasses.replace(est, velocity=np.array([0.05, 0.0, 0.0]))
    for off, replans in ((0.0, 0), (0.03, 2)):
        rec, asked = _quick_recovery(planner)
        cfg = rec.config
        assert cfg.replans == 0 and cfg.course_replans == 2 and cfg.course_error_m < 0.03
        rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, moving.velocity, moving, ep.q_goal)
        rec.target(ep.q_start, moving)
        assert rec.plans[-1].found and rec.waypoints
        stuck = ep.q_start + 0.01
        for _ in range(200):
            if not rec.active:
                break
            # the hazard where the course of the plan's estimate puts it now, and `off` to the side
            elapsed = (rec._clock - rec._asked[1]) * rec.dt
            where = moving.course(np.array([elapsed]))[0][0] + [0.0, off, 0.0]
            now = dataclasses.replace(
                moving, ellipsoid=moving.ellipsoid.transformed(np.eye(3), where - moving.ellipsoid.center)
            )
            rec.target(stuck, now)
        assert rec.replans == rec.course_replans == replans and len(asked) == 1 + replans
        assert not rec.active and rec.handed_back


def _near_covered_goal(planner, **recovery):
    """A recovery toward a goal the hazard sits 5 cm from: its plan ends at a clear pose near it."""
    ep, _, est = _blocked()
    center = probe_shield().guard_poses(ep.q_goal)[0].center + np.array([0.05, 0.0, 0.0])
    covered = dataclasses.replace(
        est, ellipsoid=est.ellipsoid.transformed(np.eye(3), center - est.ellipsoid.center)
    )
    rec, asked = _quick_recovery(planner, **recovery)
    rec.start(ep.q_start, ep.q_goal, covered.ellipsoid.center, 0.04, np.zeros(3), covered, ep.q_goal)
    rec.target(ep.q_start, covered)
    plan = rec.plans[-1]
    assert plan.found and plan.goal_moved_rad > 0.0
    return ep, est, covered, rec, asked


def test_at_the_clear_pose_near_a_covered_goal_the_arm_waits_and_plans_for_the_goal_itself(planner):
    """The hazard that covered the goal has moved on by the time the arm reaches the pose near
    it: the arm holds goal_wait_steps there, then follows a path to the goal itself."""
    ep, est, covered, rec, asked = _near_covered_goal(planner)
    cfg = rec.config
    end = rec.waypoints[-1].copy()
    while rec.waypoints:  # the arm follows the path to its end
        rec.target(rec.waypoints[0], covered)
    assert rec.taken == "wait" and rec.goal_waits == 1 and rec.waiting == cfg.goal_wait_steps
    assert rec.active and not rec.handed_back
    held = []
    while rec.waiting:
        held.append(rec.target(end, est))  # the hazard left meanwhile
    assert len(held) == cfg.goal_wait_steps and all(np.array_equal(t, end) for t in held)
    assert rec.planning and np.array_equal(asked[-1], end)
    rec.target(end, est)
    last = rec.plans[-1]
    assert last.found and last.goal_moved_rad == 0.0
    np.testing.assert_allclose(rec.waypoints[-1], ep.q_goal, atol=1e-9)


def test_reach_goal_off_hands_back_at_the_clear_pose(planner):
    _, _, covered, rec, asked = _near_covered_goal(planner, reach_goal=False)
    while rec.waypoints:
        rec.target(rec.waypoints[0], covered)
    assert not rec.active and rec.handed_back and rec.goal_waits == 0 and len(asked) == 1


def test_a_goal_still_covered_on_arrival_is_waited_for_at_most_goal_waits_times(planner):
    """The hazard stays: each arrival at the pose near the goal waits and plans again, until the
    `goal_waits` budget is spent; then the policy gets the arm back."""
    _, _, covered, rec, asked = _near_covered_goal(planner, goal_waits=2)
    q = np.array(asked[-1])
    for _ in range(400):
        if not rec.active:
            break
        q = rec.waypoints[0] if rec.waypoints else q  # the arm reaches each waypoint at once
        rec.target(q, covered)
    assert not rec.active and rec.handed_back and rec.goal_waits == 2 and len(asked) == 3
