"""Several hazards: two-hazard scenes, top-K detection, one estimate per hazard in the loop, and a
whole deployed episode with both hazards tracked."""

import numpy as np
import pytest

from edge_runtime.bench.scenes import CLEARANCE_RANGE, hazard_local_ellipsoid, make_episode
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.loop.hazard_set import HazardSet
from edge_runtime.loop.hazard_sources import FrozenSource
from edge_runtime.loop.scheduler import ControlLoop, LoopConfig
from edge_runtime.perception.detector import Detection, select_top
from edge_runtime.robots import so101_shield
from edge_runtime.shield import Ellipsoid
from edge_runtime.telemetry import Telemetry
from hardware.sim.arm import SimSO101Arm
from hardware.sim.world import SimWorld

SEED = 2003


def test_a_two_hazard_scene_is_its_one_hazard_twin_plus_a_still_hazard_the_sweep_misses():
    one, two = make_episode(SEED, 0), make_episode(SEED, 0, hazards=2)
    spec1, spec2 = one.scene.spec, two.scene.spec
    assert spec1.n_hazards == 1 and spec2.n_hazards == 2 and two.describe()["hazards"] == 2
    if spec2.hazard_position == spec1.hazard_position:  # not drawn anew: the same first hazard
        assert np.array_equal(one.q_start, two.q_start)
    gap = two.scene.still_clearance
    assert CLEARANCE_RANGE[0] <= gap <= 0.3
    still = np.array(spec2.still[0].position)
    assert np.linalg.norm(still - np.array(spec2.hazard_position)) >= 0.12


def test_hazards_meet_the_arm_and_the_table_but_not_each_other():
    ep = make_episode(SEED, 0, hazards=2)
    world = SimWorld(ep.scene.spec, ep.motion("stationary"))
    world.reset(ep.q_start)
    rest = world.hazard_positions()[1]
    # carry the moving hazard straight through the still one: the still one must not move
    a = world.hazard_qadr
    for t in np.linspace(0.0, 1.0, 40):
        world.data.qpos[a : a + 3] = (1 - t) * world.hazard_position() + t * rest
        world.step(ep.q_start, None, 0.05)
    assert world.hazard_displacements()[1] < 1e-3
    assert abs(world.hazard_positions()[1][2] - rest[2]) < 1e-3  # still standing on the table
    assert len(world.hazard_bodies) == 2 and world.hazard_displacement() == max(world.hazard_displacements())


def test_select_top_keeps_k_distinct_boxes_above_the_threshold_best_first():
    dets = [
        Detection((0, 0, 10, 10), 0.9, "a"),
        Detection((1, 1, 11, 11), 0.8, "a again"),  # IoU 0.68 with the first: the same object
        Detection((50, 50, 60, 60), 0.5, "b"),
        Detection((80, 80, 90, 90), 0.2, "below threshold"),
        Detection((20, 20, 30, 30), 0.4, "c"),
    ]
    assert [d.label for d in select_top(dets, 2)] == ["a", "b"]
    assert [d.label for d in select_top(dets, 5)] == ["a", "b", "c"]
    assert select_top(dets, 1, min_score=0.95) == []


def _loop(sources, q):
    ep = make_episode(0, 0)
    world = SimWorld(ep.scene.spec, ep.motion("stationary"))
    world.reset(q)
    arm = SimSO101Arm(world)
    arm.connect()
    shield = so101_shield(n_hazards=len(sources))
    loop = ControlLoop(arm, shield, lambda obs: np.tile(obs.q, (10, 1)), HazardSet(sources), Telemetry(),
                       LoopConfig(realtime=False, background_policy=False))  # fmt: skip
    return loop, shield, world


def test_the_loop_filters_against_every_hazard_and_names_the_nearest_one():
    ep = make_episode(0, 0)
    q = ep.q_start
    shield = so101_shield()
    near = shield.guard_poses(q)[0].center + np.array([0.0, 0.0, 0.07])
    far = np.array([0.0, -0.4, 0.05])
    sources = [
        FrozenSource(Ellipsoid(far, np.eye(3), [0.02] * 3)),
        FrozenSource(Ellipsoid(near, np.eye(3), [0.01] * 3)),
    ]
    loop, shield2, _ = _loop(sources, q)
    loop.run(2)
    res = loop.last_result
    assert res is not None and len(res.h) == 2 * len(shield2.guards)  # rows for both hazards
    assert loop.primary == 1 and np.allclose(loop.estimate.ellipsoid.center, near)


def test_each_estimate_ages_from_its_own_measurement():
    class Sometimes:
        """Measured at the first call only, then no new measurement."""

        stride = 1

        def __init__(self, est):
            self.est, self.calls = est, 0

        def __call__(self):
            self.calls += 1
            return self.est if self.calls == 1 else None

    far = HazardEstimate(Ellipsoid([0.0, -0.4, 0.05], np.eye(3), [0.02] * 3), np.zeros(3), 0.01, 0.1)
    fresh = HazardEstimate(Ellipsoid([0.0, 0.4, 0.05], np.eye(3), [0.02] * 3), np.zeros(3), 0.01, 0.1)
    loop, _, _ = _loop([Sometimes(far), FrozenSource(fresh.ellipsoid, 0.01)], make_episode(0, 0).q_start)
    loop.run(11)
    aged, kept = loop.current_estimates(10)
    assert aged.radius == pytest.approx(0.01 + 0.1 * 10 * 0.05)  # ten steps old, growing at 0.1 m/s
    assert kept.radius == pytest.approx(0.01)  # measured again every step


def test_a_deployed_two_hazard_episode_tracks_both_and_touches_neither():
    from profiling.episodes import driver, run_episode

    r = run_episode(SEED, 0, "orbit25", "deployed", hazards=2)
    assert r.scene["hazards"] == 2 and not r.fit_refused
    assert not r.collision and r.peak_displacement_mm < 1.0
    shields = [s for key, s in driver(None)._shields.items() if key[2] == 2]
    assert shields and shields[0].n_hazards == 2  # the episode's shield took both hazards
    world = SimWorld(make_episode(SEED, 0, hazards=2).scene.spec)
    assert hazard_local_ellipsoid(world.model, world.hazard_bodies[1]).semi_axes.min() > 0


def test_a_reset_fit_the_tracker_refuses_holds_the_episode_instead_of_ending_the_run(monkeypatch):
    """A second hazard's fit whose centre pixel shows what lies behind it (measured: 60 mm behind
    its centre, seed 2133) is refused by the tracker; the episode is a refused perception (the arm
    holds, the reason is kept), not an exception that ends `evaluate` or `run`."""
    from edge_runtime.loop import assembly
    from edge_runtime.perception.flow import FlowTracker
    from profiling.episodes import run_episode

    made = []

    class Refusing(FlowTracker):
        def reset(self, frame, ellipsoid):
            made.append(self)
            if len(made) == 2:
                raise ValueError("the surface at the hazard's center pixel is 60 mm behind its center")
            return super().reset(frame, ellipsoid)

    monkeypatch.setattr(assembly, "flow_tracker", lambda dmap: Refusing())
    r = run_episode(SEED, 0, "orbit25", "deployed", hazards=2)
    assert len(made) == 2 and r.fit_refused.startswith("fit not tracked: the surface")
    assert not r.collision and not r.success and r.peak_displacement_mm < 1.0


def test_reacquisition_fits_the_box_nearest_to_where_the_hazard_was_last_tracked():
    from edge_runtime.perception.detector import SegmentationOracleDetector
    from edge_runtime.perception.fit import nearest_fit
    from hardware.sim.camera import SimRGBDCamera

    ep = make_episode(SEED, 0, hazards=2)
    world = SimWorld(ep.scene.spec, ep.motion("stationary"))
    world.reset(ep.q_start)
    m = world.model
    groups = [[g for g in range(m.ngeom) if m.geom_bodyid[g] == b] for b in world.hazard_bodies]
    cam = SimRGBDCamera(world)
    cam.connect()
    try:
        frame = cam.read()
        boxes = SegmentationOracleDetector(cam.read_segmentation, groups).detect(frame.color, "object")
    finally:
        cam.disconnect()
    assert len(boxes) == 2
    truths = [np.asarray(p) for p in world.hazard_positions()]
    for i, truth in enumerate(truths):
        # where the tracker last had it: a little off the truth
        fit = nearest_fit(frame, boxes, truth + np.array([0.03, -0.02, 0.0]))
        other = truths[1 - i]
        assert np.linalg.norm(fit.center[:2] - truth[:2]) < np.linalg.norm(fit.center[:2] - other[:2])
    empty = Detection((0.0, 0.0, 2.0, 2.0), 0.99, "a corner with no object")  # refused: too few points
    assert nearest_fit(frame, [empty, boxes[1]], np.zeros(3)) is not None
    assert nearest_fit(frame, [empty], np.zeros(3)) is None


def test_a_reader_on_another_thread_gets_whole_snapshots_of_the_held_estimates():
    """The chunk pass reads the loop's estimates from the policy worker while the loop updates
    them: every update publishes a new snapshot (estimates and their steps together), and one a
    reader holds never changes under it (the held list was once updated in place, a hazard's new
    estimate beside its old step)."""
    far = Ellipsoid([0.0, -0.4, 0.05], np.eye(3), [0.02] * 3)

    class Creeping:
        """A new measurement every call, 1 mm further along x."""

        stride = 1

        def __init__(self):
            self.calls = 0

        def __call__(self):
            self.calls += 1
            moved = Ellipsoid(far.center + np.array([0.001 * self.calls, 0, 0]), np.eye(3), [0.02] * 3)
            return HazardEstimate(moved, np.zeros(3))

    still = FrozenSource(Ellipsoid([0.0, 0.4, 0.05], np.eye(3), [0.02] * 3))
    loop, _, _ = _loop([Creeping(), still], make_episode(0, 0).q_start)
    kept = {}

    def look(k, outcome):
        if k == 2:
            held = loop.held.held
            kept["held"], kept["seen"] = held, (held.estimates[0].ellipsoid.center[0], held.steps)

    loop.run(6, look)
    held, now = kept["held"], loop.held.held
    assert (held.estimates[0].ellipsoid.center[0], held.steps) == kept["seen"]  # untouched since
    assert now is not held and len(now.estimates) == len(now.steps) == 2
    assert now.estimates[0].ellipsoid.center[0] > held.estimates[0].ellipsoid.center[0]
    assert now.steps[0] > held.steps[0] and loop.held.steps_done == loop.steps_done == 6
    for step in (6, 10):
        assert np.allclose(loop.held.at(step).ellipsoid.center, loop.current_estimate(step).ellipsoid.center)
