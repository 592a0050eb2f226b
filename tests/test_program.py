"""The barrier program against the CVXPY oracle, failure policies and bad input."""

import numpy as np
import pytest

from edge_runtime.robots import so101_shield
from edge_runtime.shield import BarrierProgram, BarrierRow, Ellipsoid, ShieldConfig
from profiling.barrier_bench import sample_states
from profiling.cvxpy_reference import CvxpyBarrierQP


@pytest.fixture(scope="module")
def samples():
    return sample_states(so101_shield(ShieldConfig(command_limit=3.0)), 40, seed=7)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
@pytest.mark.parametrize("space", ["joint-velocity", "ee-twist"])
def test_program_matches_cvxpy_oracle(samples, solver, space):
    shield = so101_shield(ShieldConfig(command_limit=3.0, solver=solver, command_space=space))
    oracle_shield = so101_shield(ShieldConfig(command_limit=3.0, command_space=space))
    oracle = CvxpyBarrierQP(oracle_shield.program, eps=1e-9)
    rng = np.random.default_rng(3)
    n_active = 0
    for s in samples:
        u_nom = s.u_nom if space == "joint-velocity" else rng.normal(scale=0.3, size=6)
        shield.reset(s.q, [s.hazard])
        oracle_shield.set_z(shield.z)
        r = shield.filter(s.q, u_nom, [s.hazard])
        oracle_shield.assemble(s.q, u_nom, [s.hazard])
        u_ref, status, _ = oracle.solve(oracle_shield.program)
        assert status in ("optimal", "optimal_inaccurate"), status
        assert r.status == "optimal"
        tol = 1e-7 if solver == "daqp" else 1e-5
        assert np.max(np.abs(r.command - u_ref)) < tol
        n_active += int(r.active.any())
        if space == "joint-velocity":
            assert np.all(np.abs(r.command) <= 3.0 + 1e-9)
    assert n_active > 5, "the samples must exercise active rows"


def test_all_inactive_returns_the_nominal_command():
    shield = so101_shield(ShieldConfig(command_limit=3.0))
    q = np.zeros(5)
    far = Ellipsoid.sphere([0.0, 0.6, 0.3], 0.03)
    u = np.array([0.1, -0.2, 0.1, 0.05, 0.0])
    r = shield.filter(q, u, [far])
    assert r.status == "optimal" and not r.active.any() and not r.corrected
    assert np.allclose(r.command, u, atol=1e-12)
    assert r.min_h > 0.2


def _infeasible_rows(shield):
    n, p = shield.space.n, len(shield.row_names)
    a_u = np.zeros((p, n))
    a_u[0, 0] = 1.0
    a_z = np.zeros((p, 3))  # no z freedom: the row must be met by u alone
    bias = np.full(p, 1.0)
    bias[0] = -10.0  # needs u_0 >= 10 but |u| <= 1
    return a_u, a_z, bias


@pytest.mark.parametrize("policy", ["nominal", "hold", "least-violation"])
def test_infeasible_program_follows_the_named_policy(policy):
    shield = so101_shield(ShieldConfig(command_limit=1.0, failure_policy=policy))
    u_nom = np.array([-0.5, 0.2, 0.1, 0.0, 0.3])
    a_u, a_z, bias = _infeasible_rows(shield)
    shield.program.load(u_nom, np.zeros((5, 3)), a_u, a_z, bias)
    r = shield.solve_loaded(u_nom, 0.0)
    assert r.status == "infeasible" and r.fallback == policy
    assert shield.stats.infeasible == 1 and shield.stats.fallbacks == {policy: 1}
    if policy == "nominal":
        assert np.allclose(r.command, u_nom)
    elif policy == "hold":
        assert np.allclose(r.command, 0.0)
    else:
        # Least violation pushes u_0 to its bound, the rest stays nominal.
        assert np.isclose(r.command[0], 1.0, atol=1e-6)
        assert np.allclose(r.command[1:], u_nom[1:], atol=1e-6)


def test_program_rows_interface_stacks_rows():
    prog = BarrierProgram(2, 2, command_weight=1.0, u_min=-1, u_max=1)
    rows = [BarrierRow(np.array([1.0, 0.0]), np.zeros(3), -0.5), BarrierRow(np.zeros(2), np.zeros(3), 1.0)]
    prog.load_rows(np.zeros(2), np.zeros((2, 3)), rows)
    sol = prog.solve()
    assert sol.found and np.allclose(sol.u, [0.5, 0.0]) and sol.active.tolist() == [True, False]
    with pytest.raises(ValueError, match="expected 2 barrier rows"):
        prog.load_rows(np.zeros(2), np.zeros((2, 3)), rows[:1])


@pytest.mark.parametrize(
    "q, u",
    [
        (np.array([0, np.nan, 0, 0, 0]), np.zeros(5)),
        (np.zeros(5), np.array([0, 0, np.inf, 0, 0])),
        (np.zeros(5), np.array([np.nan] * 5)),
        (np.zeros(4), np.zeros(5)),
    ],
)
def test_non_finite_or_misshapen_input_holds(q, u):
    shield = so101_shield()
    hz = Ellipsoid.sphere([0.2, 0.0, 0.1], 0.03)
    r = shield.filter(q, u, [hz])
    assert r.status == "invalid_input" and r.fallback == "hold"
    assert np.all(r.command == 0.0)
    assert shield.stats.invalid_inputs == 1


def test_joint_target_adapter_holds_on_nan_target():
    shield = so101_shield()
    q = np.zeros(5)
    target, r = shield.filter_joint_target(
        q, np.array([0.1, np.nan, 0, 0, 0]), [Ellipsoid.sphere([0, 0.6, 0.3], 0.03)]
    )
    assert r.status == "invalid_input"
    assert np.allclose(target, q)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"alpha": 0}, "alpha"),
        ({"dt": -1}, "dt"),
        ({"failure_policy": "pray"}, "failure_policy"),
        ({"solver": "gurobi"}, "solver"),
        ({"command_space": "torque"}, "command_space"),
        ({"command_limit": 0}, "command_limit"),
    ],
)
def test_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ShieldConfig(**kwargs)


def test_config_from_dict_names_unknown_keys():
    with pytest.raises(ValueError, match=r"device_maps/sim.yaml: shield: unknown key\(s\) \['alpah'\]"):
        ShieldConfig.from_dict({"alpah": 10}, where="device_maps/sim.yaml: shield")
    assert ShieldConfig.from_dict({"alpha": 5.0, "guards": ["gripper"]}).guards == ("gripper",)


def test_hazard_count_mismatch_is_an_error():
    shield = so101_shield()
    with pytest.raises(ValueError, match="1 hazard"):
        shield.filter(np.zeros(5), np.zeros(5), [Ellipsoid.sphere([0.2, 0, 0.1], 0.03)] * 2)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_the_least_violation_resolve_uses_the_configured_solver(solver, monkeypatch):
    """`solver: osqp` reaches the least-violation re-solve too (it once always called DAQP): the
    same answer, u_0 at its bound and the rest nominal, from the solver the map names."""
    from edge_runtime.shield import program as program_module

    used: list[str] = []
    solve = program_module.solve_problem
    monkeypatch.setattr(program_module, "solve_problem", lambda p, s: used.append(s) or solve(p, s))
    shield = so101_shield(ShieldConfig(command_limit=1.0, failure_policy="least-violation", solver=solver))
    u_nom = np.array([-0.5, 0.2, 0.1, 0.0, 0.3])
    a_u, a_z, bias = _infeasible_rows(shield)
    shield.program.load(u_nom, np.zeros((5, 3)), a_u, a_z, bias)
    r = shield.solve_loaded(u_nom, 0.0)
    assert used == [solver] and r.fallback == "least-violation"
    assert np.isclose(r.command[0], 1.0, atol=1e-5) and np.allclose(r.command[1:], u_nom[1:], atol=1e-5)
