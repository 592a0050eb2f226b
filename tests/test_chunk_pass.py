"""The chunk pass: a chunk that would run into the hazard is corrected, minimally and within the
step and joint bounds; a clear chunk is left alone; its gradients are the barrier's."""

import numpy as np
import pytest

from edge_runtime.bench.scenes import hazard_local_ellipsoid, make_episode
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.policy.observation import Observation
from edge_runtime.policy.scripted import WaypointPolicy
from edge_runtime.robots import so101
from edge_runtime.shield import Ellipsoid
from edge_runtime.shield.chunk_pass import ChunkPass, ChunkPassConfig
from hardware.sim.world import SimWorld


@pytest.fixture(scope="module")
def setting():
    """A scene built so that the straight sweep hits the hazard (seed 1, key 3: a forearm scene)."""
    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    ep = make_episode(1, 3)
    world = SimWorld(ep.scene.spec)
    world.reset(ep.q_start)
    hazard = hazard_local_ellipsoid(world.model, world.hazard_body).transformed(
        np.eye(3), world.hazard_position()
    )
    world.close()
    cp = ChunkPass(dmap.shield, None, so101())
    plan = WaypointPolicy(ep.q_goal, dt=dmap.period, chunk=60)(Observation(ep.q_start)).actions
    return cp, plan, HazardEstimate(hazard, np.zeros(3), radius=0.01), ep


def _risky_chunk(cp, plan, est):
    h, _, _ = cp.evaluate(plan, cp.predict(est, len(plan)))
    first = int(np.argmax(h.min(axis=1) < cp.margin + est.radius))
    assert first > 4, "the sweep must start clear of the hazard"
    return plan[first - 5], plan[first - 4 : first + 6]


def test_a_chunk_into_the_hazard_is_steered_around_it_within_its_bounds(setting):
    cp, plan, est, _ = setting
    q0, chunk = _risky_chunk(cp, plan, est)
    r = cp.correct(q0, chunk, est)
    assert r.min_margin_before < 0 and r.status == "corrected" and r.changed and r.mode == "steer"
    assert r.min_margin_after >= -1e-4  # every waypoint clear of the margin after the pass
    steps = np.diff(np.vstack([q0, r.targets]), axis=0)
    assert np.all(np.abs(steps) <= cp.step + 1e-6)
    assert np.all(r.targets >= cp.lower - 1e-9) and np.all(r.targets <= cp.upper + 1e-9)
    h, _, _ = cp.evaluate(r.targets, cp.predict(est, len(chunk)))
    assert h.min() >= cp.margin + est.radius - 1e-4 and r.ms > 0
    # steered: every correction lies across the path's direction of travel, so the chunk keeps
    # its progress along the path (after re-linearization, the sum of per-iteration corrections
    # is across each iteration's own path: compare against the first)
    d = r.targets - chunk
    path = np.vstack((q0, chunk, chunk[-1]))
    travel = path[2:] - path[:-2]
    along = np.abs(np.vecdot(d, travel / np.linalg.norm(travel, axis=1, keepdims=True)))
    assert np.all(along <= 0.2 * np.linalg.norm(d, axis=1) + 1e-9), along


def test_with_no_way_around_the_pass_brakes_as_far_out_as_it_can(setting):
    """A ball too big to steer around within the chunk's step bounds: the full (relaxed)
    correction, which moves every waypoint out of the ball by as much as the bounds allow."""
    cp, plan, est, _ = setting
    q0, chunk = _risky_chunk(cp, plan, est)
    pos, _, _ = cp.shield.guard_kinematics(chunk[-1])
    ball = HazardEstimate(Ellipsoid(pos[0], np.eye(3), np.full(3, 0.15)), np.zeros(3))
    r = cp.correct(q0, chunk, ball)
    assert r.mode == "brake" and r.status in ("corrected", "unresolved") and r.changed
    assert r.min_margin_after > r.min_margin_before + 0.1
    steps = np.diff(np.vstack([q0, r.targets]), axis=0)
    assert np.all(
        np.abs(steps) <= np.maximum(cp.step, np.abs(np.diff(np.vstack([q0, chunk]), axis=0))) + 1e-6
    )


def test_a_clear_chunk_is_left_as_it_is(setting):
    cp, plan, est, _ = setting
    far = est.ellipsoid.transformed(np.eye(3), np.array([2.0, 2.0, 0.0]))
    r = cp.correct(plan[0], plan[1:11], HazardEstimate(far, np.zeros(3)))
    assert r.status == "clear" and not r.changed and np.array_equal(r.targets, plan[1:11])


def test_a_moving_hazard_is_predicted_along_its_velocity(setting):
    """The same chunk against a hazard that starts far and comes towards the path is corrected."""
    cp, plan, est, _ = setting
    q0, chunk = _risky_chunk(cp, plan, est)
    offset = np.array([0.0, 0.0, 0.25])
    away = HazardEstimate(est.ellipsoid.transformed(np.eye(3), offset), np.zeros(3), radius=0.01)
    coming = HazardEstimate(away.ellipsoid, -offset / (len(chunk) * cp.dt), radius=0.01)
    assert cp.correct(q0, chunk, away).status == "clear"
    # at risk only through its predicted motion; faster than steer_max_speed, so it is yielded
    # to (left to the per-step shield), unless steering is allowed at that speed
    yielded = cp.correct(q0, chunk, coming)
    assert np.linalg.norm(coming.velocity) > cp.config.steer_max_speed
    assert yielded.status == "yield" and yielded.min_margin_before < 0 and not yielded.changed
    fast = ChunkPass(cp.shield.config, ChunkPassConfig(steer_max_speed=10.0), so101())
    assert fast.correct(q0, chunk, coming).status == "corrected"


def test_the_rows_gradient_is_the_barriers(setting):
    """dh/dq at the best plane against central differences of the best-plane h."""
    cp, plan, est, _ = setting
    _, chunk = _risky_chunk(cp, plan, est)
    q = chunk[0]
    _, grad, _ = cp.evaluate(q[None], cp.predict(est, 1))
    eps = 1e-5
    for j in range(cp.n):
        dq = np.zeros(cp.n)
        dq[j] = eps
        hp, _, _ = cp.evaluate((q + dq)[None], cp.predict(est, 1))
        hm, _, _ = cp.evaluate((q - dq)[None], cp.predict(est, 1))
        np.testing.assert_allclose(grad[0, :, j], (hp - hm)[0] / (2 * eps), atol=2e-3)


def test_the_compiled_geometry_is_the_numpy_reference(setting):
    """Kinematics, best planes and gradients of the compiled kernel against the numpy path, cold
    and warm-started, on a stretch of the sweep that passes the hazard."""
    cp, plan, est, _ = setting
    ref = ChunkPass(cp.shield.config, ChunkPassConfig(kernel="numpy"), so101())
    moving = HazardEstimate(
        est.ellipsoid, np.array([0.05, -0.02, 0.01]), radius=0.01, growth_mps=0.02, stale=True
    )  # stale: its radius grows all along the chunk (a tracked one's stops at the next measurement)
    hazard = cp.predict(moving, len(plan))
    assert np.ptp(hazard.centers[:, 0]) > 0 and np.all(np.diff(hazard.margins) > 0)
    h, grad, z = cp.evaluate(plan, hazard)
    h_ref, grad_ref, z_ref = ref.evaluate(plan, hazard)
    assert h.min() < hazard.margins.max() < h.max()  # the stretch has pairs at risk and clear ones
    np.testing.assert_allclose(h, h_ref, atol=1e-9)
    np.testing.assert_allclose(grad, grad_ref, atol=1e-7)
    np.testing.assert_allclose(z, z_ref, atol=1e-6)
    shifted = plan + 0.01
    warm, warm_ref = cp.evaluate(shifted, hazard, z), ref.evaluate(shifted, hazard, z_ref)
    np.testing.assert_allclose(warm[0], warm_ref[0], atol=1e-9)
    np.testing.assert_allclose(warm[1], warm_ref[1], atol=1e-7)
    with pytest.raises(ValueError, match="kernel"):
        ChunkPassConfig(kernel="fortran")


def test_the_schedule_keeps_the_policys_intent_beside_the_corrected_chunk():
    from edge_runtime.policy.chunk import PolicyChunk, PolicyTiming
    from edge_runtime.policy.worker import ChunkSchedule

    intent = np.arange(10.0)[:, None] * np.ones(5)

    def corrected(q):
        return PolicyChunk(intent * 0.5, PolicyTiming(0.0), intent=intent)

    sched = ChunkSchedule(corrected, background=False)
    assert sched.target(0, np.zeros(5))[0] == 0.0 and sched.intent(0)[0] == 0.0
    assert sched.target(3, np.zeros(5))[0] == 1.5 and sched.intent(3)[0] == 3.0
    plain = ChunkSchedule(lambda q: intent, background=False)
    plain.target(0, np.zeros(5))
    assert plain.intent(0) is None  # nothing corrected: the loop judges by the target itself


def test_realized_progress_tells_an_arm_that_circles_from_one_that_arrives():
    from edge_runtime.policy.chunk_pass_policy import RealizedProgress

    def chunk_from(q, end):
        return q + np.linspace(0.1, 1.0, 10)[:, None] * (end - q)

    goal = np.array([1.0, 0.0])
    straight, q = RealizedProgress(3), np.zeros(2)
    shares = []
    for k in range(5):  # moves 6 of 10 waypoints along each chunk, as the schedule does
        intent = chunk_from(q, goal)
        shares.append(straight.observe(6 * k, q, intent))
        q = intent[5]
    assert shares[:3] == [None, None, None] and shares[3] > 0.9
    circling, shares = RealizedProgress(3), []
    for k in range(5):  # on a circle of radius 0.5 around the goal: always asks, never gets closer
        q = goal + 0.5 * np.array([np.cos(k), np.sin(k)])
        shares.append(circling.observe(6 * k, q, chunk_from(q, goal)))
    assert abs(shares[3]) < 0.05
    assert circling.observe(200, q, chunk_from(q, goal)) is None  # a detour came between: start over
    assert circling.observe(206, q, None) is None  # an uncorrected chunk starts over too


def test_the_schedule_reports_a_blocked_chunk_while_it_runs():
    from edge_runtime.policy.chunk import PolicyChunk, PolicyTiming
    from edge_runtime.policy.worker import ChunkSchedule

    plan = np.arange(10.0)[:, None] * np.ones(5)
    sched = ChunkSchedule(lambda q: PolicyChunk(plan, PolicyTiming(0.0), blocked=True), background=False)
    sched.target(0, np.zeros(5))
    assert sched.blocked(0) and sched.blocked(9) and not sched.blocked(10)
    sched.restart(3, np.zeros(5))
    assert not sched.blocked(3)  # dropped: the detour's hand-back asks afresh
    plain = ChunkSchedule(lambda q: plan, background=False)
    plain.target(0, np.zeros(5))
    assert not plain.blocked(0)


@pytest.mark.slow
def test_a_plan_parked_on_the_margin_still_starts_a_detour():
    """A chunk the pass cannot steer past is marked blocked, and the recovery starts at its first
    step, before the arm stalls. (The episodes this test used before, keys 3 and 6, no longer
    park: the pass steers around them since the margin's growth entered the prediction, and
    since the tracker's window grew to 21 px.)"""
    from profiling.episodes import driver, run_episode

    r = run_episode(1, 14, "stationary", "deployed-chunk", keep_log=True)
    assert r.recoveries >= 1 and r.success and not r.collision
    assert r.chunks_corrected >= 1 and any(p["changed"] for p in r.log["chunk_pass"])
    # here the detour starts on the pass's prediction, at the first step of a blocked chunk
    blocked = [p["step"] for p in r.log["chunk_pass"] if p["blocked"]]
    starts = [e.detail for e in driver().tel.events if e.kind == "recovery" and "predicts" in e.detail]
    assert blocked and starts and f"at step {blocked[0]};" in starts[-1]


WARM_PROBE = """
import numpy as np
from edge_runtime.shield import chunk_kernel
from edge_runtime.loop.planner import JointPathPlanner, PlannerConfig
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.bench.scenes import hazard_local_ellipsoid, make_episode, probe_shield
from hardware.sim.world import SimWorld

def signatures():
    return {(n, s) for n in ("chunk_barriers", "pose_barriers", "pose_clear")
            for s in getattr(chunk_kernel, n).signatures}

dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
kin = probe_shield().kin
planner = JointPathPlanner(dmap.shield, PlannerConfig(enabled=True), kin.lower, kin.upper)
warm = signatures()
ep = make_episode(5, 0)
world = SimWorld(ep.scene.spec)
world.reset(ep.q_start)
ell = hazard_local_ellipsoid(world.model, world.hazard_body).transformed(np.eye(3), world.hazard_position())
est = HazardEstimate(ell, np.zeros(3), 0.01, 0.02)
assert planner.plan(ep.q_start, ep.q_goal, est).found
cp = planner.geometry
cp.evaluate(np.linspace(ep.q_start, ep.q_goal, 8), cp.predict(est, 8))
print(len(warm), len(signatures() - warm))
"""


@pytest.mark.slow
def test_building_the_pass_compiles_every_kernel_signature_the_planner_and_chunks_call():
    """`edge-runtime compile` builds a chunk pass to fill numba's cache: a signature first met in
    a plan (a strided shape stack, the pose checks) would compile for seconds in the first run."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", WARM_PROBE], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    warm, new = map(int, proc.stdout.split())
    assert warm >= 4 and new == 0, proc.stdout


def test_a_hazard_row_short_of_the_waypoints_is_refused_not_read_past(setting):
    """The compiled kernel indexes the hazard per waypoint without bounds checks: a prediction
    for fewer waypoints than the chunk would be read past its end."""
    cp, plan, est, _ = setting
    short = cp.predict(est, 3)
    with pytest.raises(ValueError, match=r"5 waypoints need hazard centres \(5, 3\)"):
        cp.evaluate(plan[:5], short)
    with pytest.raises(ValueError, match="planes"):
        cp.evaluate(plan[:3], short, np.zeros((2, 3)))


def test_the_pass_solves_with_the_shields_solver_and_osqp_steers_as_daqp_does(setting, monkeypatch):
    """`solver: osqp` reaches the chunk pass's SQP steps (it once called DAQP whatever the map
    said); both solvers steer the same risky chunk clear, to nearly the same targets."""
    from dataclasses import replace

    from edge_runtime.shield import chunk_pass as chunk_pass_module

    cp, plan, est, _ = setting
    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    q0, chunk = _risky_chunk(cp, plan, est)
    used: list[str] = []
    solve = chunk_pass_module.solve_problem

    def recorded(problem, solver):
        used.append(solver)
        return solve(problem, solver)

    monkeypatch.setattr(chunk_pass_module, "solve_problem", recorded)
    by_osqp = ChunkPass(replace(dmap.shield, solver="osqp"), None, so101()).correct(q0, chunk, est)
    assert used and set(used) == {"osqp"}
    used.clear()
    by_daqp = cp.correct(q0, chunk, est)
    assert set(used) == {"daqp"}
    assert by_osqp.status == by_daqp.status == "corrected"
    assert by_osqp.min_margin_after >= -1e-4
    assert np.max(np.abs(by_osqp.targets - by_daqp.targets)) < 1e-3
