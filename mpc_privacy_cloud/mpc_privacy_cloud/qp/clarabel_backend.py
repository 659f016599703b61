"""Clarabel back-end: one solver object per QP structure, data updated in place.

Problem (the dense MPC QP of eq:LQ_merged and every transformed variant)::

    min_ζ  ½ ζᵀ H ζ + qᵀ ζ     s.t.  G ζ ≤ b .

Clarabel's standard form is ``min ½xᵀPx + qᵀx  s.t.  Ax + s = b, s ∈ K``; here
``P = triu(H)`` (Clarabel reads the upper triangle, CSC), ``A = G`` and ``K`` the
nonnegative cone, i.e. ``s = b − Gζ ≥ 0``. ``H`` and ``G`` are fixed at
construction (they change only with a new key epoch); :meth:`ClarabelQPSolver.solve`
passes the per-step ``q`` and ``b`` through ``DefaultSolver.update(q=…, b=…)``,
which keeps the symbolic factorisation. Presolve is off because it may remove
rows (infinite bounds) and would forbid data updates.

Optional equality constraints ``A_eq ζ = b_eq`` (Clarabel's zero cone) serve
the sparse form eq:classic_mpc_cons, whose dynamics are equalities.
"""

from __future__ import annotations

import math
import time

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import QPInputError
from mpc_privacy_cloud.qp.base import (
    DEFAULT_EPS,
    CheckedHessian,
    as_matrix,
    as_vector,
    check_columns,
    check_hessian,
    check_options,
    invalid_input_result,
)
from mpc_privacy_cloud.qp.result import QPResult, QPStatus

__all__ = ["ClarabelQPSolver", "solve_qp"]

Array = NDArray[np.float64]

_STATUS_MAP: dict[object, QPStatus] = {
    clarabel.SolverStatus.Solved: QPStatus.SOLVED,
    clarabel.SolverStatus.AlmostSolved: QPStatus.ALMOST_SOLVED,
    clarabel.SolverStatus.PrimalInfeasible: QPStatus.PRIMAL_INFEASIBLE,
    clarabel.SolverStatus.AlmostPrimalInfeasible: QPStatus.PRIMAL_INFEASIBLE,
    clarabel.SolverStatus.DualInfeasible: QPStatus.DUAL_INFEASIBLE,
    clarabel.SolverStatus.AlmostDualInfeasible: QPStatus.DUAL_INFEASIBLE,
    clarabel.SolverStatus.MaxIterations: QPStatus.MAX_ITERATIONS,
    clarabel.SolverStatus.MaxTime: QPStatus.MAX_TIME,
    clarabel.SolverStatus.NumericalError: QPStatus.NUMERICAL_ERROR,
    clarabel.SolverStatus.InsufficientProgress: QPStatus.NUMERICAL_ERROR,
    clarabel.SolverStatus.Unsolved: QPStatus.NUMERICAL_ERROR,
    clarabel.SolverStatus.CallbackTerminated: QPStatus.NUMERICAL_ERROR,
}

class ClarabelQPSolver:
    """Clarabel solver for ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` with fixed ``(H, G)``.

    Parameters
    ----------
    H:
        Hessian, shape ``(nv, nv)``, symmetric positive semidefinite (dense or
        scipy sparse), or a :class:`~mpc_privacy_cloud.qp.base.CheckedHessian` (not checked again).
    G:
        Constraint matrix, shape ``(nc, nv)``; ``nc = 0`` is allowed.
    eps:
        Clarabel's ``tol_gap_abs``, ``tol_gap_rel`` and ``tol_feas``.
    max_iter:
        Iteration limit.
    time_limit:
        Seconds per solve (``None`` = no limit).
    direct_solve_method:
        Clarabel's sparse LDLᵀ back-end (``"qdldl"`` by default).
    A_eq:
        Optional equality matrix, shape ``(ne, nv)``; then :meth:`solve` takes
        ``b_eq`` as well.

    Raises
    ------
    QPInputError
        Malformed data or options (:class:`~mpc_privacy_cloud.errors.HessianError` for ``H``, see
        :func:`~mpc_privacy_cloud.qp.base.check_hessian`).
    """

    #: Registry name (:class:`~mpc_privacy_cloud.qp.base.QPBackend`).
    name = "clarabel"

    def __init__(
        self,
        H: ArrayLike | sp.spmatrix | CheckedHessian,
        G: ArrayLike | sp.spmatrix,
        *,
        eps: float = DEFAULT_EPS,
        max_iter: int = 200,
        time_limit: float | None = None,
        direct_solve_method: str = "qdldl",
        A_eq: ArrayLike | sp.spmatrix | None = None,
    ) -> None:
        # the one Hessian check (also refuses a problem without variables, on which Clarabel panics)
        self.hessian = check_hessian(H)
        nv = self.hessian.size
        G_ = sp.csc_matrix(as_matrix(G, "G"))
        E_ = sp.csc_matrix((0, nv)) if A_eq is None else sp.csc_matrix(as_matrix(A_eq, "A_eq"))
        self._H = self.hessian.csc()
        self._P = sp.triu(self._H, format="csc")
        check_columns(G_, nv)
        check_columns(E_, nv, "A_eq")
        check_options(eps, max_iter, time_limit)
        self._G = G_
        self._E = E_
        self.n_variables = nv
        self.n_constraints = int(G_.shape[0])
        self.n_equalities = int(E_.shape[0])

        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        settings.tol_gap_abs = eps
        settings.tol_gap_rel = eps
        settings.tol_feas = eps
        settings.max_iter = int(max_iter)
        settings.time_limit = float(time_limit) if time_limit is not None else math.inf
        settings.direct_solve_method = direct_solve_method
        cones = []
        if self.n_equalities:
            cones.append(clarabel.ZeroConeT(self.n_equalities))
        if self.n_constraints:
            cones.append(clarabel.NonnegativeConeT(self.n_constraints))
        self._solver = clarabel.DefaultSolver(
            self._P, np.zeros(self.n_variables), sp.vstack([E_, G_], format="csc"),
            np.zeros(self.n_equalities + self.n_constraints), cones, settings,
        )
        self._settings = {name: getattr(settings, name) for name in (
            "tol_gap_abs", "tol_gap_rel", "tol_feas", "max_iter", "time_limit", "direct_solve_method",
            "presolve_enable", "verbose")}

    @property
    def settings(self) -> dict[str, object]:
        """The Clarabel settings the solver runs with (tolerances, limits, LDL back-end)."""
        return dict(self._settings)

    @property
    def H(self) -> sp.csc_matrix:
        """The (symmetrised) Hessian the solver was built with."""
        return self._H

    @property
    def G(self) -> sp.csc_matrix:
        """The constraint matrix the solver was built with."""
        return self._G

    def solve(self, q: ArrayLike, b: ArrayLike, b_eq: ArrayLike | None = None) -> QPResult:
        """Solve for new data ``q`` (shape ``(nv,)``) and ``b`` (shape ``(nc,)``).

        ``b_eq`` (shape ``(ne,)``) is required exactly when the solver was built
        with ``A_eq``.

        The data are written into the existing Clarabel solver in place. Non-
        finite entries give a result with status ``INVALID_INPUT`` (and NaN
        ``x``) without calling the solver; wrong sizes raise :class:`QPInputError`.
        ``solve_time`` is the wall time of update + solve.
        """
        q_ = as_vector(q, self.n_variables, "q")
        b_ = as_vector(b, self.n_constraints, "b")
        if b_eq is None and self.n_equalities:
            raise QPInputError(f"b_eq must have {self.n_equalities} entries, got none")
        e_ = as_vector(np.zeros(0) if b_eq is None else b_eq, self.n_equalities, "b_eq")
        if not (np.all(np.isfinite(q_)) and np.all(np.isfinite(b_)) and np.all(np.isfinite(e_))):
            return invalid_input_result(self.n_variables, self.n_constraints, self.n_equalities)
        t0 = time.perf_counter()
        if self.n_constraints + self.n_equalities:
            self._solver.update(q=q_, b=np.concatenate([e_, b_]))
        else:
            self._solver.update(q=q_)
        sol = self._solver.solve()
        elapsed = time.perf_counter() - t0
        status = _STATUS_MAP.get(sol.status, QPStatus.NUMERICAL_ERROR)
        x = np.asarray(sol.x, dtype=np.float64)
        z = np.asarray(sol.z, dtype=np.float64)
        y_eq, y = z[: self.n_equalities], z[self.n_equalities:]
        Hx = self._H @ x
        primal = max(
            float(np.max(self._G @ x - b_, initial=0.0)),
            float(np.max(np.abs(self._E @ x - e_), initial=0.0)),
        )
        dual = float(np.max(np.abs(Hx + q_ + self._G.T @ y + self._E.T @ y_eq), initial=0.0))
        infeasible = status in (QPStatus.PRIMAL_INFEASIBLE, QPStatus.DUAL_INFEASIBLE)
        objective = math.nan if infeasible else float(0.5 * x @ Hx + q_ @ x)
        return QPResult(
            x=x, y=y, status=status, objective=objective, iterations=int(sol.iterations),
            solve_time=elapsed, primal_residual=primal, dual_residual=dual, y_eq=y_eq,
        )


def solve_qp(
    H: ArrayLike | sp.spmatrix | CheckedHessian,
    q: ArrayLike,
    G: ArrayLike | sp.spmatrix,
    b: ArrayLike,
    b_eq: ArrayLike | None = None,
    **kwargs: object,
) -> QPResult:
    """One-shot ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` (keyword arguments as :class:`ClarabelQPSolver`).

    With ``A_eq=…`` among the keyword arguments, ``b_eq`` gives ``A_eq ζ = b_eq``.
    """
    return ClarabelQPSolver(H, G, **kwargs).solve(q, b, b_eq)  # type: ignore[arg-type]
