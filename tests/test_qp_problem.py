"""`QPProblem` and `solve_problem`: DAQP and OSQP give CVXPY's answer on the same value (boxed
variables first, then rows), and both say so when there is none."""

import numpy as np
import pytest

from edge_runtime.shield.backends import SolveStatus
from edge_runtime.shield.backends.problem import INF, QPProblem, solve_problem

cp = pytest.importorskip("cvxpy", reason="CVXPY is the test oracle (test extra)")


def _random_problem(rng, n=6, m=4, b=3) -> QPProblem:
    root = rng.normal(size=(n, n))
    p = root @ root.T + 0.5 * np.eye(n)
    x0 = rng.normal(size=n)  # a point inside every bound: the problem is feasible
    a = rng.normal(size=(m, n))
    lower = np.concatenate((x0[:b] - rng.uniform(0.1, 1, b), a @ x0 - rng.uniform(0.1, 1, m)))
    upper = np.concatenate((x0[:b] + rng.uniform(0.1, 1, b), a @ x0 + rng.uniform(0.1, 1, m)))
    upper[b] = INF  # a one-sided row, as the barrier rows are
    return QPProblem(p, rng.normal(size=n) * 3, a, lower, upper)


def _oracle(p: QPProblem) -> np.ndarray:
    x = cp.Variable(len(p.q))
    b = p.n_box
    cons = [x[:b] >= p.lower[:b], x[:b] <= p.upper[:b], p.A @ x >= p.lower[b:]]
    cons += [p.A[i] @ x <= p.upper[b + i] for i in range(len(p.A)) if p.upper[b + i] < INF]
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(p.P)) + p.q @ x), cons).solve(solver=cp.CLARABEL)
    return np.asarray(x.value)


@pytest.mark.parametrize("seed", range(5))
def test_both_solvers_give_the_oracles_minimizer(seed):
    problem = _random_problem(np.random.default_rng(seed))
    want = _oracle(problem)
    for solver in ("daqp", "osqp"):
        x, status, iters = solve_problem(problem, solver)
        assert status == SolveStatus.OPTIMAL and x is not None and iters >= 0
        assert np.max(np.abs(x - want)) < 1e-5, solver


def test_an_infeasible_problem_has_no_solution_from_either():
    a = np.array([[1.0, 0.0]])
    problem = QPProblem(
        np.eye(2), np.zeros(2), a, np.array([-1.0, 5.0]), np.array([1.0, INF])
    )  # x0 <= 1, x0 >= 5
    for solver in ("daqp", "osqp"):
        x, status, _ = solve_problem(problem, solver)
        assert x is None and status in (SolveStatus.INFEASIBLE, SolveStatus.SOLVER_ERROR), solver


def test_a_misshapen_problem_or_an_unknown_solver_is_refused_by_name():
    with pytest.raises(ValueError, match="do not agree"):
        QPProblem(np.eye(3), np.zeros(2), np.zeros((1, 2)), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="bounds for"):
        QPProblem(np.eye(2), np.zeros(2), np.zeros((1, 2)), np.zeros(5), np.zeros(5))
    ok = QPProblem(np.eye(2), np.zeros(2), np.zeros((0, 2)), np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="unknown QP solver 'gurobi'"):
        solve_problem(ok, "gurobi")
