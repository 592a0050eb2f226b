"""Yield plans: a hazard moving off the way the arm must go is waited for, then the straight path
is taken, checked against the hazard where its course puts it at each state's time."""

import dataclasses
import math

import numpy as np
from test_planner import DMAP, _blocked
from test_planner import planner as planner  # the module's fixture, shared

from edge_runtime.bench.scenes import DT, probe_shield
from edge_runtime.loop.assembly import make_recovery
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.loop.plan_worker import PlanWorker
from edge_runtime.loop.planner import JointPathPlanner, PlannerConfig
from edge_runtime.shield import max_separation


def _yielding(wait_s: float = 4.0, **config) -> JointPathPlanner:
    kin = probe_shield().kin
    config = PlannerConfig(enabled=True, yield_max_s=wait_s, check_cost_s=0.0, **config)
    return JointPathPlanner(DMAP.shield, config, kin.lower, kin.upper, follow_speed=1.2)


def _moving(est: HazardEstimate, velocity) -> HazardEstimate:
    """The estimate tracked at this velocity (its course the velocity: no track window)."""
    return dataclasses.replace(est, velocity=np.asarray(velocity, dtype=float), drift=None)


def _receding(est: HazardEstimate, speed: float = 0.1) -> HazardEstimate:
    outward = np.r_[est.ellipsoid.center[:2] / np.linalg.norm(est.ellipsoid.center[:2]), 0.0]
    return _moving(est, speed * outward)


def test_a_receding_hazard_is_waited_for_then_passed_straight(planner):
    """The straight sweep runs into the hazard now; moving off at 0.1 m/s it has left the sweep a
    little later. The yield is the shortest wait that clears the sweep, checked at each state's
    time; re-checked here with the exact separation along the estimate's course. With no way
    around found (a search cut short), the plan is that wait and the sweep, not "no path"."""
    ep, _, est = _blocked()
    receding = _receding(est)
    yielder = _yielding()
    wait_s, _ = yielder._yield_then_direct(ep.q_start, ep.q_goal, [receding])
    assert wait_s > 0
    goal = np.clip(ep.q_goal, planner.lower, planner.upper)
    probe, hz = probe_shield(), receding.ellipsoid
    travel = float(np.max(np.abs(goal - ep.q_start))) / 1.2
    worst = np.inf
    for a in np.linspace(0.0, 1.0, 60):
        q, t = ep.q_start + a * (goal - ep.q_start), wait_s + a * travel
        center = hz.center + receding.velocity * t
        for g in probe.guard_poses(q):
            worst = min(worst, max_separation(g.center, g.shape_matrix, center, hz.shape_matrix)[0])
    assert worst > DMAP.shield.margin
    assert (
        yielder._yield_then_direct(ep.q_start, ep.q_goal, [_receding(est, 0.0)]) is None
    )  # still: no wait does
    short = _yielding(wait_s - 0.5)._yield_then_direct(ep.q_start, ep.q_goal, [receding])
    assert short is None  # a shorter wait does not clear the sweep
    cut = _yielding(max_checks=10).plan(ep.q_start, ep.q_goal, receding)
    assert cut.found and cut.wait_s == wait_s
    assert len(cut.waypoints) == 1 and np.allclose(cut.waypoints[0], goal)


def test_a_way_around_is_kept_when_it_stays_clear_of_the_hazard_as_it_moves(planner):
    """A found path that keeps the clearance at every state's time, over its whole duration, is
    faster than a wait: the plan is the way around. One that meets the hazard later is not."""
    ep, _, est = _blocked()
    receding = _receding(est)
    yielder = _yielding()
    plan = yielder.plan(ep.q_start, ep.q_goal, receding)
    around = planner.plan(ep.q_start, ep.q_goal, receding)
    if yielder._clear_in_time(ep.q_start, around.waypoints, [receding]):
        assert plan.wait_s == 0.0 and len(plan.waypoints) >= 1
    else:
        assert plan.wait_s > 0 and len(plan.waypoints) == 1
    # the hazard parked where the straight sweep ends: past the search's horizon (followed
    # slowly) that path fails; within it (followed fast) it is the search's to check, not this
    parked = dataclasses.replace(
        est,
        ellipsoid=est.ellipsoid.transformed(
            np.eye(3), probe_shield().guard_poses(ep.q_goal)[0].center - est.ellipsoid.center
        ),
    )
    goal = np.array([np.clip(ep.q_goal, planner.lower, planner.upper)])
    reach = float(np.max(np.abs(goal[0] - ep.q_start)))
    yielder.follow_speed = reach / (2 * yielder.config.horizon_s)
    assert not yielder._clear_in_time(ep.q_start, goal, [parked])
    yielder.follow_speed = 2 * reach / yielder.config.horizon_s
    assert yielder._clear_in_time(ep.q_start, goal, [parked])


def test_no_yield_for_a_hazard_coming_to_the_waiting_arm(planner):
    ep, _, est = _blocked()
    inward = np.r_[-est.ellipsoid.center[:2] / np.linalg.norm(est.ellipsoid.center[:2]), 0.0]
    assert _yielding()._yield_then_direct(ep.q_start, ep.q_goal, [_moving(est, 0.1 * inward)]) is None


def test_a_yield_plan_holds_the_arm_for_its_wait_then_follows_the_sweep(planner):
    ep, _, est = _blocked()
    receding = _receding(est)
    rec = make_recovery(DMAP, None, PlanWorker(_yielding(max_checks=10), realtime=False))
    rec.start(ep.q_start, ep.q_goal, est.ellipsoid.center, 0.04, receding.velocity, receding, ep.q_goal)
    first = rec.target(ep.q_start, receding)
    plan = rec.plans[-1]
    assert plan.found and plan.wait_s > 0 and rec.yields == 1 and rec.phase == "waiting"
    held = [first] + [rec.target(ep.q_start, receding) for _ in range(rec.waiting)]
    assert len(held) == math.ceil(plan.wait_s / DT - 1e-9)
    assert all(np.array_equal(t, ep.q_start) for t in held)
    moved = rec.target(ep.q_start, receding)
    assert rec.phase == "following" and np.max(np.abs(moved - ep.q_start)) > 0
    assert float((moved - ep.q_start) @ (rec.waypoints[0] - ep.q_start)) > 0  # along the sweep
