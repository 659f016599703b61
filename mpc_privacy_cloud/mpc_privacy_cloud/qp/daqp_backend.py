"""DAQP back-end: a dual active-set solver, one workspace per QP structure, data updated in place.

Problem (the same as :mod:`~mpc_privacy_cloud.qp.clarabel_backend`: eq:LQ_merged and every
transformed variant eq:gen_trans_param)::

    min_ζ  ½ ζᵀ H ζ + qᵀ ζ     s.t.  G ζ ≤ b .

DAQP (``daqp.Model``) solves ``min ½xᵀHx + fᵀx  s.t.  blower ≤ Ax ≤ bupper``; here ``A = G``,
``bupper = b`` and ``blower = −∞``. It is *dual* active-set: it factors ``H = RᵀR`` (Cholesky)
once at setup, turns the QP into a least-distance problem and then only updates a small LDLᵀ
factor of the working set, so an instance costs a few rank-one updates. What it needs:

* ``H`` **positive definite** (the dense MPC Hessian ``2(𝓡 + 𝓢ᵀ𝓠𝓢)`` with ``R ≻ 0`` is, and so
  is ``H̃ = RᵀHR`` for an invertible key ``R``). A singular or nearly singular ``H`` (the
  lifted separate forms eq:T_high, whose Hessian has the kernel of the input lift) is refused
  with :class:`~mpc_privacy_cloud.qp.QPInputError`; use the Clarabel back-end for those.
  (DAQP can regularise a singular ``H`` by proximal-point iterations; that is switched off here,
  ``eps_prox = 0``, so that an answer is the exact optimiser of its active set.)
* dense data: sparse ``H``/``G`` are accepted and densified (the dense MPC QPs are dense).
* finite ``q`` and ``b``: DAQP itself silently ignores NaN bounds, so non-finite data give
  status ``INVALID_INPUT`` without calling it, exactly as the Clarabel back-end does.

Consecutive solves warm-start from the previous working set (DAQP keeps it across
``update(f=…, bupper=…)``); after a failed solve the working set is reset to empty.
"""

from __future__ import annotations

import time

import daqp
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import QPInputError
from mpc_privacy_cloud.qp.base import (
    DEFAULT_EPS,
    SINGULAR_RCOND,
    CheckedHessian,
    as_matrix,
    as_vector,
    check_columns,
    check_hessian,
    check_options,
    invalid_input_result,
    solution_result,
)
from mpc_privacy_cloud.qp.result import QPResult, QPStatus

__all__ = ["DAQP_EXIT_FLAGS", "SINGULAR_RCOND", "DaqpQPSolver"]

Array = NDArray[np.float64]

#: DAQP's exit flags (daqp ``types.h``) → (name, status).
DAQP_EXIT_FLAGS: dict[int, tuple[str, QPStatus]] = {
    4: ("optimal_inexact", QPStatus.ALMOST_SOLVED),
    2: ("soft_optimal", QPStatus.ALMOST_SOLVED),  # no soft constraints are posed here
    1: ("optimal", QPStatus.SOLVED),
    -1: ("infeasible", QPStatus.PRIMAL_INFEASIBLE),
    -2: ("cycling", QPStatus.NUMERICAL_ERROR),
    -3: ("unbounded", QPStatus.DUAL_INFEASIBLE),
    -4: ("iteration_limit", QPStatus.MAX_ITERATIONS),
    -5: ("nonconvex", QPStatus.NUMERICAL_ERROR),
    -6: ("overdetermined_initial", QPStatus.NUMERICAL_ERROR),
    -7: ("time_limit", QPStatus.MAX_TIME),
    -8: ("unsupported", QPStatus.NUMERICAL_ERROR),
}

def _dense(M: ArrayLike | sp.spmatrix, name: str) -> Array:
    """``M`` as a finite, C-contiguous 2-D float64 array (DAQP reads dense row-major data)."""
    out = as_matrix(M, name)
    return out if isinstance(out, np.ndarray) else np.ascontiguousarray(out.toarray())


class DaqpQPSolver:
    """DAQP solver for ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` with fixed ``(H, G)``.

    The interface and result of :class:`~mpc_privacy_cloud.qp.ClarabelQPSolver` (without the
    equality block of the sparse form).

    Parameters
    ----------
    H:
        Hessian, shape ``(nv, nv)``, symmetric **positive definite** (dense or scipy sparse), or a
        :class:`~mpc_privacy_cloud.qp.base.CheckedHessian` (not checked again; its eigenvalues give
        the definiteness test, :data:`~mpc_privacy_cloud.qp.base.SINGULAR_RCOND`).
    G:
        Constraint matrix, shape ``(nc, nv)``; ``nc = 0`` is allowed.
    eps:
        DAQP's ``primal_tol``: the constraint violation ``max(Gζ − b)`` accepted at the
        optimum (absolute, in the units of ``b``). The solution is otherwise exact for its
        active set (stationarity to rounding), so this is the only accuracy knob.
    max_iter:
        DAQP's ``iter_limit`` (working-set changes; the MPC QPs here need ≤ 12 per instance).
    time_limit:
        Seconds per solve (``None`` = no limit); exceeding it gives ``MAX_TIME``.

    Raises
    ------
    QPInputError
        Malformed data or options; :class:`~mpc_privacy_cloud.errors.HessianError` when ``H`` fails
        the Hessian check or is singular (``λ_min/λ_max ≤ SINGULAR_RCOND``).
    """

    #: Registry name (:class:`~mpc_privacy_cloud.qp.base.QPBackend`).
    name = "daqp"

    def __init__(
        self,
        H: ArrayLike | sp.spmatrix | CheckedHessian,
        G: ArrayLike | sp.spmatrix,
        *,
        eps: float = DEFAULT_EPS,
        max_iter: int = 1000,
        time_limit: float | None = None,
    ) -> None:
        self.hessian = check_hessian(H)  # the one Hessian check (returns a CheckedHessian as it is)
        self.hessian.require_definite("DAQP")
        self._H = self.hessian.dense()
        G_ = _dense(G, "G")
        check_columns(G_, self.hessian.size)
        check_options(eps, max_iter, time_limit)
        self._G = G_
        self.n_variables = self.hessian.size
        self.n_constraints = int(G_.shape[0])
        self._blower = np.full(self.n_constraints, -np.inf)
        self._cold = np.zeros(self.n_constraints, dtype=np.int32)  # "sense": every row an inactive inequality
        self._model = daqp.Model()
        flag, _ = self._model.setup(self._H, np.zeros(self.n_variables), self._G,
                                    np.zeros(self.n_constraints), self._blower)
        if flag < 0:
            name = DAQP_EXIT_FLAGS.get(int(flag), ("unknown", None))[0]
            raise QPInputError(f"DAQP refused the problem structure (exit flag {flag}: {name})")
        self._model.settings = {"primal_tol": float(eps), "iter_limit": int(max_iter), "eps_prox": 0.0,
                                "time_limit": float(time_limit) if time_limit is not None else 0.0}
        self._reset = False

    @property
    def settings(self) -> dict[str, object]:
        """The DAQP settings the workspace runs with (``daqp.Model.settings``: tolerances, limits)."""
        return dict(self._model.settings)

    @property
    def H(self) -> sp.csc_matrix:
        """The (symmetrised) Hessian the solver was built with."""
        return sp.csc_matrix(self._H)

    @property
    def G(self) -> sp.csc_matrix:
        """The constraint matrix the solver was built with."""
        return sp.csc_matrix(self._G)

    def solve(self, q: ArrayLike, b: ArrayLike) -> QPResult:
        """Solve for new data ``q`` (shape ``(nv,)``) and ``b`` (shape ``(nc,)``).

        Non-finite entries give status ``INVALID_INPUT`` (and NaN ``x``) without calling the
        solver; wrong sizes raise :class:`QPInputError`. ``solve_time`` is the wall time of
        update + solve; ``iterations`` counts DAQP's working-set changes.
        """
        q_ = as_vector(q, self.n_variables, "q")
        b_ = as_vector(b, self.n_constraints, "b")
        if not (np.all(np.isfinite(q_)) and np.all(np.isfinite(b_))):
            return invalid_input_result(self.n_variables, self.n_constraints)
        t0 = time.perf_counter()
        if not self.n_constraints:  # DAQP's update indexes the bound vectors even when they are empty
            self._model.update(f=q_)
        elif self._reset:  # the last solve failed: start from an empty working set
            self._model.update(f=q_, bupper=b_, blower=self._blower, sense=self._cold)
        else:
            self._model.update(f=q_, bupper=b_)
        x, _fval, flag, info = self._model.solve()
        elapsed = time.perf_counter() - t0
        status = DAQP_EXIT_FLAGS.get(int(flag), ("unknown", QPStatus.NUMERICAL_ERROR))[1]
        self._reset = not status.ok
        x = np.array(x, dtype=np.float64)
        y = np.array(info["lam"], dtype=np.float64).reshape(-1)[: self.n_constraints]
        return solution_result(self._H, self._G, q_, b_, x, y, status, int(info["iterations"]), elapsed)
