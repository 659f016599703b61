"""The QP back-end contract (issue 13 item 4): protocol, registry, one Hessian check, one default tolerance.

Every registered back-end is exercised here; one whose package is not installed (OSQP outside
``make bench``) is skipped with the reason.
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg as sla

import mpc_privacy_cloud.qp as qp
from mpc_privacy_cloud.errors import (
    BackendUnavailableError,
    HessianError,
    MpcPrivacyError,
    QPInputError,
    StructureError,
    UnknownBackendError,
)
from mpc_privacy_cloud.mpc.separate import SeparateCloudMPC
from mpc_privacy_cloud.mpc.sparse import SparseMPC
from mpc_privacy_cloud.qp import (
    DEFAULT_EPS,
    BackendInfo,
    CheckedHessian,
    QPBackend,
    QPStatus,
    available,
    backend_info,
    backends,
    check_hessian,
    make_qp_solver,
)
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.mechanisms import DenseMechanism, SeparateMechanism, make_mechanism
from mpc_privacy_plant.models import load_model


def _installed(name: str) -> str:
    """``name`` when its package is importable, else skip the test with the reason."""
    if name not in available():
        pytest.skip(f"QP back-end {name!r} not installed ({backend_info(name).module}; requirements/bench.txt)")
    return name


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    M = rng.standard_normal((n, n))
    return M @ M.T + n * np.eye(n)  # eigenvalues in [n, ~5n]: cond(H) ≲ 10


def _qp(seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A strictly convex QP with a box and random rows, several of them active at the optimum."""
    rng = np.random.default_rng(seed)
    n = 6
    H = _spd(rng, n)
    G = np.vstack([np.eye(n), -np.eye(n), rng.standard_normal((4, n))])
    b = np.concatenate([np.full(n, 0.5), np.full(n, 0.5), np.full(4, 0.2)])
    q = 8.0 * rng.standard_normal(n)  # large enough to push the unconstrained optimum outside
    return H, q, G, b


def _kkt_solution(H: np.ndarray, q: np.ndarray, G: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The exact optimiser for the active set of ``x`` (rows with slack below 1e-6): the KKT solve."""
    act = np.flatnonzero(b - G @ x < 1e-6)
    nv, na = H.shape[0], act.size
    K = np.block([[H, G[act].T], [G[act], np.zeros((na, na))]])
    return sla.solve(K, np.concatenate([-q, b[act]]))[:nv]


ALL = pytest.mark.parametrize("name", backends())


# -- registry ------------------------------------------------------------------------------------
def test_registry_lists_the_three_back_ends_and_the_cloud_offers_two() -> None:
    assert backends() == ("clarabel", "daqp", "osqp")
    assert qp.QP_BACKENDS == ("clarabel", "daqp") and qp.OPTIONAL_QP_BACKENDS == ("osqp",)
    assert set(available()) <= set(backends()) and {"clarabel", "daqp"} <= set(available())
    for name in backends():
        info = backend_info(name)
        assert isinstance(info, BackendInfo) and info.name == name
        assert info.cloud == (name in qp.QP_BACKENDS)
    assert backend_info("daqp").needs_definite and not backend_info("clarabel").needs_definite
    assert backend_info("clarabel").equalities


def test_unknown_and_missing_back_ends_are_project_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(UnknownBackendError, match="unknown QP back-end 'gurobi'"):
        make_qp_solver("gurobi", np.eye(2), np.eye(2))
    with pytest.raises(ValueError):  # still a ValueError for callers written before the project errors
        backend_info("gurobi")
    fake = BackendInfo("fake", qp.ClarabelQPSolver, "no_such_package_for_mpc_privacy", cloud=False)
    monkeypatch.setitem(qp._REGISTRY, "fake", fake)
    assert "fake" in backends() and "fake" not in available()
    with pytest.raises(BackendUnavailableError, match="not installed") as info:
        make_qp_solver("fake", np.eye(2), np.eye(2))
    assert isinstance(info.value, ModuleNotFoundError) and isinstance(info.value, MpcPrivacyError)
    with pytest.raises(MpcPrivacyError, match="already registered"):
        qp.register_backend(backend_info("clarabel"))


# -- the protocol ----------------------------------------------------------------------------------
@ALL
def test_every_back_end_satisfies_the_protocol(name: str) -> None:
    _installed(name)
    H, q, G, b = _qp()
    solver = make_qp_solver(name, H, G)
    assert isinstance(solver, QPBackend)
    assert isinstance(solver, backend_info(name).factory)
    assert solver.name == name
    assert (solver.n_variables, solver.n_constraints) == G.shape[::-1]
    assert solver.H.shape == H.shape and solver.G.shape == G.shape
    np.testing.assert_array_equal(solver.H.toarray(), H)  # H is symmetric: symmetrising changes no bit
    assert isinstance(solver.settings, dict) and solver.settings
    res = solver.solve(q, b)
    assert isinstance(res, qp.QPResult) and res.x.shape == (6,) and res.y.shape == (16,)
    with pytest.raises(QPInputError, match="q must have 6"):
        solver.solve(q[:5], b)


@ALL
def test_default_tolerance_is_the_one_default(name: str) -> None:
    _installed(name)
    info = backend_info(name)
    assert info.defaults["eps"] == DEFAULT_EPS
    params = inspect.signature(info.factory).parameters
    assert params["eps"].default == DEFAULT_EPS
    assert params["max_iter"].default == info.defaults["max_iter"]
    settings = make_qp_solver(name, np.eye(2), np.eye(2)).settings
    tolerances = {"clarabel": ("tol_gap_abs", "tol_gap_rel", "tol_feas"), "daqp": ("primal_tol",),
                  "osqp": ("eps_abs", "eps_rel")}[name]
    assert all(settings[key] == DEFAULT_EPS for key in tolerances)


@pytest.mark.parametrize("owner", [CloudService.__init__, SeparateCloudMPC.__init__, SparseMPC.__init__])
def test_callers_default_to_the_one_tolerance(owner: Callable[..., Any]) -> None:
    assert inspect.signature(owner).parameters["eps"].default == DEFAULT_EPS


def test_the_default_tolerance_is_written_once() -> None:
    """No solver tolerance ``1e-9`` written out anywhere but :data:`DEFAULT_EPS` (issue 13: it was in nine places)."""
    root = Path(__file__).resolve().parents[2]
    pattern = re.compile(r"""(\beps\w*|EPS)["']?\s*[:=]\s*(float\s*=\s*)?\(?1e-9\b""")
    hits = []
    for package in ("mpc_privacy_cloud", "mpc_privacy_plant", "mpc_privacy_attack"):
        for path in sorted((root / package / package).rglob("*.py")):
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line) and not line.startswith("DEFAULT_EPS = 1e-9"):
                    hits.append(f"{path.relative_to(root)}:{number}: {line.strip()}")
    assert hits == []


# -- the same QP, the same answer ------------------------------------------------------------------
@ALL
def test_the_same_qp_gives_the_same_solution_and_status(name: str) -> None:
    _installed(name)
    H, q, G, b = _qp()
    reference = make_qp_solver("clarabel", H, G).solve(q, b)
    assert reference.status is QPStatus.SOLVED
    exact = _kkt_solution(H, q, G, b, reference.x)
    res = make_qp_solver(name, H, G).solve(q, b)
    assert res.status is QPStatus.SOLVED, res.status
    # cond(H) ≲ 10 and cond(KKT) ~ 1e2: the interior point at eps 1e-9 is within ~1e-8 of the optimum,
    # DAQP and polished OSQP are exact for their active set (rounding, ~1e-14); 1e-7 covers all three
    np.testing.assert_allclose(res.x, exact, atol=1e-7)
    assert res.primal_residual <= 1e-7 and res.dual_residual <= 1e-6
    assert abs(res.objective - reference.objective) <= 1e-7 * max(1.0, abs(reference.objective))


@ALL
def test_infeasible_and_nan_data_give_statuses_not_exceptions(name: str) -> None:
    _installed(name)
    solver = make_qp_solver(name, np.eye(2), np.array([[1.0, 0.0], [-1.0, 0.0]]))
    infeasible = solver.solve(np.zeros(2), [-1.0, -1.0])  # x₀ ≤ −1 and x₀ ≥ 1
    assert infeasible.status is QPStatus.PRIMAL_INFEASIBLE and not infeasible.ok
    for q, b in (([np.nan, 0.0], [1.0, 1.0]), ([0.0, 0.0], [np.inf, 1.0]), ([0.0, 0.0], [np.nan, 1.0])):
        res = solver.solve(q, b)
        assert res.status is QPStatus.INVALID_INPUT and np.isnan(res.x).all()
    assert solver.solve([1.0, 1.0], [1.0, 1.0]).ok  # still usable afterwards


@ALL
def test_non_convex_hessian_is_refused_by_every_back_end(name: str) -> None:
    _installed(name)
    with pytest.raises(HessianError, match="positive semidefinite"):
        make_qp_solver(name, np.diag([1.0, -1.0]), np.eye(2))


def test_the_service_answers_bad_instances_with_statuses() -> None:
    cloud = CloudService()
    with pytest.raises(StructureError, match="semidefinite"):  # a non-convex structure: refused ...
        cloud.set_structure(0, np.diag([1.0, -1.0]), np.eye(2), key_id=5)
    answer = cloud.solve(0, 0, np.zeros(2), np.ones(2), key_id=5)  # ... and its instances get a status
    # (compared by value: the answer's status enum is the protocol's, H1)
    assert not answer.ok and answer.status.value == "no_structure"
    cloud.set_structure(1, np.eye(2), np.array([[1.0, 0.0], [-1.0, 0.0]]), key_id=6)
    infeasible = cloud.solve(0, 1, np.zeros(2), np.array([-1.0, -1.0]), key_id=6)
    assert infeasible.status.value == QPStatus.PRIMAL_INFEASIBLE.value
    nan = cloud.solve(1, 1, np.array([np.nan, 0.0]), np.ones(2), key_id=6)
    assert nan.status.value == QPStatus.INVALID_INPUT.value


# -- one Hessian check ----------------------------------------------------------------------------------
def test_check_hessian_is_scale_free_and_names_the_problem() -> None:
    for scale in (1e-150, 1.0, 1e150):
        checked = check_hessian(scale * np.diag([2.0, 1.0]))
        assert isinstance(checked, CheckedHessian) and checked.definite
        np.testing.assert_allclose([checked.lambda_min, checked.lambda_max], [scale, 2.0 * scale], rtol=1e-15)
    assert check_hessian(checked) is checked  # a checked Hessian is not checked again
    with np.errstate(over="raise"):  # entries near the float64 maximum: symmetrising must not overflow
        huge = check_hessian(np.array([[1.7e308, 1e307], [1e307, 1.0e308]]))
    assert np.isfinite(huge.dense()).all() and huge.lambda_min > 0
    singular = check_hessian(np.diag([1.0, 0.0]))
    assert not singular.definite and singular.rcond == 0.0
    with pytest.raises(HessianError, match="positive definite"):
        singular.require_definite("DAQP")
    for H, match in ((np.ones((2, 3)), "square"), (np.array([[1.0, 1.0], [0.0, 1.0]]), "symmetric"),
                     (np.diag([1.0, -1e-6]), "semidefinite"), (np.array([[np.nan]]), "non-finite"),
                     (np.zeros((0, 0)), "no variables"), (np.zeros(3), "2-D")):
        with pytest.raises(HessianError, match=match):
            check_hessian(H)
    # rounding-level asymmetry and negative eigenvalues (what forming H̃ = RᵀHR leaves) pass
    H = np.diag([1.0, 0.0])
    H[0, 1] = 1e-14
    assert not check_hessian(H).definite


@pytest.fixture
def eigen_calls(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[int]]:
    """Count every symmetric eigendecomposition in the process (numpy and scipy)."""
    sizes: list[int] = []

    def counting(real: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(a: Any, *args: Any, **kwargs: Any) -> Any:
            sizes.append(int(np.shape(a)[0]))
            return real(a, *args, **kwargs)
        return wrapper

    for module, attr in ((np.linalg, "eigvalsh"), (np.linalg, "eigh"), (sla, "eigh"), (sla, "eigvalsh")):
        monkeypatch.setattr(module, attr, counting(getattr(module, attr)))
    yield sizes


@pytest.mark.parametrize("backend", qp.QP_BACKENDS)
def test_each_structure_is_eigendecomposed_once(backend: str, eigen_calls: list[int]) -> None:
    model = load_model()
    mech = make_mechanism("affine_permuted", model, 10, seed=4)
    assert isinstance(mech, DenseMechanism)
    structure = mech.structure()
    eigen_calls.clear()  # the proxy's own set-up is not the cloud's
    cloud = CloudService(backend=backend)
    cloud.set_structure(structure.epoch, structure.H, structure.G, key_id=structure.key_id)
    assert eigen_calls == [structure.H.shape[0]]
    assert cloud.active_backend == backend


def test_a_daqp_fallback_still_decomposes_once(eigen_calls: list[int]) -> None:
    cloud = CloudService(backend="daqp")
    cloud.set_structure(3, np.diag([1.0, 0.0]), np.array([[0.0, -1.0]]))  # singular: DAQP → Clarabel
    assert cloud.active_backend == "clarabel" and "singular" in cloud.fallback_reason
    assert eigen_calls == [2]
    assert cloud.solve(0, 3, np.array([1.0, 1.0]), np.array([1.0])).ok


def test_a_separate_handshake_is_decomposed_once(eigen_calls: list[int]) -> None:
    model = load_model()
    mech = make_mechanism("separate_affine", model, 5, seed=2)
    assert isinstance(mech, SeparateMechanism)
    handshake = mech.handshake()
    eigen_calls.clear()  # the proxy's own set-up is not the cloud's
    cloud = CloudService()
    cloud.set_handshake(handshake, 5)
    assert len(eigen_calls) == 1


def test_registry_hands_a_checked_hessian_through(eigen_calls: list[int]) -> None:
    H, q, G, b = _qp()
    checked = check_hessian(H)
    for name in ("clarabel", "daqp"):
        assert make_qp_solver(name, checked, G).solve(q, b).ok
    assert eigen_calls == [6]
