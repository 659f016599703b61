"""OSQP back-end (optional): ADMM with solution polishing, one workspace per QP structure.

Problem (the same as :mod:`~mpc_privacy_cloud.qp.clarabel_backend`)::

    min_ζ  ½ ζᵀ H ζ + qᵀ ζ     s.t.  G ζ ≤ b .

OSQP solves ``min ½xᵀPx + qᵀx  s.t.  l ≤ Ax ≤ u`` by ADMM; here ``P = triu(H)`` (OSQP reads the
upper triangle), ``A = G``, ``u = b`` and ``l = −∞``. The factorisation of the KKT matrix is kept
across :meth:`OsqpQPSolver.solve` calls (``update(q=…, u=…)``); consecutive solves warm-start
from the previous iterate. ADMM converges linearly, so high accuracy (``eps`` = 1e-9 on the
absolute and relative residuals) needs many iterations; solution polishing (an active-set
refinement at the end) then makes the answer exact for its active set when it succeeds.

OSQP is not a dependency of the cloud: it is installed with ``requirements/bench.txt`` and
used by ``mpc-privacy bench`` as a peer; it is registered as the optional back-end ``"osqp"``
(:func:`mpc_privacy_cloud.qp.available` lists it only when it is importable). This module stays
importable without it (``osqp`` is imported in the constructor, deliberately, for that reason);
constructing :class:`OsqpQPSolver` without it raises
:class:`~mpc_privacy_cloud.errors.BackendUnavailableError` (a ``ModuleNotFoundError``).
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import BackendUnavailableError
from mpc_privacy_cloud.qp.base import (
    DEFAULT_EPS,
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

__all__ = ["OSQP_STATUS", "OsqpQPSolver", "osqp_available"]

Array = NDArray[np.float64]

#: OSQP's status names (``osqp.SolverStatus``) → status.
OSQP_STATUS: dict[str, QPStatus] = {
    "OSQP_SOLVED": QPStatus.SOLVED,
    "OSQP_SOLVED_INACCURATE": QPStatus.ALMOST_SOLVED,
    "OSQP_PRIMAL_INFEASIBLE": QPStatus.PRIMAL_INFEASIBLE,
    "OSQP_PRIMAL_INFEASIBLE_INACCURATE": QPStatus.PRIMAL_INFEASIBLE,
    "OSQP_DUAL_INFEASIBLE": QPStatus.DUAL_INFEASIBLE,
    "OSQP_DUAL_INFEASIBLE_INACCURATE": QPStatus.DUAL_INFEASIBLE,
    "OSQP_MAX_ITER_REACHED": QPStatus.MAX_ITERATIONS,
    "OSQP_TIME_LIMIT_REACHED": QPStatus.MAX_TIME,
    "OSQP_NON_CVX": QPStatus.NUMERICAL_ERROR,
    "OSQP_SIGINT": QPStatus.NUMERICAL_ERROR,
    "OSQP_UNSOLVED": QPStatus.NUMERICAL_ERROR,
}


def osqp_available() -> bool:
    """True when the ``osqp`` package is importable."""
    return importlib.util.find_spec("osqp") is not None


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level writes to fd 1 (OSQP prints "Polishing not needed" even when not verbose)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class OsqpQPSolver:
    """OSQP solver for ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` with fixed ``(H, G)``.

    The interface and result of :class:`~mpc_privacy_cloud.qp.ClarabelQPSolver` (without the
    equality block).

    Parameters
    ----------
    H:
        Hessian, shape ``(nv, nv)``, symmetric positive semidefinite (dense or scipy sparse), or a
        :class:`~mpc_privacy_cloud.qp.base.CheckedHessian` (not checked again).
    G:
        Constraint matrix, shape ``(nc, nv)``; ``nc = 0`` is allowed.
    eps:
        OSQP's ``eps_abs`` and ``eps_rel`` (ADMM residual tolerances).
    max_iter:
        ADMM iterations. The default 50 000 is what DEFAULT_EPS (1e-9) needs on the transformed QPs of
        the paper's keys (cond(H̃) up to ~1e10), where ADMM's linear rate is slow.
    time_limit:
        Seconds per solve (``None`` = no limit); exceeding it gives ``MAX_TIME``.
    polish:
        OSQP's solution polishing (active-set refinement after ADMM).

    Raises
    ------
    QPInputError
        Malformed data or options (:class:`~mpc_privacy_cloud.errors.HessianError` for ``H``).
    BackendUnavailableError
        OSQP is not installed.
    """

    #: Registry name (:class:`~mpc_privacy_cloud.qp.base.QPBackend`).
    name = "osqp"

    def __init__(
        self,
        H: ArrayLike | sp.spmatrix | CheckedHessian,
        G: ArrayLike | sp.spmatrix,
        *,
        eps: float = DEFAULT_EPS,
        max_iter: int = 50_000,
        time_limit: float | None = None,
        polish: bool = True,
    ) -> None:
        self.hessian = check_hessian(H)  # the one Hessian check (returns a CheckedHessian as it is)
        G_ = sp.csc_matrix(as_matrix(G, "G"))
        check_columns(G_, self.hessian.size)
        check_options(eps, max_iter, time_limit)
        if not osqp_available():
            raise BackendUnavailableError("the optional QP back-end 'osqp' is not installed (requirements/bench.txt)")
        import osqp  # noqa: PLC0415 -- optional (requirements/bench.txt): this module loads without it

        self.n_variables = self.hessian.size
        self.n_constraints = int(G_.shape[0])
        Hs = self.hessian.csc()
        self._H = Hs
        self._G = G_
        self._settings: dict[str, Any] = {
            "eps_abs": float(eps), "eps_rel": float(eps), "max_iter": int(max_iter), "polishing": bool(polish),
            # OSQP refuses 0; its own default 1e10 s means "no limit"
            "time_limit": float(time_limit) if time_limit is not None else 1e10, "verbose": False,
        }
        self._status = {int(getattr(osqp.SolverStatus, name)): status for name, status in OSQP_STATUS.items()
                        if hasattr(osqp.SolverStatus, name)}
        self._prob = osqp.OSQP()
        with _quiet_stdout():
            self._prob.setup(sp.triu(Hs, format="csc"), np.zeros(self.n_variables), G_,
                             np.full(self.n_constraints, -np.inf), np.zeros(self.n_constraints), **self._settings)

    @property
    def settings(self) -> dict[str, Any]:
        """The OSQP settings the solver runs with."""
        return dict(self._settings)

    @property
    def H(self) -> sp.csc_matrix:
        """The (symmetrised) Hessian the solver was built with."""
        return self._H

    @property
    def G(self) -> sp.csc_matrix:
        """The constraint matrix the solver was built with."""
        return self._G

    def solve(self, q: ArrayLike, b: ArrayLike) -> QPResult:
        """Solve for new data ``q`` (shape ``(nv,)``) and ``b`` (shape ``(nc,)``).

        Non-finite entries give status ``INVALID_INPUT`` without calling the solver; wrong sizes
        raise :class:`QPInputError`. ``solve_time`` is the wall time of update + solve; the
        residuals are computed from the returned ``(x, y)`` as in the other back-ends.
        """
        q_ = as_vector(q, self.n_variables, "q")
        b_ = as_vector(b, self.n_constraints, "b")
        if not (np.all(np.isfinite(q_)) and np.all(np.isfinite(b_))):
            return invalid_input_result(self.n_variables, self.n_constraints)
        with _quiet_stdout():
            t0 = time.perf_counter()
            if self.n_constraints:
                self._prob.update(q=q_, u=b_)
            else:
                self._prob.update(q=q_)
            res = self._prob.solve(raise_error=False)
            elapsed = time.perf_counter() - t0
        status = self._status.get(int(res.info.status_val), QPStatus.NUMERICAL_ERROR)
        nv, nc = self.n_variables, self.n_constraints
        x = np.asarray(res.x, dtype=np.float64) if res.x is not None else np.full(nv, np.nan)
        y = np.asarray(res.y, dtype=np.float64) if res.y is not None else np.full(nc, np.nan)
        return solution_result(self._H, self._G, q_, b_, x, y, status, int(res.info.iter), elapsed)
