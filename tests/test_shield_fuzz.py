"""Property fuzzing of the shield's two entry points with hypothesis.

Whatever numbers arrive (NaN, inf, 1e300, the wrong shape), `filter` and `filter_joint_target`
must not raise, must return a finite command inside the command box with a stated status, and
must leave no poisoned state: the next ordinary step is what a fresh shield computes.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_runtime.robots import so101_shield
from edge_runtime.shield import Ellipsoid, Shield, ShieldConfig
from edge_runtime.shield.config import STATUSES
from edge_runtime.shield.hazard_input import HazardInput
from edge_runtime.shield.program import QPSolution, SolveStatus

LIMIT = 3.0
Q0 = np.array([0.0, -0.4, 0.6, 0.3, 0.0])
HAZARD = Ellipsoid([0.22, 0.0, 0.12], np.eye(3), [0.04, 0.04, 0.04])
FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)

wild = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1e-300, -1e-300, 1e300, -1e300, 1e16, 3.0, -3.0]),
)


def vectors(n: int):
    """Mostly the right length, sometimes not: (1,), (4,), (6,) must not broadcast."""
    return st.one_of(
        st.lists(wild, min_size=n, max_size=n),
        st.lists(st.floats(-2.0, 2.0), min_size=n, max_size=n),
        st.lists(wild, min_size=0, max_size=7),
    ).map(np.array)


hazards = st.builds(
    lambda c, a: (c, a),
    st.lists(st.one_of(st.floats(-1e3, 1e3), wild), min_size=3, max_size=3),
    st.lists(st.one_of(st.floats(-1.0, 1e3), wild), min_size=3, max_size=3),
)


def _ellipsoid_or_none(params):
    """Absurd hazards are refused where they are made; the shield only ever sees valid ones."""
    try:
        return Ellipsoid(params[0], np.eye(3), params[1])
    except ValueError:
        return None


@pytest.fixture(scope="module", params=["daqp", "osqp"])
def shields(request):
    cfg = ShieldConfig(command_limit=LIMIT, solver=request.param, hazard_velocity=True)
    return so101_shield(cfg), so101_shield(cfg)


def _assert_sound(command: np.ndarray, status: str, n: int, arm_box=None) -> None:
    """Finite, a stated status, and inside the box: |u| <= limit, or, on joints where the arm's
    own bound for this step does not meet that box, inside the arm's bound."""
    assert command.shape == (n,)
    assert np.all(np.isfinite(command))
    inside = np.abs(command) <= LIMIT + 1e-6
    if arm_box is not None:
        lo, hi = arm_box
        disjoint = (lo > LIMIT) | (hi < -LIMIT)
        inside |= disjoint & (command >= lo - 1e-6) & (command <= hi + 1e-6)
    assert np.all(inside)
    assert status in STATUSES


def _assert_not_poisoned(shield: Shield, fresh: Shield) -> None:
    """After a reset the next ordinary step equals a fresh shield's; z stays on the unit sphere."""
    assert np.all(np.isfinite(shield.z))
    assert np.allclose(np.linalg.norm(shield.z, axis=1), 1.0)
    target = Q0 + np.array([0.05, 0.0, 0.0, 0.0, 0.0])
    shield.reset(Q0, [HAZARD])
    fresh.reset(Q0, [HAZARD])
    got, a = shield.filter_joint_target(Q0, target, [HAZARD])
    want, b = fresh.filter_joint_target(Q0, target, [HAZARD])
    assert a.status == b.status == "optimal"
    np.testing.assert_allclose(got, want, atol=1e-7)


@pytest.mark.slow
@FUZZ
@given(q=vectors(5), u=vectors(5), hazard=hazards, velocity=vectors(3), margin=wild)
def test_filter_survives_any_numbers(shields, q, u, hazard, velocity, margin):
    shield, fresh = shields
    hz = _ellipsoid_or_none(hazard) or HAZARD
    result = shield.filter(q, u, [HazardInput(hz, velocity, margin)])
    _assert_sound(result.command, result.status, 5)
    if result.status != "optimal":
        assert result.fallback is not None
    _assert_not_poisoned(shield, fresh)


@pytest.mark.slow
@FUZZ
@given(q=vectors(5), target=vectors(5), hazard=hazards, lo=vectors(5), hi=vectors(5))
def test_filter_joint_target_survives_any_numbers(shields, q, target, hazard, lo, hi):
    shield, fresh = shields
    hz = _ellipsoid_or_none(hazard) or HAZARD
    out, result = shield.filter_joint_target(q, target, [hz], target_bounds=(lo, hi))
    arm_box = None
    if (
        q.shape == lo.shape == hi.shape == (5,)
        and np.all(np.abs(np.r_[q, lo, hi]) < 100)
        and np.all(lo <= hi)
    ):
        arm_box = ((lo - q) / 0.05, (hi - q) / 0.05)  # where the arm's own bound wins
    _assert_sound(result.command, result.status, 5, arm_box)
    if q.shape == (5,) and np.all(np.isfinite(q)):
        assert out.shape == (5,) and np.all(np.isfinite(out))
    if target.shape != (5,):
        assert result.status == "invalid_input"  # never broadcast a (1,) target to five joints
    _assert_not_poisoned(shield, fresh)


def test_a_nan_in_the_program_resets_z_and_holds():
    shield = so101_shield(ShieldConfig(command_limit=LIMIT))
    shield.reset(Q0, [HAZARD])
    shield.z[0] = np.nan  # what an overflow inside the barrier would leave
    _, result = shield.filter_joint_target(Q0, Q0 + 0.05, [HAZARD])
    assert result.status == "solver_error" and result.fallback == "hold"
    assert np.all(result.command == 0.0)
    _, result = shield.filter_joint_target(Q0, Q0 + 0.05, [HAZARD])
    assert result.status == "optimal" and np.all(np.isfinite(shield.z))


@pytest.mark.parametrize("step", ["compiled", "numpy"])
@pytest.mark.parametrize("policy", ["least-violation", "nominal", "hold"])
def test_no_failure_policy_sends_outside_the_box(monkeypatch, policy, step):
    """Every solve fails, the relaxed one too, and the nominal is 1e16: nothing leaves the box."""
    shield = so101_shield(ShieldConfig(command_limit=LIMIT, failure_policy=policy, step=step))
    shield.reset(Q0, [HAZARD])
    rows = len(shield.row_names)

    def failed(status):
        return lambda: QPSolution(np.full(5, 1e16), np.zeros((rows, 3)), status, np.zeros(rows, bool), 0.0, 0)

    monkeypatch.setattr(shield.program, "solve", failed(SolveStatus.INFEASIBLE))
    monkeypatch.setattr(shield.program, "solve_least_violation", failed(SolveStatus.SOLVER_ERROR))
    monkeypatch.setattr(shield.program.backend, "solve", lambda *_: (None, SolveStatus.INFEASIBLE, 0))
    result = shield.filter(Q0, np.full(5, 1e5), [HAZARD])
    assert np.all(np.abs(result.command) <= LIMIT)
    assert result.fallback == ("nominal" if policy == "nominal" else "hold")


@pytest.mark.parametrize("step", ["compiled", "numpy"])
def test_inputs_that_are_not_what_they_claim_are_invalid_input_not_exceptions(step):
    """A Python int past float range, bounds that are no pair, a scalar where a hazard's velocity
    vector is due, a list where its margin is: the step answers invalid_input (or ignores the
    bounds) and holds; it never raises."""
    shield = so101_shield(ShieldConfig(step=step))
    q = np.array([0.3, 0.2, 0.4, 0.1, 0.0])
    hazard = [Ellipsoid.sphere([0.3, 0.0, 0.05], 0.03)]
    target, r = shield.filter_joint_target(q, [10**400, 0, 0, 0, 0], hazard)
    assert r.status == "invalid_input" and np.array_equal(target, q)
    target, r = shield.filter_joint_target(q, q, hazard, target_bounds=())
    assert r.status != "invalid_input" and np.allclose(target, q)  # no bounds to narrow by
    for bad in (HazardInput(hazard[0], velocity=0.1), HazardInput(hazard[0], margin=[0.1, 0.2])):
        target, r = shield.filter_joint_target(q, q + 0.01, [bad])
        assert r.status == "invalid_input" and np.array_equal(target, q), bad
