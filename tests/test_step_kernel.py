"""The compiled shield step (step_kernel) against the numpy reference path it replaces."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_rotation

from edge_runtime.robots import so101_shield
from edge_runtime.shield import Ellipsoid, Shield, ShieldConfig
from edge_runtime.shield.hazard_input import HazardInput
from profiling.barrier_bench import sample_states


def _pair(**options) -> tuple[Shield, Shield]:
    n_hazards = options.pop("n_hazards", 1)
    compiled = so101_shield(ShieldConfig(step="compiled", **options), n_hazards=n_hazards)
    reference = so101_shield(ShieldConfig(step="numpy", **options), n_hazards=n_hazards)
    assert compiled.implementation == "compiled" and reference.implementation == "numpy"
    return compiled, reference


def _second_hazard(rng: np.random.Generator, near: Ellipsoid) -> Ellipsoid:
    offset = rng.normal(size=3)
    offset *= 0.12 / np.linalg.norm(offset)
    return Ellipsoid(near.center + offset, random_rotation(rng), rng.uniform(0.02, 0.05, 3))


@pytest.mark.parametrize(
    "options",
    [
        {"command_limit": 3.0},
        {"command_limit": 3.0, "hazard_velocity": True, "margin": 0.01},
        {"command_limit": 2.0, "hazard_velocity": True, "n_hazards": 2, "guards": ("gripper", "wrist")},
        {"command_limit": 3.0, "solver": "osqp"},
    ],
    ids=["plain", "velocity+margin", "two-hazards", "osqp"],
)
def test_compiled_step_matches_the_numpy_path_over_whole_sequences(options):
    """Forty random starts near a hazard, twenty steps each (z carried along, arm bounds narrowing
    the box, hazard velocity and uncertainty margins): every output agrees to 1e-10."""
    compiled, reference = _pair(**dict(options))
    tol = 1e-6 if options.get("solver") == "osqp" else 1e-10  # OSQP stops at its own tolerance
    rng = np.random.default_rng(11)
    seen = {"screened": 0, "solved": 0, "infeasible": 0}
    for sample in sample_states(reference, 40, seed=5):
        hazards = [sample.hazard]
        if reference.n_hazards == 2:
            hazards.append(_second_hazard(rng, sample.hazard))
        q = sample.q.copy()
        for shield in (compiled, reference):
            shield.reset(q, hazards)
        np.testing.assert_allclose(compiled.z, reference.z, atol=1e-12)
        velocity = [rng.normal(scale=0.05, size=3) for _ in hazards]
        margins = [float(rng.uniform(0, 0.02)) for _ in hazards]
        for _ in range(20):
            target = q + 0.05 * sample.u_nom + rng.normal(scale=0.002, size=5)
            bounds = (q - rng.uniform(0.02, 0.2, 5), q + rng.uniform(0.02, 0.2, 5))
            inputs = [HazardInput(h, v, m) for h, v, m in zip(hazards, velocity, margins, strict=True)]
            out_c, res_c = compiled.filter_joint_target(q, target, inputs, bounds)
            out_r, res_r = reference.filter_joint_target(q, target, inputs, bounds)
            assert res_c.status == res_r.status and res_c.fallback == res_r.fallback
            np.testing.assert_allclose(out_c, out_r, atol=tol, rtol=0)
            np.testing.assert_allclose(res_c.command, res_r.command, atol=tol / 0.05, rtol=0)
            np.testing.assert_allclose(res_c.h, res_r.h, atol=tol, rtol=0)
            np.testing.assert_allclose(compiled.z, reference.z, atol=tol * 100, rtol=0)
            assert np.array_equal(res_c.active, res_r.active) or tol > 1e-10
            assert res_c.corrected == res_r.corrected
            if res_c.fallback is not None:
                seen["infeasible"] += 1
            seen["screened" if res_c.iterations == 0 else "solved"] += 1
            q = out_r
    # Both branches of the compiled step ran: the screen (no solver call) and the solver.
    assert seen["screened"] > 20 and seen["solved"] > 20, seen


def test_jacobians_from_joint_anchors_equal_mujocos():
    """The kernel's Jacobians (from xanchor/xaxis) against mj_jac at each guard's centre."""
    shield = so101_shield(ShieldConfig(step="compiled", guards=("gripper", "wrist", "upper_arm")))
    kernel = shield._kernel
    rng = np.random.default_rng(3)
    hazard = Ellipsoid.sphere((0.3, 0.2, 0.1), 0.03)
    for _ in range(25):
        q = rng.uniform(shield.kin.lower, shield.kin.upper)
        shield.filter(q, np.zeros(5), [hazard])
        k, n = len(shield.guards), shield.kin.n
        scratch = kernel.scratch
        pos = scratch[: 3 * k].reshape(k, 3)
        jac = scratch[12 * k : 12 * k + 6 * n * k].reshape(k, 6, n)
        ref_pos, _, ref_jac = shield.guard_kinematics(q)
        np.testing.assert_allclose(pos, ref_pos, atol=1e-12)
        np.testing.assert_allclose(jac, ref_jac, atol=1e-12)
    # The upper arm does not move with the wrist joints: its columns for them are exactly zero.
    wrist_joints = [i for i, j in enumerate(shield.kin.joint_names) if j.startswith("wrist")]
    assert wrist_joints and np.all(jac[2][:, wrist_joints] == 0.0)


def test_screened_step_is_the_qp_optimum():
    """Far from the hazard no row binds: the compiled step skips the solver and returns what the
    solver returns (the nominal, clipped to the box)."""
    compiled, reference = _pair(command_limit=1.0)
    q = np.array([0.0, -0.5, 0.5, 0.3, 0.0])
    far = [Ellipsoid.sphere((1.5, 1.5, 0.5), 0.05)]
    u_nom = np.array([0.5, -2.0, 0.2, 0.0, 1.5])  # two entries past the box
    for shield in (compiled, reference):
        shield.reset(q, far)
    res_c = compiled.filter(q, u_nom, far)
    res_r = reference.filter(q, u_nom, far)
    assert res_c.iterations == 0 and res_r.iterations > 0
    np.testing.assert_allclose(res_c.command, np.clip(u_nom, -1.0, 1.0), atol=0)
    np.testing.assert_allclose(res_c.command, res_r.command, atol=1e-12)
    assert res_c.corrected and not res_c.active.any()


@pytest.mark.parametrize(
    "q, target",
    [
        (np.full(5, np.nan), np.zeros(5)),
        (np.zeros(5), np.full(5, 1e9)),
        (np.zeros(5), np.zeros(4)),
        (np.zeros(4), np.zeros(5)),
        ("not numbers", np.zeros(5)),
    ],
)
def test_invalid_inputs_hold_in_both_paths(q, target):
    compiled, reference = _pair(command_limit=3.0)
    hazard = [Ellipsoid.sphere((0.3, 0.0, 0.1), 0.03)]
    out_c, res_c = compiled.filter_joint_target(q, target, hazard)
    out_r, res_r = reference.filter_joint_target(q, target, hazard)
    assert res_c.status == res_r.status == "invalid_input"
    assert np.all(res_c.command == 0.0)
    assert out_c.shape == out_r.shape == (5,)
    np.testing.assert_array_equal(np.isfinite(out_c), np.isfinite(out_r))  # a hold where q was valid


def test_bad_per_hazard_inputs_are_rejected_like_the_numpy_path():
    compiled, reference = _pair(command_limit=3.0, hazard_velocity=True)
    q = np.array([0.0, -0.5, 0.5, 0.3, 0.0])
    ball = Ellipsoid.sphere((0.3, 0.0, 0.1), 0.03)
    for hazards in (
        [HazardInput(ball, np.full(3, np.nan))],
        [HazardInput(ball, np.zeros(2))],
        [HazardInput(ball, np.full(3, 1e3))],
        [HazardInput(ball, margin=np.nan)],
        [HazardInput(ball, margin=50.0)],
        [HazardInput(ball, margin=np.array([0.01, 0.02]))],
        [HazardInput(ball, margin=0.01, margin_rate=np.inf)],
    ):
        res_c = compiled.filter(q, np.zeros(5), hazards)
        res_r = reference.filter(q, np.zeros(5), hazards)
        assert res_c.status == res_r.status == "invalid_input", hazards


def test_the_compiled_step_is_ready_before_the_first_loop_step():
    """Construction compiles (or loads) both kernels and sets the DAQP workspace up."""
    shield = so101_shield(ShieldConfig(step="compiled"))
    kernel = shield._kernel.kernel
    assert kernel.prepare_step.signatures and kernel.accept_solution.signatures
    assert shield.program.backend._model is not None
    assert shield.stats.steps == 0  # the warm-up step is not counted


def test_ee_twist_runs_the_numpy_step():
    shield = so101_shield(ShieldConfig(command_space="ee-twist"))
    assert shield.implementation == "numpy"


def test_kernel_state_does_not_leak_into_the_program_box():
    """After a narrowed compiled step, the program's box is the configured one again."""
    shield = so101_shield(ShieldConfig(command_limit=3.0))
    q = np.array([0.0, -0.5, 0.5, 0.3, 0.0])
    hazard = [Ellipsoid.sphere((0.3, 0.0, 0.1), 0.03)]
    shield.filter_joint_target(q, q + 0.01, hazard, target_bounds=(q - 0.001, q + 0.001))
    n = shield.program.n_u
    np.testing.assert_array_equal(shield.program.lower[:n], -3.0)
    np.testing.assert_array_equal(shield.program.upper[:n], 3.0)
