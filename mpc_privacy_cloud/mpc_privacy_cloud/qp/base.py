"""The QP back-end contract: the protocol every back-end implements, the one Hessian check, the defaults.

Every back-end solves the dense MPC QP of eq:LQ_merged and each transformed variant
(eq:comp_trans, eq:gen_trans_param)::

    min_ζ  ½ ζᵀ H ζ + qᵀ ζ     s.t.  G ζ ≤ b ,

with ``(H, G)`` fixed per structure (one key epoch) and ``(q, b)`` new per instance. The shape is
the one of qpsolvers: one module per solver (``clarabel_backend``, ``daqp_backend``,
``osqp_backend``) behind a registry (:mod:`mpc_privacy_cloud.qp`: name → :class:`BackendInfo`),
the input checks done once here, and a solver-independent :class:`~mpc_privacy_cloud.qp.result.QPResult`
with status and residuals.

What lives here, once:

* :data:`DEFAULT_EPS`, the default tolerance of every back-end and of every caller (cloud node,
  bench, the proxy's local solves);
* :func:`check_hessian`, the one Hessian check. It eigendecomposes ``H`` once per structure and
  returns a :class:`CheckedHessian`; a back-end given a :class:`CheckedHessian` does not check
  again, so the cloud that falls back from DAQP to Clarabel still decomposes each structure once;
* :func:`check_options` and the small helpers every back-end shares (:func:`as_vector`,
  :func:`invalid_input_result`, :func:`solution_result`).

No rclpy: a plain module.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import HessianError, QPInputError
from mpc_privacy_cloud.qp.result import QPResult, QPStatus

__all__ = [
    "DEFAULT_EPS",
    "EIG_MAX_SPARSE",
    "PSD_RTOL",
    "SINGULAR_RCOND",
    "SYMMETRY_RTOL",
    "BackendInfo",
    "CheckedHessian",
    "QPBackend",
    "as_matrix",
    "as_vector",
    "check_columns",
    "check_hessian",
    "check_options",
    "invalid_input_result",
    "solution_result",
]

Array = NDArray[np.float64]

#: The default tolerance of every back-end (Clarabel's gap and feasibility tolerances, DAQP's primal
#: feasibility tolerance, OSQP's absolute and relative residual tolerances) and of every caller that
#: solves "as the cloud does" (the cloud node's ``eps`` parameter, the bench, the proxy's local solve).
#: The cloud refines every dense answer to rounding (:mod:`mpc_privacy_cloud.qp.refine`), so this
#: only sets how close the back-end's starting point is; 1e-9 is the accuracy Clarabel reaches in
#: ≤ 30 interior-point iterations on the transformed QPs of the paper's keys (cond(H̃) ≤ 1e10).
DEFAULT_EPS = 1e-9

#: Largest tolerated ``max|H − Hᵀ| / max|H|``. ``H̃ = RᵀHR`` is formed in float64 from a symmetric
#: ``H``; each entry is an inner product of length ``n`` computed twice in different orders, so the
#: asymmetry is rounding, ≤ ``n·u·(|Rᵀ||H||R|)ᵢⱼ`` ≈ 400·1.1e-16·max|H̃| = 4.4e-14·max|H̃| at the
#: largest ``nv`` used (400) when the key's entries do not cancel. 1e-9 leaves four orders of margin
#: over that (cancellation up to 1e4 in the key products) and still rejects any genuinely asymmetric
#: matrix (an asymmetry in the data, not in the rounding, is of the order of the entries).
SYMMETRY_RTOL = 1e-9
#: Smallest tolerated ``λ_min / max|λ|`` of the symmetrised ``H`` (a more negative one is
#: indefinite). ``eigvalsh`` is backward stable: each computed eigenvalue is within
#: ``c·n·u·‖H‖₂`` of an exact eigenvalue of ``H`` (Weyl), i.e. ≈ 400·1.1e-16 ≈ 4e-14 relative for
#: ``nv ≤ 400``, plus the rounding of forming ``H̃`` (the same order, see :data:`SYMMETRY_RTOL`).
#: So a PSD but singular ``H`` (the lifted separate forms, whose Hessian has the kernel of the input
#: lift) shows ``λ_min ≥ −1e-13·max|λ|``; -1e-10 accepts it with three orders of margin and rejects
#: an indefinite ``H`` whose negative eigenvalue is not rounding.
PSD_RTOL = 1e-10
#: Smallest ``λ_min/λ_max`` accepted as positive definite (by back-ends that factor ``H``: DAQP). A
#: singular PSD matrix formed in floating point shows ``|λ_min|/λ_max ~ n·1e-16 ≤ 1e-13`` (n ≤ 400;
#: the lifted separate Hessians show ~1e-16); the transformed ``H̃`` of the paper's keys reach
#: cond ≈ 4e10 at N = 100, two orders inside this bound. Below it a Cholesky-based solve would keep
#: fewer than 4 digits.
SINGULAR_RCOND = 1e-12
#: Sparse Hessians larger than this are not eigendecomposed (a dense ``eigvalsh`` of a 2000 × 2000
#: matrix takes ~1 s); their positive semidefiniteness is then left to the back-end (Clarabel
#: reports a non-convex problem as a numerical error). Dense Hessians are always decomposed.
EIG_MAX_SPARSE = 2000


def as_matrix(M: ArrayLike | sp.spmatrix, name: str) -> Array | sp.csc_matrix:
    """``M`` as a finite 2-D float64 matrix: a CSC matrix for scipy sparse input, else a C-contiguous array.

    Raises
    ------
    QPInputError
        ``M`` is not 2-D or has non-finite entries.
    """
    if sp.issparse(M):
        out_sp = sp.csc_matrix(M, dtype=np.float64)
        if not np.all(np.isfinite(out_sp.data)):
            raise QPInputError(f"{name} contains non-finite entries (NaN or Inf)")
        return out_sp
    arr = np.asarray(M, dtype=np.float64)
    if arr.ndim != 2:
        raise QPInputError(f"{name} must be a 2-D matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise QPInputError(f"{name} contains non-finite entries (NaN or Inf)")
    return np.ascontiguousarray(arr)


@dataclass(frozen=True, eq=False)
class CheckedHessian:
    """A Hessian that passed :func:`check_hessian`: square, finite, symmetric and PSD up to rounding.

    Attributes
    ----------
    matrix:
        The symmetrised ``½(H + Hᵀ)``, ``(nv, nv)``: a dense array, or CSC when ``H`` was sparse.
    lambda_min, lambda_max:
        Extreme eigenvalues of ``matrix`` (NaN when not computed: a sparse ``H`` larger than
        :data:`EIG_MAX_SPARSE`; both 0 for ``H = 0``).
    """

    matrix: Array | sp.csc_matrix
    lambda_min: float
    lambda_max: float
    _dense: list[Array] = field(default_factory=list, repr=False)

    @property
    def size(self) -> int:
        """Number of variables ``nv``."""
        return int(self.matrix.shape[0])

    @property
    def rcond(self) -> float:
        """``λ_min/λ_max`` (0 for a zero or singular ``H``, NaN when the eigenvalues were not computed)."""
        if math.isnan(self.lambda_min):
            return math.nan
        return self.lambda_min / self.lambda_max if self.lambda_max > 0 else 0.0

    @property
    def definite(self) -> bool:
        """True when ``H`` is positive definite to working accuracy (``rcond > SINGULAR_RCOND``)."""
        return self.rcond > SINGULAR_RCOND

    def dense(self) -> Array:
        """The symmetrised Hessian as a dense C-contiguous array (computed once)."""
        if not self._dense:
            M = self.matrix if isinstance(self.matrix, np.ndarray) else self.matrix.toarray()
            self._dense.append(np.ascontiguousarray(M, dtype=np.float64))
        return self._dense[0]

    def csc(self) -> sp.csc_matrix:
        """The symmetrised Hessian as a CSC matrix."""
        return self.matrix if sp.issparse(self.matrix) else sp.csc_matrix(self.matrix)

    def require_definite(self, backend: str) -> None:
        """Raise :class:`HessianError` unless ``H`` is positive definite (for back-ends that factor ``H``).

        Raises
        ------
        HessianError
            ``λ_min/λ_max ≤ SINGULAR_RCOND`` (or the eigenvalues were not computed).
        """
        if not self.definite:
            raise HessianError(
                f"H is singular or nearly so (λ_min/λ_max = {self.rcond:.3g}): {backend} factors H and needs "
                "it positive definite; use the 'clarabel' back-end"
            )


def check_hessian(H: ArrayLike | sp.spmatrix | CheckedHessian) -> CheckedHessian:
    """The one Hessian check of the QP layer; eigendecomposes ``H`` once.

    ``H`` must be square, non-empty, finite, symmetric to :data:`SYMMETRY_RTOL` (relative to
    ``max|H|``) and positive semidefinite to :data:`PSD_RTOL` (``λ_min ≥ −PSD_RTOL·max|λ|``): the
    convexity every back-end needs. The checks are scale-free (``H`` is divided by ``max|H|`` first,
    which also avoids overflow near 1e308). A :class:`CheckedHessian` is returned as it is.

    Returns
    -------
    CheckedHessian
        The symmetrised Hessian and its extreme eigenvalues.

    Raises
    ------
    HessianError
        ``H`` is not 2-D, not square, empty, not finite, asymmetric, indefinite, or its
        eigenvalues did not converge.
    """
    if isinstance(H, CheckedHessian):
        return H
    try:
        M = as_matrix(H, "H")
    except QPInputError as exc:
        raise HessianError(str(exc)) from None
    if M.shape[0] != M.shape[1]:
        raise HessianError(f"H must be square, got shape {M.shape}")
    if M.shape[0] == 0:
        raise HessianError("the QP has no variables (H is 0 × 0)")
    # ½H + ½Hᵀ (not ½(H + Hᵀ), which overflows near 1e308); equal to it bit for bit for normal numbers
    Hs: Array | sp.csc_matrix
    if isinstance(M, np.ndarray):
        scale = float(np.abs(M).max())
        if scale == 0.0:
            return CheckedHessian(M, 0.0, 0.0)
        Mn = M / scale
        asym = float(np.abs(Mn - Mn.T).max())
        Hs = np.ascontiguousarray(0.5 * M + 0.5 * M.T)
        Hn: Array | None = 0.5 * Mn + 0.5 * Mn.T
    else:
        scale = float(abs(M).max()) if M.nnz else 0.0
        if scale == 0.0:
            return CheckedHessian(M, 0.0, 0.0)
        Mn_sp = M / scale
        asym = float(abs(Mn_sp - Mn_sp.T).max())
        Hs = (0.5 * M + 0.5 * M.T).tocsc()
        Hn = (0.5 * Mn_sp + 0.5 * Mn_sp.T).toarray() if M.shape[0] <= EIG_MAX_SPARSE else None
    if asym > SYMMETRY_RTOL:
        raise HessianError(f"H is not symmetric (max|H − Hᵀ|/max|H| = {asym:.3g})")
    if Hn is None:
        return CheckedHessian(Hs, math.nan, math.nan)
    try:
        eig = np.linalg.eigvalsh(Hn)
    except np.linalg.LinAlgError:
        raise HessianError("H: eigenvalues did not converge") from None
    top = float(np.max(np.abs(eig)))
    if eig[0] < -PSD_RTOL * top:
        raise HessianError(f"H is not positive semidefinite (λ_min/|λ|_max = {eig[0] / top:.3g})")
    return CheckedHessian(Hs, float(eig[0]) * scale, float(eig[-1]) * scale)


def check_options(eps: float, max_iter: int, time_limit: float | None) -> None:
    """Validate the options every back-end takes (tolerance, iteration and time limits).

    Raises
    ------
    QPInputError
        ``eps`` not positive and finite, ``max_iter < 1`` or ``time_limit`` not positive.
    """
    if not (eps > 0 and math.isfinite(eps)):
        raise QPInputError(f"eps must be a positive finite number, got {eps}")
    if max_iter < 1:
        raise QPInputError(f"max_iter must be >= 1, got {max_iter}")
    if time_limit is not None and not time_limit > 0:
        raise QPInputError(f"time_limit must be positive or None, got {time_limit}")


def check_columns(G: Array | sp.spmatrix, nv: int, name: str = "G") -> None:
    """Raise :class:`QPInputError` unless ``G`` has ``nv`` columns (the size of ``H``)."""
    if G.shape[1] != nv:
        raise QPInputError(f"{name} must have {nv} columns (the size of H), got {G.shape[1]}")


def as_vector(v: ArrayLike, size: int, name: str) -> Array:
    """``v`` flattened to a C-contiguous float64 vector of ``size`` entries (may be non-finite).

    Raises
    ------
    QPInputError
        ``v`` has another number of entries.
    """
    arr = np.asarray(v, dtype=np.float64).reshape(-1)
    if arr.size != size:
        raise QPInputError(f"{name} must have {size} entries, got {arr.size}")
    return np.ascontiguousarray(arr)


def invalid_input_result(n_variables: int, n_constraints: int, n_equalities: int = 0) -> QPResult:
    """The result of a solve refused before calling the solver (non-finite data): ``INVALID_INPUT``, NaN."""
    nan = math.nan
    return QPResult(
        x=np.full(n_variables, nan), y=np.full(n_constraints, nan), status=QPStatus.INVALID_INPUT,
        objective=nan, iterations=0, solve_time=0.0, primal_residual=nan, dual_residual=nan,
        y_eq=np.full(n_equalities, nan),
    )


def solution_result(H: Array | sp.spmatrix, G: Array | sp.spmatrix, q: Array, b: Array, x: Array, y: Array,
                    status: QPStatus, iterations: int, solve_time: float) -> QPResult:
    """A :class:`QPResult` with the objective and KKT residuals computed from the returned ``(x, y)``.

    ``primal_residual = max(0, max(Gx − b))``, ``dual_residual = ‖Hx + q + Gᵀy‖∞`` (NaN when ``y``
    is not finite), objective ``½xᵀHx + qᵀx`` (NaN for an infeasible problem). A non-finite ``x``
    gives NaN residuals and objective, and ``NUMERICAL_ERROR`` in place of an "ok" status.
    """
    nan = math.nan
    if not np.all(np.isfinite(x)):
        return QPResult(x=x, y=y, status=status if not status.ok else QPStatus.NUMERICAL_ERROR, objective=nan,
                        iterations=iterations, solve_time=solve_time, primal_residual=nan, dual_residual=nan)
    Hx = H @ x
    primal = float(np.max(G @ x - b, initial=0.0))
    dual = float(np.max(np.abs(Hx + q + G.T @ y), initial=0.0)) if np.all(np.isfinite(y)) else nan
    infeasible = status in (QPStatus.PRIMAL_INFEASIBLE, QPStatus.DUAL_INFEASIBLE)
    objective = nan if infeasible else float(0.5 * x @ Hx + q @ x)
    return QPResult(x=x, y=y, status=status, objective=objective, iterations=iterations, solve_time=solve_time,
                    primal_residual=primal, dual_residual=dual)


@runtime_checkable
class QPBackend(Protocol):
    """What every QP back-end object is: a solver for one structure ``(H, G)``, updated per instance.

    Built by :func:`mpc_privacy_cloud.qp.make_qp_solver` (or the back-end's class) with
    ``(H, G, *, eps, max_iter, time_limit, **backend_options)``. ``solve`` never raises for
    non-finite ``q``/``b`` (status ``INVALID_INPUT``) nor for infeasible or unbounded data (a
    status); it raises :class:`~mpc_privacy_cloud.errors.QPInputError` for wrong sizes.
    """

    #: The registry name of the back-end (``"clarabel"``, ``"daqp"``, ``"osqp"``).
    name: str
    n_variables: int
    n_constraints: int

    @property
    def settings(self) -> dict[str, object]:
        """The solver's own settings it runs with (tolerances, limits)."""
        ...

    @property
    def H(self) -> sp.csc_matrix:
        """The symmetrised Hessian the solver was built with."""
        ...

    @property
    def G(self) -> sp.csc_matrix:
        """The constraint matrix the solver was built with."""
        ...

    def solve(self, q: ArrayLike, b: ArrayLike) -> QPResult:
        """Solve ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` for new ``q`` ``(nv,)`` and ``b`` ``(nc,)``."""
        ...


@dataclass(frozen=True)
class BackendInfo:
    """A registered QP back-end (an entry of the registry in :mod:`mpc_privacy_cloud.qp`).

    Attributes
    ----------
    name:
        Registry name.
    factory:
        ``factory(H, G, **options) -> QPBackend`` (the back-end's class).
    module:
        The package that must be importable for the back-end to be available (``"osqp"``).
    cloud:
        True for back-ends the cloud node offers (its ``solver`` parameter).
    needs_definite:
        True when the back-end factors ``H`` and needs it positive definite (DAQP).
    equalities:
        True when the back-end also takes equality constraints (``A_eq``; Clarabel).
    defaults:
        The options the back-end runs with when not given (``eps``, ``max_iter``, ``time_limit``,
        back-end specific ones).
    description:
        One line for the README and ``--help`` texts.
    """

    name: str
    factory: Callable[..., QPBackend]
    module: str
    cloud: bool
    needs_definite: bool = False
    equalities: bool = False
    defaults: Mapping[str, object] = field(default_factory=dict)
    description: str = ""

    @property
    def available(self) -> bool:
        """True when :attr:`module` is importable here."""
        return importlib.util.find_spec(self.module) is not None
