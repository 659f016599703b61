"""Tests of the Clarabel QP back-end (mpc_privacy_cloud.qp)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg as sla
from qp_helpers import qp_with_known_kkt, random_spd
from scipy.optimize import lsq_linear

from mpc_privacy_cloud.qp import ClarabelQPSolver, QPInputError, QPResult, QPStatus, solve_qp


def test_known_kkt_solution_recovered() -> None:
    rng = np.random.default_rng(0)
    H, G, q, b, x_star, y_star = qp_with_known_kkt(rng, nv=8, nc=12, n_active=4)
    res = solve_qp(H, q, G, b)
    assert isinstance(res, QPResult)
    assert res.status is QPStatus.SOLVED and res.ok
    # Strict complementarity, SPD H (cond < 1e3) and eps = 1e-9: the IPM solution is
    # accurate to ~1e-8; 1e-6 leaves margin for the conditioning.
    np.testing.assert_allclose(res.x, x_star, atol=1e-6)
    np.testing.assert_allclose(res.y, y_star, atol=1e-6)
    assert res.objective == pytest.approx(0.5 * x_star @ H @ x_star + q @ x_star, rel=1e-8, abs=1e-8)
    assert res.primal_residual < 1e-7 and res.dual_residual < 1e-7
    assert res.iterations > 0 and res.solve_time > 0
    assert np.all(res.y >= -1e-12)


def test_box_constrained_least_squares_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    A = rng.standard_normal((20, 6))
    t = 3.0 * rng.standard_normal(20)
    lo, hi = -0.3 * np.ones(6), 0.4 * np.ones(6)
    ref = lsq_linear(A, t, bounds=(lo, hi), method="bvls", tol=1e-14)
    H = A.T @ A
    G = np.vstack([np.eye(6), -np.eye(6)])
    res = solve_qp(H, -A.T @ t, G, np.concatenate([hi, -lo]))
    assert res.ok
    # cond(AᵀA) of a 20x6 Gaussian matrix is ~10; both solvers reach ~1e-9.
    np.testing.assert_allclose(res.x, ref.x, atol=1e-7)
    assert np.any(np.isclose(np.abs(res.x), 0.3) | np.isclose(res.x, 0.4)), "bounds should be active"


def test_empty_constraint_matrix_is_unconstrained_minimum() -> None:
    rng = np.random.default_rng(2)
    H = random_spd(rng, 5)
    q = rng.standard_normal(5)
    solver = ClarabelQPSolver(H, np.zeros((0, 5)))
    res = solver.solve(q, np.zeros(0))
    assert res.ok and res.y.shape == (0,) and res.primal_residual == 0.0
    np.testing.assert_allclose(res.x, -sla.solve(H, q, assume_a="pos"), atol=1e-9)
    q2 = rng.standard_normal(5)
    np.testing.assert_allclose(solver.solve(q2, []).x, -sla.solve(H, q2, assume_a="pos"), atol=1e-9)


def test_in_place_update_equals_fresh_solve() -> None:
    rng = np.random.default_rng(3)
    H, G, _, _, _, _ = qp_with_known_kkt(rng, nv=10, nc=16, n_active=3)
    solver = ClarabelQPSolver(H, G)
    for _ in range(5):
        q = rng.standard_normal(10)
        b = rng.uniform(0.1, 1.0, 16)   # b > 0: zero is strictly feasible
        updated = solver.solve(q, b)
        fresh = solve_qp(H, q, G, b)
        assert updated.ok and fresh.ok
        # Both stop at the same 1e-9 tolerances on an SPD problem: agree to ~1e-8.
        np.testing.assert_allclose(updated.x, fresh.x, atol=1e-7)
        assert updated.objective == pytest.approx(fresh.objective, rel=1e-7, abs=1e-9)


def test_primal_infeasible() -> None:
    res = solve_qp(np.eye(2), [1.0, 0.0], [[1.0, 0.0], [-1.0, 0.0]], [-1.0, -1.0])  # x1 <= -1 and x1 >= 1
    assert res.status is QPStatus.PRIMAL_INFEASIBLE
    assert not res.ok and np.isnan(res.objective)


def test_dual_infeasible_unbounded() -> None:
    H = np.diag([1.0, 0.0])                      # no curvature along x2, q pushes x2 → +∞
    res = solve_qp(H, [0.0, -1.0], [[1.0, 0.0]], [1.0])
    assert res.status is QPStatus.DUAL_INFEASIBLE and not res.ok


def test_iteration_limit_reported() -> None:
    rng = np.random.default_rng(4)
    H, G, q, b, _, _ = qp_with_known_kkt(rng, nv=8, nc=12, n_active=4)
    res = solve_qp(H, q, G, b, max_iter=1)
    assert res.status is QPStatus.MAX_ITERATIONS and not res.ok


def test_non_finite_data_gives_invalid_input() -> None:
    solver = ClarabelQPSolver(np.eye(2), np.eye(2))
    res = solver.solve([np.nan, 0.0], [1.0, 1.0])
    assert res.status is QPStatus.INVALID_INPUT and not res.ok and np.all(np.isnan(res.x))
    res = solver.solve([0.0, 0.0], [np.inf, 1.0])
    assert res.status is QPStatus.INVALID_INPUT
    assert solver.solve([1.0, 1.0], [1.0, 1.0]).ok   # the solver is still usable afterwards


@pytest.mark.parametrize(
    ("H", "G", "match"),
    [
        (np.ones((2, 3)), np.eye(3), "square"),
        (np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(2), "symmetric"),
        (np.diag([1.0, -1.0]), np.eye(2), "positive semidefinite"),
        (np.eye(2), np.eye(3), "columns"),
        (np.array([[np.nan, 0.0], [0.0, 1.0]]), np.eye(2), "non-finite"),
    ],
)
def test_bad_structure_raises(H: np.ndarray, G: np.ndarray, match: str) -> None:
    with pytest.raises(QPInputError, match=match):
        ClarabelQPSolver(H, G)


def test_wrong_vector_sizes_raise() -> None:
    solver = ClarabelQPSolver(np.eye(2), np.eye(2))
    with pytest.raises(QPInputError, match="q must have 2"):
        solver.solve([1.0], [1.0, 1.0])
    with pytest.raises(QPInputError, match="b must have 2"):
        solver.solve([1.0, 1.0], [1.0])


def test_result_is_frozen() -> None:
    res = solve_qp(np.eye(1), [1.0], [[1.0]], [1.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.status = QPStatus.SOLVED  # type: ignore[misc]


def test_equality_constraints_match_kkt_solve() -> None:
    rng = np.random.default_rng(5)
    H = random_spd(rng, 6)
    E = rng.standard_normal((2, 6))
    q, e = rng.standard_normal(6), rng.standard_normal(2)
    # Equality-constrained QP: the KKT system [[H, Eᵀ], [E, 0]] [x; λ] = [−q; e] solves it.
    kkt = np.block([[H, E.T], [E, np.zeros((2, 2))]])
    sol = np.linalg.solve(kkt, np.concatenate([-q, e]))
    loose = np.full(3, 1e3)                           # inactive inequality rows
    res = solve_qp(H, q, rng.standard_normal((3, 6)), loose, e, A_eq=E)
    assert res.ok and res.y_eq.shape == (2,)
    # KKT matrix of a well-conditioned SPD H and Gaussian E: cond ~ 1e2; 1e-7 is ample.
    np.testing.assert_allclose(res.x, sol[:6], atol=1e-7)
    np.testing.assert_allclose(res.y_eq, sol[6:], atol=1e-6)
    np.testing.assert_allclose(res.y, 0.0, atol=1e-8)
    with pytest.raises(QPInputError, match="b_eq"):
        ClarabelQPSolver(H, np.zeros((0, 6)), A_eq=E).solve(q, [])


def test_time_limit_reported() -> None:
    rng = np.random.default_rng(6)
    H, G, q, b, _, _ = qp_with_known_kkt(rng, nv=60, nc=120, n_active=10)
    # 0.1 µs cannot cover even the set-up of one interior-point iteration on a 60-variable QP.
    res = solve_qp(H, q, G, b, time_limit=1e-7)
    assert res.status is QPStatus.MAX_TIME and not res.ok
    with pytest.raises(QPInputError, match="time_limit"):
        ClarabelQPSolver(H, G, time_limit=0.0)
