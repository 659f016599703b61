"""Tests of the DAQP QP back-end (mpc_privacy_cloud.qp.DaqpQPSolver) and its wiring into the cloud."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from conftest import TEST_DOMAIN_ID
from qp_helpers import qp_with_known_kkt, random_spd

from mpc_privacy_cloud.protocol import AnswerStatus, CloudAnswer
from mpc_privacy_cloud.qp import (
    QP_BACKENDS,
    ClarabelQPSolver,
    DaqpQPSolver,
    QPInputError,
    QPStatus,
    make_qp_solver,
    solve_qp,
)
from mpc_privacy_cloud.service import CloudService, StructureError
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.mechanisms.dense import DenseMechanism, relative_error
from mpc_privacy_plant.mechanisms.refine import KKTPolisher
from mpc_privacy_plant.models import load_model

EPS = np.finfo(float).eps




# -- random strictly convex QPs ---------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_random_qp_equals_kkt_point_and_clarabel(seed: int) -> None:
    rng = np.random.default_rng(seed)
    nv, nc = 12, 20
    H, G, q, b, x_star, y_star = qp_with_known_kkt(rng, nv, nc, n_active=int(rng.integers(1, 8)))
    res = DaqpQPSolver(H, G).solve(q, b)
    assert res.status is QPStatus.SOLVED and res.ok
    # The active-set answer solves the KKT system of the right active set exactly up to rounding:
    # cond(H) ≲ 1e3 and Gaussian active rows give errors ~1e3·1e-16·‖x‖; 1e-9 leaves 3 orders.
    np.testing.assert_allclose(res.x, x_star, atol=1e-9)
    np.testing.assert_allclose(res.y, y_star, atol=1e-9)
    assert res.primal_residual < 1e-9 and res.dual_residual < 1e-9
    assert res.objective == pytest.approx(0.5 * x_star @ H @ x_star + q @ x_star, rel=1e-12, abs=1e-12)
    assert res.iterations >= 1 and res.solve_time > 0
    # Clarabel (eps 1e-9, an interior point) reaches ~1e-8 on these: they agree to its accuracy.
    clar = solve_qp(H, q, G, b)
    np.testing.assert_allclose(res.x, clar.x, atol=1e-6)


def test_in_place_updates_warm_start_and_equal_fresh_solves() -> None:
    rng = np.random.default_rng(10)
    H, G, _, _, _, _ = qp_with_known_kkt(rng, nv=10, nc=16, n_active=3)
    solver = DaqpQPSolver(H, G)
    for _ in range(6):
        q = 3.0 * rng.standard_normal(10)
        b = rng.uniform(0.1, 1.0, 16)  # b > 0: zero is strictly feasible
        updated, fresh = solver.solve(q, b), DaqpQPSolver(H, G).solve(q, b)
        assert updated.ok and fresh.ok
        # Same active set, same exact KKT solve: equal to rounding (cond ≲ 1e3).
        np.testing.assert_allclose(updated.x, fresh.x, atol=1e-10)


def test_empty_constraint_matrix_is_unconstrained_minimum() -> None:
    rng = np.random.default_rng(2)
    H = random_spd(rng, 5)
    solver = DaqpQPSolver(H, np.zeros((0, 5)))
    for _ in range(2):
        q = rng.standard_normal(5)
        res = solver.solve(q, [])
        assert res.ok and res.y.shape == (0,) and res.primal_residual == 0.0
        # One Cholesky solve with cond(H) ≲ 1e2: rounding ~1e-14.
        np.testing.assert_allclose(res.x, -sla.solve(H, q, assume_a="pos"), atol=1e-12)


def test_primal_infeasible_then_usable_again() -> None:
    solver = DaqpQPSolver(np.eye(2), [[1.0, 0.0], [-1.0, 0.0]])
    res = solver.solve([1.0, 0.0], [-1.0, -1.0])  # x1 <= -1 and x1 >= 1
    assert res.status is QPStatus.PRIMAL_INFEASIBLE and not res.ok and np.isnan(res.objective)
    res = solver.solve([-5.0, 0.0], [1.0, 1.0])  # the working set is reset after the failure
    assert res.status is QPStatus.SOLVED
    np.testing.assert_allclose(res.x, [1.0, 0.0], atol=1e-12)


def test_limits_are_reported() -> None:
    rng = np.random.default_rng(4)
    H, G, q, b, _, _ = qp_with_known_kkt(rng, nv=8, nc=12, n_active=4)
    assert DaqpQPSolver(H, G, max_iter=1).solve(q, b).status is QPStatus.MAX_ITERATIONS
    H, G, q, b, _, _ = qp_with_known_kkt(rng, nv=60, nc=120, n_active=40)
    # DAQP reads its clock every few dozen working-set changes (observed: 32); this QP needs
    # ≥ 40 of them, and 1 ns cannot cover even the first.
    assert DaqpQPSolver(H, G, time_limit=1e-9).solve(q, b).status is QPStatus.MAX_TIME
    with pytest.raises(QPInputError, match="time_limit"):
        DaqpQPSolver(H, G, time_limit=0.0)
    with pytest.raises(QPInputError, match="max_iter"):
        DaqpQPSolver(H, G, max_iter=0)
    with pytest.raises(QPInputError, match="eps"):
        DaqpQPSolver(H, G, eps=-1.0)


def test_non_finite_data_gives_invalid_input_as_clarabel() -> None:
    for cls in (DaqpQPSolver, ClarabelQPSolver):
        solver = cls(np.eye(2), np.eye(2))
        res = solver.solve([np.nan, 0.0], [1.0, 1.0])
        assert res.status is QPStatus.INVALID_INPUT and not res.ok and np.all(np.isnan(res.x))
        assert solver.solve([0.0, 0.0], [np.inf, 1.0]).status is QPStatus.INVALID_INPUT
        assert solver.solve([0.0, 0.0], [np.nan, 1.0]).status is QPStatus.INVALID_INPUT  # DAQP would ignore it
        assert solver.solve([1.0, 1.0], [1.0, 1.0]).ok


@pytest.mark.parametrize(
    ("H", "G", "match"),
    [
        (np.ones((2, 3)), np.eye(3), "square"),
        (np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(2), "symmetric"),
        (np.diag([1.0, -1.0]), np.eye(2), "positive semidefinite"),
        (np.eye(2), np.eye(3), "columns"),
        (np.array([[np.nan, 0.0], [0.0, 1.0]]), np.eye(2), "non-finite"),
        (np.zeros((0, 0)), np.zeros((0, 0)), "no variables"),
        (np.zeros(3), np.eye(3), "2-D"),
    ],
)
def test_bad_structure_raises_as_clarabel(H: np.ndarray, G: np.ndarray, match: str) -> None:
    for cls in (DaqpQPSolver, ClarabelQPSolver):
        with pytest.raises(QPInputError, match=match):
            cls(H, G)


def test_singular_hessian_is_refused_with_a_clear_error() -> None:
    # PSD but singular (Clarabel solves it; DAQP's Cholesky-based method cannot).
    H = np.diag([1.0, 0.0])
    G = np.array([[0.0, -1.0]])
    assert ClarabelQPSolver(H, G).solve([1.0, 1.0], [1.0]).ok
    with pytest.raises(QPInputError, match=r"singular.*clarabel"):
        DaqpQPSolver(H, G)
    # Nearly singular: λ_min/λ_max = 1e-14 < SINGULAR_RCOND.
    with pytest.raises(QPInputError, match="singular"):
        DaqpQPSolver(np.diag([1.0, 1e-14]), G)


def test_wrong_vector_sizes_raise() -> None:
    solver = DaqpQPSolver(np.eye(2), np.eye(2))
    with pytest.raises(QPInputError, match="q must have 2"):
        solver.solve([1.0], [1.0, 1.0])
    with pytest.raises(QPInputError, match="b must have 2"):
        solver.solve([1.0, 1.0], [1.0])


def test_factory() -> None:
    assert QP_BACKENDS[0] == "clarabel"
    assert isinstance(make_qp_solver("clarabel", np.eye(2), np.eye(2), direct_solve_method="qdldl"),
                      ClarabelQPSolver)
    assert isinstance(make_qp_solver("daqp", np.eye(2), np.eye(2), eps=1e-8), DaqpQPSolver)
    with pytest.raises(ValueError, match="unknown QP back-end 'gurobi'"):
        make_qp_solver("gurobi", np.eye(2), np.eye(2))
    # OSQP is an optional back-end (issue 12): built when installed, a clear error when not; the
    # cloud itself does not offer it
    from mpc_privacy_cloud.qp import OsqpQPSolver, osqp_available

    assert "osqp" not in QP_BACKENDS
    if osqp_available():
        assert isinstance(make_qp_solver("osqp", np.eye(2), np.eye(2)), OsqpQPSolver)
    else:
        with pytest.raises(ModuleNotFoundError, match="osqp"):
            make_qp_solver("osqp", np.eye(2), np.eye(2))


# -- the quadruple tank, plain and transformed (paper keys) ------------------------------------


@pytest.fixture(scope="module")
def model():
    return load_model()


@pytest.mark.parametrize("N", [5, 20, 50])
def test_quadruple_tank_plain_and_transformed_match_certified_reference(model, N: int) -> None:
    steps = 25
    mpc = model.dense(N)
    loop = run_closed_loop(model, N, steps)
    mech = DenseMechanism("affine_permuted", mpc, spec="paper", seed=N, refine=False)
    structure = mech.structure()
    plain = DaqpQPSolver(mpc.H, mpc.G)
    transformed = DaqpQPSolver(structure.H, structure.G)
    clarabel_tr = ClarabelQPSolver(structure.H, structure.G, eps=1e-9)
    reference = ClarabelQPSolver(mpc.H, mpc.G, eps=1e-10, max_iter=400)
    polisher = KKTPolisher(mpc.H, mpc.G)
    err_plain, err_tr, err_clar, active = [], [], [], 0
    for k in range(steps):
        x = loop.x[k]
        q, b = mech.plain_data(x)
        ref = reference.solve(q, b)
        certified = polisher.polish(ref.x, q, b)
        assert certified.refined  # the reference is the certified (KKT-polished) optimiser
        res = plain.solve(q, b)
        assert res.status is QPStatus.SOLVED
        active += int(np.any(res.y > 0))
        err_plain.append(relative_error(res.x, certified.z))
        inst = mech.instance(k, x)
        res_tr = transformed.solve(inst.f, inst.e)
        assert res_tr.status is QPStatus.SOLVED
        err_tr.append(relative_error(mech.recover(k, res_tr.x).z_raw, certified.z))
        clar = clarabel_tr.solve(inst.f, inst.e)
        err_clar.append(relative_error(mech.recover(k, clar.x).z_raw, certified.z) if clar.ok else np.inf)
    assert active >= 1, "the trajectory should reach the constraints (else the test is trivial)"
    # Plain: cond(H) ≈ 1.4 and an exact active-set solve: errors are rounding, ~1e-15.
    assert max(err_plain) < 1e-12
    # Transformed: DAQP solves the active set's KKT system for ζ exactly up to rounding,
    # ≈ cond(H̃)·u relative; z = Rζ + r maps it back. These keys give cond(H̃) ≈ 1e2, 8e3, 2.5e5
    # at N = 5, 20, 50 and errors 2e-12, 7e-11, 5e-10; the bound 1e3·cond(H̃)·u (floor 1e-9)
    # is ≥ 100× above them, and still far below Clarabel's unpolished errors (5e-3 … 8e-3).
    tol = max(1e-9, 1e3 * np.linalg.cond(structure.H) * EPS)
    assert max(err_tr) < tol, (max(err_tr), tol)
    # ... and DAQP is at least as accurate as Clarabel on the same transformed instances.
    assert max(err_tr) <= max(err_clar)


# -- the cloud service and node wiring ---------------------------------------------------------


def test_cloud_service_daqp_answers_and_names_its_backend(model) -> None:
    mpc = model.dense(10)
    mech = DenseMechanism("affine_permuted", mpc, spec="paper", seed=1, refine=False)
    s = mech.structure()
    daqp_cloud, clarabel_cloud = CloudService(backend="daqp"), CloudService()
    for cloud in (daqp_cloud, clarabel_cloud):
        cloud.set_structure(s.epoch, s.H, s.G)
    assert daqp_cloud.active_backend == "daqp" and daqp_cloud.fallback_reason == ""
    inst = mech.instance(0, model.x0)
    a, c = daqp_cloud.solve(0, s.epoch, inst.f, inst.e), clarabel_cloud.solve(0, s.epoch, inst.f, inst.e)
    assert a.ok and a.solver == "daqp" and c.solver == "clarabel"
    # Both map back to the same plain optimiser (Clarabel to its ~1e-2 unpolished accuracy on H̃).
    assert relative_error(mech.recover(0, a.zeta).z_raw, mech.recover(0, c.zeta).z_raw) < 5e-2
    bad = daqp_cloud.solve(1, s.epoch, np.full(s.H.shape[0], np.nan), inst.e)
    assert bad.status is AnswerStatus.INVALID_INPUT and bad.solver == "daqp"
    with pytest.raises(ValueError, match="unknown QP back-end"):
        CloudService(backend="osqp")


def test_cloud_service_falls_back_to_clarabel_on_a_singular_hessian() -> None:
    cloud = CloudService(backend="daqp")
    H = np.diag([1.0, 0.0])
    cloud.set_structure(3, H, np.array([[0.0, -1.0]]))
    assert cloud.active_backend == "clarabel" and "singular" in cloud.fallback_reason
    answer = cloud.solve(0, 3, np.array([1.0, 1.0]), np.array([1.0]))
    assert answer.ok and answer.solver == "clarabel"
    np.testing.assert_allclose(answer.zeta, [-1.0, -1.0], atol=1e-6)  # Clarabel eps 1e-9, cond-free 2×2
    # The next, regular structure is DAQP's again.
    cloud.set_structure(4, np.eye(2), np.zeros((0, 2)))
    assert cloud.active_backend == "daqp" and cloud.fallback_reason == ""
    with pytest.raises(StructureError, match="positive semidefinite"):  # refused by both back-ends
        cloud.set_structure(5, np.diag([1.0, -1.0]), np.zeros((0, 2)))


def test_solution_message_carries_the_backend() -> None:
    from mpc_privacy_cloud.ros.msg_convert import answer_to_msg

    msg = answer_to_msg(CloudAnswer(1, 0, AnswerStatus.SOLVED, zeta=np.zeros(2), solver="daqp"))
    assert msg.solver == "daqp"


@pytest.mark.ros
def test_session_with_daqp_cloud_equals_plain_closed_loop(tmp_path, model) -> None:
    from mpc_privacy_attack.system.session import SessionConfig, run_session

    seen: dict[str, object] = {}

    def observe(nodes: dict) -> None:
        seen["solver"] = nodes["cloud"].params["solver"]
        seen["active"] = nodes["cloud"].service.active_backend

    config = SessionConfig(mechanism="affine_permuted", horizon=10, steps=60, seed=11, domain_id=TEST_DOMAIN_ID,
                           progress=False, record=False, eavesdrop=False, cloud_solver="daqp")
    summary = run_session(config, tmp_path, observer=observe)
    assert summary["callback_errors"] == {}
    assert seen == {"solver": "daqp", "active": "daqp"}
    assert summary["steps"] == 60
    assert summary["fallbacks"] == 0 and summary["constraint_violations"] == 0
    # The plain loop solves with Clarabel at 1e-9 then the proxy polishes; DAQP's answers are
    # exact on their active set (≤ 1e-9 relative at N = 10): outputs agree to far below 1e-6.
    assert summary["max_abs_dy_vs_plain"] < 1e-6
