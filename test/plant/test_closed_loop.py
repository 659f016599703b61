"""Receding-horizon closed loop, and the dense QP against the sparse form eq:classic_mpc_cons."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_cloud.mpc.sparse import build_sparse_mpc
from mpc_privacy_cloud.qp import QPStatus, solve_qp
from mpc_privacy_plant.closed_loop import (
    ClosedLoopError,
    ControlStep,
    DenseMPCController,
    run_closed_loop,
)
from mpc_privacy_plant.models import Scenario, load_model, random_stable_model


@pytest.mark.parametrize(("n", "m", "p", "N", "seed"),
                         [(3, 1, 1, 4, 0), (4, 2, 2, 8, 1), (5, 2, 3, 6, 2), (2, 2, 1, 10, 3)])
def test_dense_qp_equals_sparse_form(n: int, m: int, p: int, N: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    model = random_stable_model(n, m, p, rng=rng)
    dense = model.dense(N)
    sparse = build_sparse_mpc(model.A, model.B, model.C, model.Q, model.R, model.P, N,
                              u_min=model.u_min, u_max=model.u_max, y_min=model.y_min, y_max=model.y_max)
    active_seen = False
    for scale in (0.3, 1.0, 3.0, 10.0, 20.0):           # from unconstrained to active bounds
        x0 = scale * rng.standard_normal(n)
        rd = solve_qp(dense.H, dense.linear_term(x0), dense.G, dense.rhs(x0))
        rs = sparse.solve(x0)
        if not rd.ok:                                   # large x0 may violate the output bounds
            assert rs.qp.status == rd.status == QPStatus.PRIMAL_INFEASIBLE
            continue
        assert rs.qp.ok
        active_seen |= bool(np.any(rd.y > 1e-6))      # a positive multiplier: an active bound
        # Both IPMs stop at 1e-9 (scaled) on strongly convex problems (R = I ⇒ λ_min(H) ≥ 2,
        # ‖H‖ ≲ 1e2): the minimisers agree to ~1e-8; 1e-6 leaves margin for active sets.
        np.testing.assert_allclose(rd.x, rs.z, atol=1e-6)
        # The sparse objective is the full cost J; the dense one omits x0ᵀYx0.
        assert rs.qp.objective == pytest.approx(rd.objective + x0 @ dense.Y @ x0, rel=1e-7, abs=1e-8)
        # The sparse state trajectory is the simulated one.
        x = x0.copy()
        for k in range(N):
            np.testing.assert_allclose(rs.x[k], x, atol=1e-6)
            x = model.A @ x + model.B @ rs.u[k]
    assert active_seen, "no case with an active bound: the comparison would be too easy"


def test_default_tank_dense_equals_sparse() -> None:
    model = load_model()
    N = 20
    dense = model.dense(N)
    sparse = build_sparse_mpc(model.A, model.B, model.C, model.Q, model.R, model.P, N,
                              u_min=model.u_min, u_max=model.u_max, y_min=model.y_min, y_max=model.y_max)
    rd = solve_qp(dense.H, dense.linear_term(model.x0), dense.G, dense.rhs(model.x0))
    rs = sparse.solve(model.x0)
    assert rd.ok and rs.qp.ok
    # cond(H) of the tank at N = 20 is ~1e3 (slow poles, small B): agreement ~1e-7 at eps 1e-9.
    np.testing.assert_allclose(rd.x, rs.z, atol=1e-5)


class _Recorder:
    """Wraps the default controller and records the state handed to it at each step."""

    def __init__(self, model, N: int) -> None:
        self.inner = DenseMPCController(model, N)
        self.seen: list[np.ndarray] = []

    def __call__(self, k: int, x: np.ndarray) -> ControlStep:
        self.seen.append(x.copy())
        return self.inner(k, x)


def test_timing_qp_of_step_k_uses_x_k() -> None:
    model = load_model()                                  # authors: disturbance from k = 100
    N, K = 5, 130
    rec = _Recorder(model, N)
    res = run_closed_loop(model, N, K, controller=rec)
    np.testing.assert_array_equal(np.array(rec.seen), res.x[:K])    # step k saw x_k, not x_{k−1}
    dense = model.dense(N)
    late_differs = False
    for k in (0, 1, 2, 50, 100, 101, 129):
        ref = solve_qp(dense.H, dense.linear_term(res.x[k]), dense.G, dense.rhs(res.x[k]))
        # Same QP, fresh solver vs in-place updated one: agree to the 1e-9 IPM tolerance.
        np.testing.assert_allclose(res.u[k], ref.x[:2], atol=1e-7)
        if k:
            late = solve_qp(dense.H, dense.linear_term(res.x[k - 1]), dense.G, dense.rhs(res.x[k - 1]))
            late_differs |= bool(np.abs(late.x[:2] - res.u[k]).max() > 1e-4)
    assert late_differs, "the one-sample-late feedback of the authors' code must give other inputs"
    # Plant update x⁺ = A x + B(u + d) with the scenario's input disturbance.
    d = np.array([model.disturbance(k) for k in range(K)])
    np.testing.assert_allclose(res.x[1:], res.x[:-1] @ model.A.T + (res.u + d) @ model.B.T, atol=1e-13)
    np.testing.assert_allclose(res.d, d, rtol=1e-14)   # vectorised vs scalar power: 1 ulp
    np.testing.assert_allclose(res.y, res.x @ model.C.T, atol=1e-15)


@pytest.mark.parametrize("scenario", ["authors", "paper"])
def test_constraints_hold_at_every_step(scenario: str) -> None:
    model = load_model(scenario=scenario)
    res = run_closed_loop(model, 5, 500)
    tol = 1e-6      # IPM feasibility 1e-9 on O(1) bounds
    assert np.all(res.u <= model.u_max + tol) and np.all(res.u >= model.u_min - tol)
    assert np.all(res.y[1:] <= model.y_max + tol) and np.all(res.y[1:] >= model.y_min - tol)
    assert res.constraint_violations == 0 and res.fallbacks == 0
    assert all(s is QPStatus.SOLVED for s in res.statuses)
    assert res.max_abs_u == pytest.approx(1.0, abs=1e-6)      # the disturbance saturates the pumps
    assert np.all(res.step_time > 0) and np.all(res.solve_time > 0)
    assert np.all(res.solve_time <= res.step_time)


def test_infeasible_output_bounds_fall_back_to_input_bounds() -> None:
    model = load_model()
    start = Scenario(name="overfull", x0=np.array([6.0, 0.0, 0.0, 0.0]), disturbance_start=0,
                     disturbance_amplitude=np.zeros(2), disturbance_decay=1.0)
    res = run_closed_loop(model, 5, 40, scenario=start)    # y1 = 3 > 2 cannot be fixed in one step
    assert res.fallbacks > 0 and res.statuses[0] is QPStatus.PRIMAL_INFEASIBLE
    assert res.output_violations > 0 and res.input_violations == 0
    assert res.constraint_violations == res.output_violations


def test_plain_array_controller_and_bad_output() -> None:
    model = random_stable_model(3, 2, 2, rng=np.random.default_rng(4))
    res = run_closed_loop(model, 3, 10, controller=lambda k, x: np.zeros(2))
    np.testing.assert_allclose(res.x[-1], np.linalg.matrix_power(model.A, 10) @ model.x0, atol=1e-12)
    assert res.statuses == (None,) * 10 and np.all(np.isnan(res.solve_time))
    with pytest.raises(ClosedLoopError, match="size 3"):
        run_closed_loop(model, 3, 5, controller=lambda k, x: np.zeros(3))
    with pytest.raises(ClosedLoopError, match="finite"):
        run_closed_loop(model, 3, 5, controller=lambda k, x: np.full(2, np.nan))


def test_metrics_definitions() -> None:
    model = load_model()
    res = run_closed_loop(model, 5, 50)
    K = 50
    sq = sum(res.y[k] @ res.y[k] for k in range(1, K + 1))
    assert res.rmse == pytest.approx(np.sqrt(sq / K), rel=1e-12)
    per_sample = [np.sqrt((res.x[k, 0] ** 2 + res.x[k, 1] ** 2) / 2) for k in range(K + 1)]
    assert res.rmse_authors == pytest.approx(np.mean(per_sample), rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["authors", "paper"])
def test_longer_horizon_gives_smaller_rmse(scenario: str) -> None:
    model = load_model(scenario=scenario)
    runs = {N: run_closed_loop(model, N, 500) for N in (5, 20, 50)}
    e = {N: r.rmse for N, r in runs.items()}
    assert e[5] > e[20] > e[50]
    a = {N: r.rmse_authors for N, r in runs.items()}
    assert a[5] > a[20] > a[50]
    assert all(r.constraint_violations == 0 for r in runs.values())
