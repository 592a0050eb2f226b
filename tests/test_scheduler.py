"""The control loop: period held across chunk boundaries, the measured stall, fault reactions."""

import time

import numpy as np
import pytest

from edge_runtime.bench.scenes import hazard_local_ellipsoid, make_episode
from edge_runtime.loop.scheduler import ControlLoop, LoopConfig
from edge_runtime.policy.scripted import WaypointPolicy
from edge_runtime.policy.worker import ChunkSchedule
from edge_runtime.robots import so101_shield
from edge_runtime.telemetry import Telemetry
from hardware.sim.arm import SimSO101Arm
from hardware.sim.world import SimWorld


def _setup(policy_wrap=None, hazard_wrap=None, **cfg):
    ep = make_episode(0, 0)  # a gripper scene
    world = SimWorld(ep.scene.spec, ep.motion("escape150"))
    world.reset(ep.q_start)
    local = hazard_local_ellipsoid(world.model, world.hazard_body)
    planner = WaypointPolicy(ep.q_goal)

    def policy(obs):
        return planner(obs).actions

    def hazard():
        return local.transformed(np.eye(3), world.hazard_position()), np.zeros(3)

    arm = SimSO101Arm(world)
    arm.connect()
    tel = Telemetry()
    loop = ControlLoop(
        arm,
        so101_shield(),
        policy_wrap(policy) if policy_wrap else policy,
        hazard_wrap(hazard) if hazard_wrap else hazard,
        tel,
        LoopConfig(**cfg),
    )
    return loop, tel, world


def _slow(policy, seconds=0.15):
    def call(q):
        time.sleep(seconds)  # a policy call as long as pi0.5's on an iGPU
        return policy(q)

    return call


@pytest.mark.slow
def test_period_is_held_across_chunk_boundaries_with_the_worker_and_stalls_without():
    periods = {}
    for background in (True, False):
        loop, _tel, _ = _setup(policy_wrap=_slow, realtime=True, background_policy=background, prefetch=5)
        loop.run(45)
        loop.close()
        periods[background] = np.array(loop.periods_ms)
    with_worker, synchronous = periods[True], periods[False]
    # Synchronously each chunk boundary stalls for the whole 150 ms call; with the worker no period
    # waits for it. A loaded machine can stretch any period, so the worker's run is judged against
    # the synchronous one in the same test, not against an absolute bound on its worst period.
    stalls = lambda periods: int(np.sum(periods > 50 + 100))  # noqa: E731
    assert stalls(synchronous) >= 3  # one per 10-action chunk
    assert stalls(with_worker) <= stalls(synchronous) - 3
    assert np.median(with_worker) < 50 + 30


@pytest.mark.slow
def test_late_chunk_holds_and_is_counted():
    loop, tel, _ = _setup(policy_wrap=lambda p: _slow(p, 0.3), realtime=True, prefetch=1)
    loop.run(25)
    loop.close()
    c = tel.counters
    assert c["chunks_late"] > 0 and c["holds"] >= c["chunks_late"]
    assert c["steps"] == 25


def test_policy_nan_and_exception_lead_to_hold_and_event():
    calls = {"n": 0}

    def faulty(policy):
        def call(q):
            calls["n"] += 1
            if calls["n"] == 2:
                raise RuntimeError("model crashed")
            out = policy(q)
            if calls["n"] == 3:
                out[4] = np.nan
            return out

        return call

    loop, tel, _ = _setup(policy_wrap=faulty, realtime=False, background_policy=False)
    loop.run(60)
    loop.close()
    kinds = [(e.kind, e.workload) for e in tel.events]
    assert kinds.count(("fault", "policy")) == 2
    assert tel.counters["policy_errors"] == 1  # the crash; the NaN chunk was an answer
    assert tel.counters["holds"] > 0 and tel.counters["steps"] == 60
    assert np.all(np.isfinite(loop.last_safe))


def test_hazard_fault_keeps_last_estimate_and_barrier_timeout_holds(monkeypatch):
    calls = {"n": 0}

    def faulty(hazard):
        def call():
            calls["n"] += 1
            if calls["n"] == 3:
                raise OSError("camera stopped")
            return hazard()

        return call

    # The deadline is a real-time rule: paced on an injected clock, so that nothing here sleeps.
    loop, tel, _ = _setup(hazard_wrap=faulty, realtime=True, background_policy=False, hazard_stride=1)
    ticks = iter(np.arange(0.0, 100.0, 0.025))
    loop.clock, loop.sleep = lambda: float(next(ticks)), lambda s: None
    real = loop.shield.filter_joint_target

    def slow_filter(*a, **k):
        if tel.counters["steps"] == 10:
            time.sleep(0.02)  # past the 10 ms barrier deadline
        return real(*a, **k)

    monkeypatch.setattr(loop.shield, "filter_joint_target", slow_filter)
    loop.run(20)
    loop.close()
    details = [e.detail for e in tel.events]
    assert any("camera stopped" in d for d in details)
    assert any("TimeoutError" in d for d in details)
    assert tel.counters["holds"] >= 1 and tel.counters["steps"] == 20


def test_off_the_clock_a_slow_barrier_step_is_not_a_deadline_miss(monkeypatch):
    """A loaded machine must not change what a simulated episode does."""
    loop, tel, _ = _setup(realtime=False, background_policy=False)
    real = loop.shield.filter_joint_target

    def slow_filter(*a, **k):
        time.sleep(0.012)  # past the 10 ms barrier deadline
        return real(*a, **k)

    monkeypatch.setattr(loop.shield, "filter_joint_target", slow_filter)
    loop.run(5)
    loop.close()
    assert tel.counters["holds"] == 0 and tel.counters["steps"] == 5


def test_schedule_skips_entries_that_passed_while_computing():
    sched = ChunkSchedule(lambda q: np.arange(10.0)[:, None] * np.ones(5), background=False)
    assert sched.target(0, np.zeros(5))[0] == 0.0
    assert sched.target(3, np.zeros(5))[0] == 3.0
    assert sched.target(10, np.zeros(5))[0] == 0.0  # a new chunk at the boundary


@pytest.mark.parametrize("n", [3])
def test_telemetry_is_bounded(n):
    tel = Telemetry(series_len=10, events_len=5)
    for i in range(1000):
        tel.record_latency("barrier", float(i % 7))
        tel.event("hold", "barrier", str(i))
        tel.step(0.1, 0.2, 0.01, np.zeros(3), i % n == 0)
    snap = tel.snapshot()
    rows, cols = snap["series"]["rows"], snap["series"]["columns"]
    assert len(rows) == 10 and len(tel.events) == 5
    col = cols.index("interventions")  # oldest first, the newest row carries the running count
    assert [r[col] for r in rows] == sorted(r[col] for r in rows)
    assert rows[-1][col] == snap["counters"]["interventions"] == len(range(0, 1000, n))
    assert snap["events"]["counts"]["hold"] == 1000
    assert snap["latency"]["barrier"]["count"] == 1000 and snap["latency"]["barrier"]["p50_ms"] == 3.0


def test_an_estimate_too_uncertain_to_move_by_holds_the_arm_until_it_is_measured():
    """A lost track whose radius passes the limit: the loop stops following the policy (the shield
    may still back the arm away), says why once, and follows the policy again once measured."""
    from edge_runtime.loop.hazard_estimate import HazardEstimate

    calls = {"n": 0}

    def losing(hazard):
        def call():
            calls["n"] += 1
            ell, _ = hazard()
            if 3 <= calls["n"] <= 12:  # lost: the radius grows at 0.5 m/s from the last good fix
                age = 0.05 * (calls["n"] - 2)
                return HazardEstimate(ell, np.zeros(3), 0.01, 0.5, 0.05, age, stale=True)
            return HazardEstimate(ell, np.zeros(3), 0.01, 0.02, 0.05)

        return call

    loop, tel, _ = _setup(hazard_wrap=losing, realtime=False, background_policy=False, hazard_stride=1)
    sent, stale = [], []
    loop.run(24, lambda k, o: (sent.append(o.target.copy()), stale.append(o.stale_hold)))
    loop.close()
    # Measured before step 0 and at every step: steps 2 to 11 are lost, and from step 3 (10 mm +
    # 0.5 m/s x 0.1 s) the radius is past 50 mm.
    assert stale[:3] == [False] * 3 and all(stale[3:12]) and not any(stale[12:])
    assert tel.counters["stale_holds"] == 1
    assert sum(e.kind == "stale_hold" for e in tel.events) == 1
    held = np.array(sent[3:12])
    assert np.max(np.abs(np.diff(held, axis=0))) < 0.02  # no longer following the sweep
    resumed = np.array(sent[12:])
    assert np.max(np.abs(resumed[-1] - resumed[0])) > 0.05  # the policy moves it again


def test_with_retreat_an_estimate_too_uncertain_takes_the_arm_to_its_tuck_pose():
    """`retreat_when_lost`: a hazard lost beside the arm may walk into a still arm, so while the
    estimate is past the limit the arm goes toward the tuck pose (speed-capped, shielded), and
    back to the policy once the hazard is measured again."""
    from edge_runtime.loop.hazard_estimate import HazardEstimate
    from edge_runtime.loop.recovery import StallRecovery
    from edge_runtime.loop.recovery_config import RecoveryConfig

    calls = {"n": 0}

    def losing(hazard):
        def call():
            calls["n"] += 1
            ell, _ = hazard()
            if 3 <= calls["n"] <= 22:
                return HazardEstimate(ell, np.zeros(3), 0.01, 0.5, 0.05, 0.05 * (calls["n"] - 2), stale=True)
            return HazardEstimate(ell, np.zeros(3), 0.01, 0.02, 0.05)

        return call

    loop, _tel, _ = _setup(hazard_wrap=losing, realtime=False, background_policy=False, hazard_stride=1)
    config = RecoveryConfig(enabled=True, retreat_when_lost=True, stall_steps=1000, stall_window=0)
    loop.recovery = rec = StallRecovery(config, 5, 0.05)
    tuck = np.array([np.nan if v is None else v for v in config.tuck])
    named = ~np.isnan(tuck)
    sent, stale = [], []
    loop.run(34, lambda k, o: (sent.append(o.target.copy()), stale.append(o.stale_hold)))
    loop.close()
    assert all(stale[3:22]) and not any(stale[22:])
    gaps = [float(np.max(np.abs(q[named] - tuck[named]))) for q in sent]
    assert gaps[21] < gaps[3] - 0.3  # a second of retreat closes on the tuck pose
    steps = np.max(np.abs(np.diff(np.array(sent[3:22]), axis=0)), axis=1)
    assert np.all(steps <= rec.config.speed * 0.05 + 1e-9)  # at the detour's speed
    assert gaps[-1] > gaps[21]  # measured again: the policy takes it back to its sweep
