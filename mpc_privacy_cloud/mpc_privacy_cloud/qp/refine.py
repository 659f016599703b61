"""Cloud-side active-set refinement: a certified primal-dual pair ``(ζ, λ̃)`` of the QP the cloud holds.

The cloud holds ``min ½ζᵀH̃ζ + f̃ᵀζ s.t. G̃ζ ≤ ẽ`` (eq:comp_trans / eq:gen_trans_param: with the
paper's keys ``H̃ = RᵀHR``, ``G̃ = DPGR``, ``f̃ = Rᵀ(Fᵀx₀ + Hr)``, ``ẽ = DP(W + Ox₀ − Gr)``). Any
back-end (Clarabel, DAQP) answers with an approximate ``(ζ₀, y₀)``; :class:`CloudRefiner` turns it
into a pair that satisfies the KKT conditions of the problem *as the cloud holds it* to rounding:

1. **scaling** (once per structure, exact): the variables are scaled by ``S = diag(2^k)`` (Jacobi
   equilibration of ``H̃`` rounded to powers of two) and every row of ``G̃S`` by a power of two close
   to its inverse 2-norm (``N_G``). Powers of two make the scaled data *exactly* the same problem
   (no rounding), so the scaling costs no accuracy; it makes the active-set thresholds below
   scale-free — rows of the ``*_scaled`` mechanisms differ by four decades (``D``) and
   ``ẽ`` carries the offset ``Gr`` (entries up to ~10⁵).
2. **active-set guess** from the back-end's answer, using its slacks *and* its duals: row ``i``
   is active when its scaled multiplier exceeds its scaled slack (``ŷᵢ > ŝᵢ``, the
   interior-point indicator: ``ŷᵢŝᵢ ≈ μ`` with one of the two of order 1). For DAQP (exact on its
   working set: ``yᵢ > 0`` exactly there) this is its working set. Without duals: the rows whose
   relative slack is below ``active_tol``.
3. **equality-constrained KKT solve** ``[H̃ G̃_𝒜ᵀ; G̃_𝒜 0][ζ; λ] = [−f̃; ẽ_𝒜]`` by a dense LU
   factorisation (the cloud's work; one per active set), followed by **mixed-precision iterative
   refinement**: residuals in ``numpy.longdouble`` (x86-64: 64-bit mantissa, ε ≈ 1.1e−19), the
   correction through the same LU. It converges while ``cond(K)·2.2e−16 < 1`` (``cond(H̃)`` is
   3e2 / 1.4e4 / 2.5e5 / 5e6 at N = 5 / 20 / 50 / 100 with typical paper keys, up to 3.5e10 for
   an unlucky one) and gives the KKT point of the rounded data to working precision, which is
   the best any solver can do with these data (see "Accuracy" below).
4. **active-set correction**: violated rows in, negative multipliers out, repeat (single moves
   when the set would cycle), at most ``max_iter`` KKT solves.
5. **certificate** of the transformed problem: stationarity, primal feasibility, ``λ̃ ≥ 0``
   (tiny negative multipliers within the tolerance are set to 0 and the residuals recomputed)
   and complementarity, each relative to the size of the terms it sums (see :data:`DEFAULT_TOL`).

Accuracy. What limits the mapped-back primal ``Rζ + r`` is not the solver but the data: ``H̃``
is ``RᵀHR`` rounded to float64, and the rounding ``E_H`` (≈ 2.2e−16·|Rᵀ||H||R|) is a perturbation
``R⁻ᵀE_HR⁻¹`` of the plain Hessian of relative size up to ``2.2e−16·κ(R)²``. The exact KKT point
of the rounded transformed data, mapped back in extended precision, is therefore off the plain
optimum by ≈ ``2.2e−16·κ(R)²·κ(H)`` (measured: 1.5e−12 … 8e−9 at N = 5 … 100 with typical paper
keys, 1.9e−4 for a key with κ(R) = 4.9e4 at N = 100). The refinement reaches that floor;
nothing the cloud does can go below it.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import CloudRefineError  # defined with the project's other errors

Array = NDArray[np.float64]

__all__ = [
    "DEFAULT_ACTIVE_TOL",
    "DEFAULT_TOL",
    "EXTENDED_PRECISION",
    "CloudRefineError",
    "CloudRefiner",
    "RefinedAnswer",
]

#: Acceptance tolerance of the cloud's certificate, relative to the size of the terms of each
#: condition (e.g. ``‖H̃ζ + f̃ + G̃ᵀλ̃‖∞ ≤ tol·(‖H̃‖∞‖ζ‖∞ + ‖f̃‖∞ + ‖G̃ᵀ‖∞‖λ̃‖∞)``). An LU solve
#: with partial pivoting is backward stable, and the iterative refinement with extended-precision
#: residuals leaves only the rounding of the solution to float64: ≈ u·|H̃||ζ| per entry, i.e.
#: ≲ 1.1e−16 of that scale (measured 1e−17 … 1e−16 for every mechanism and N). 1e−14 (≈ 90u)
#: accepts those with two orders of margin and nothing coarser: an interior-point answer at eps
#: 1e−9 shows 1e−10 … 1e−9 here and is refined, not accepted. The proxy's certificate
#: (:data:`mpc_privacy_plant.certificate.CLOUD_TOL`) relies on this value.
DEFAULT_TOL = 1e-14
#: Slack threshold of the initial active-set guess when the back-end gave no duals, relative to
#: the row's scale ``‖ĝᵢ‖₁‖ξ‖∞ + |b̂ᵢ|``: above the relative errors of an interior-point answer
#: (≈ 1e−9 … 1e−7 at the cloud's settings), below the slack of clearly inactive rows.
DEFAULT_ACTIVE_TOL = 1e-6
#: True when ``numpy.longdouble`` carries more precision than float64 (x86-64 Linux: 80-bit);
#: otherwise the iterative refinement computes its residuals in float64 (fixed precision).
EXTENDED_PRECISION = bool(np.finfo(np.longdouble).eps < 1e-18)
_LD: type[np.floating[Any]] = np.longdouble if EXTENDED_PRECISION else np.float64
_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class RefinedAnswer:
    """Outcome of :meth:`CloudRefiner.refine` for one instance.

    Attributes
    ----------
    zeta:
        ``(nv,)`` the certified optimiser when ``certified``, else the back-end's ``ζ₀``.
    duals:
        ``(nc,)`` multipliers of ``G̃ζ ≤ ẽ`` (the given rows, unscaled): ``λ̃ ≥ 0`` exactly and
        zero off the active set when ``certified``; else the back-end's ``y₀`` (possibly empty).
    certified:
        True when ``(zeta, duals)`` passed all four KKT conditions of the transformed problem.
    reason:
        ``"ok"`` or the condition that failed / why the refinement gave up.
    active:
        Rows in the final active set.
    iterations:
        KKT solves (active sets tried).
    stationarity, primal, dual, complementarity:
        Relative residuals of the returned pair (see :data:`DEFAULT_TOL`): ``‖H̃ζ + f̃ + G̃ᵀλ̃‖∞``,
        ``max(G̃ζ − ẽ)₊`` (row-wise relative), ``max(−λ̃)₊`` and ``max|λ̃ᵢ(ẽ − G̃ζ)ᵢ|``, each over
        the size of its terms.
    seconds:
        Wall time of the refinement.
    """

    zeta: Array
    duals: Array
    certified: bool
    reason: str
    active: int
    iterations: int
    stationarity: float
    primal: float
    dual: float
    complementarity: float
    seconds: float


def _pow2(v: Array) -> Array:
    """The powers of two nearest (in log scale) to the positive entries of ``v`` (1 where ``v`` is 0)."""
    out = np.ones_like(v)
    pos = v > 0
    out[pos] = np.exp2(np.round(np.log2(v[pos])))
    return out


class CloudRefiner:
    """Active-set refinement for a fixed transformed structure ``(H̃, G̃)``; ``refine`` per instance.

    Parameters
    ----------
    H:
        ``(nv, nv)`` symmetric positive definite (``H̃ = RᵀHR`` with ``H ≻ 0`` and ``R`` invertible).
    G:
        ``(nc, nv)`` constraint matrix (``nc = 0`` allowed).
    tol:
        Certificate tolerance (:data:`DEFAULT_TOL`).
    active_tol:
        Slack threshold of the initial guess (:data:`DEFAULT_ACTIVE_TOL`).
    max_iter:
        Maximum number of KKT solves per instance.
    refinement_steps:
        Maximum iterative-refinement steps per KKT solve (stops earlier once the correction is
        below working precision).
    """

    def __init__(self, H: ArrayLike, G: ArrayLike, *, tol: float = DEFAULT_TOL,
                 active_tol: float = DEFAULT_ACTIVE_TOL, max_iter: int = 30, refinement_steps: int = 4) -> None:
        H_ = np.asarray(H, dtype=np.float64)
        G_ = np.asarray(G, dtype=np.float64)
        if H_.ndim != 2 or H_.shape[0] != H_.shape[1] or H_.shape[0] == 0:
            raise CloudRefineError(f"H must be square and non-empty, got shape {H_.shape}")
        nv = H_.shape[0]
        G_ = G_.reshape(-1, nv) if G_.size else np.zeros((0, nv))
        if not (np.isfinite(H_).all() and np.isfinite(G_).all()):
            raise CloudRefineError("H and G must be finite")
        H_ = 0.5 * (H_ + H_.T)
        self.n_variables, self.n_constraints = nv, int(G_.shape[0])
        self.tol, self.active_tol = float(tol), float(active_tol)
        self.max_iter, self.refinement_steps = int(max_iter), int(refinement_steps)
        diag = np.diag(H_)
        if not np.all(diag > 0):
            raise CloudRefineError("H must be positive definite (a non-positive diagonal entry)")
        # Exact (power-of-two) scaling: ζ = S ξ, rows of G̃S divided by N_G. Same problem, no rounding.
        self._s = _pow2(1.0 / np.sqrt(diag))
        Hs = self._s[:, None] * H_ * self._s[None, :]
        Gs = G_ * self._s[None, :]
        self._n = _pow2(np.linalg.norm(Gs, axis=1)) if self.n_constraints else np.ones(0)
        Gs = Gs / self._n[:, None]
        try:
            self._chol = sla.cho_factor(Hs, check_finite=False)
        except np.linalg.LinAlgError as exc:
            raise CloudRefineError("H is not positive definite; the refinement needs a strictly convex QP") from exc
        self._H, self._G = H_, G_
        self._Hs, self._Gs = Hs, Gs
        self._Hs_ld, self._Gs_ld = Hs.astype(_LD), Gs.astype(_LD)
        self._h_norm = float(np.abs(H_).sum(axis=1).max())
        self._gt_norm = float(np.abs(G_).sum(axis=0).max(initial=0.0))  # ‖G̃ᵀ‖∞
        self._g_rows = np.abs(G_).sum(axis=1)  # ‖G̃ᵢ‖₁ (row-wise scale of G̃ζ)
        self._gs_rows = np.abs(Gs).sum(axis=1)  # the same for the scaled rows

    # -- linear algebra -----------------------------------------------------------------
    def _kkt(self, q: Array, b: Array, act: NDArray[np.intp]) -> tuple[Array, Array]:
        """KKT point ``(ξ, λ̂)`` of the scaled problem for the active rows ``act`` (LU + mixed-precision IR)."""
        nv, na = self.n_variables, act.size
        if na == 0:
            xi: Array = -np.asarray(sla.cho_solve(self._chol, q, check_finite=False), dtype=np.float64)
            q_ld = q.astype(_LD)
            xl = xi.astype(_LD)
            for _ in range(self.refinement_steps):
                res = -q_ld - self._Hs_ld @ xl
                dx = sla.cho_solve(self._chol, res.astype(np.float64), check_finite=False)
                xl = xl + dx.astype(_LD)
                if np.abs(dx).max(initial=0.0) <= _EPS * float(np.abs(xl).max(initial=0.0)):
                    break
            return xl.astype(np.float64), np.zeros(0)
        GA = self._Gs[act]
        K = np.zeros((nv + na, nv + na))
        K[:nv, :nv] = self._Hs
        K[:nv, nv:] = GA.T
        K[nv:, :nv] = GA
        rhs = np.concatenate([-q, b[act]])
        with warnings.catch_warnings():
            warnings.simplefilter("error", sla.LinAlgWarning)
            try:
                lu = sla.lu_factor(K, check_finite=False)
                y = sla.lu_solve(lu, rhs, check_finite=False)
            except (np.linalg.LinAlgError, sla.LinAlgWarning):  # singular / ill-conditioned K (a ValueError: a bug)
                lu = None
        if lu is None or not np.isfinite(y).all():  # dependent active rows: least squares, no refinement
            y = sla.lstsq(K, rhs, check_finite=False)[0]
            return y[:nv], y[nv:]
        GA_ld = self._Gs_ld[act]
        q_ld, b_ld = q.astype(_LD), b[act].astype(_LD)
        yl = y.astype(_LD)
        for _ in range(self.refinement_steps):
            xl, ll = yl[:nv], yl[nv:]
            res = np.concatenate([-q_ld - self._Hs_ld @ xl - GA_ld.T @ ll, b_ld - GA_ld @ xl])
            dy = sla.lu_solve(lu, res.astype(np.float64), check_finite=False)
            yl = yl + dy.astype(_LD)
            if np.abs(dy).max(initial=0.0) <= _EPS * float(np.abs(yl).max(initial=0.0)):
                break
        y = yl.astype(np.float64)
        return y[:nv], y[nv:]

    # -- certificate ----------------------------------------------------------------------
    def residuals(self, zeta: ArrayLike, duals: ArrayLike, q: ArrayLike,
                  b: ArrayLike) -> tuple[float, float, float, float]:
        """Relative KKT residuals ``(stationarity, primal, dual, complementarity)`` of ``(ζ, λ̃)``
        for ``min ½ζᵀH̃ζ + qᵀζ s.t. G̃ζ ≤ b`` (the unscaled problem the cloud holds).

        Scales: stationarity over ``‖H̃‖∞‖ζ‖∞ + ‖q‖∞ + ‖G̃ᵀ‖∞‖λ̃‖∞``; row ``i`` of primal feasibility
        over ``‖G̃ᵢ‖₁‖ζ‖∞ + |bᵢ|``; dual feasibility over ``max(1, ‖λ̃‖∞)``; complementarity
        ``|λ̃ᵢ(b − G̃ζ)ᵢ|`` over ``‖λ̃‖∞ · max_i(‖G̃ᵢ‖₁‖ζ‖∞ + |bᵢ|)``.
        """
        zeta = np.asarray(zeta, dtype=np.float64)
        lam = np.asarray(duals, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        zn = float(np.abs(zeta).max(initial=0.0))
        ln = float(np.abs(lam).max(initial=0.0))
        grad = self._H @ zeta + q + self._G.T @ lam
        s_scale = self._h_norm * zn + float(np.abs(q).max(initial=0.0)) + self._gt_norm * ln
        stat = float(np.abs(grad).max(initial=0.0)) / max(s_scale, np.finfo(np.float64).tiny)
        if not self.n_constraints:
            return stat, 0.0, 0.0, 0.0
        slack = b - self._G @ zeta
        row_scale = np.maximum(self._g_rows * zn + np.abs(b), np.finfo(np.float64).tiny)
        primal = float(np.max(np.maximum(-slack, 0.0) / row_scale))
        dual = float(max(-lam.min(), 0.0)) / max(1.0, ln)
        comp = float(np.max(np.abs(lam * slack))) / max(ln * float(row_scale.max()), np.finfo(np.float64).tiny)
        return stat, primal, dual, comp

    def _certify(self, zeta: Array, lam: Array, q: Array, b: Array) -> tuple[str, tuple[float, float, float, float]]:
        res = self.residuals(zeta, lam, q, b)
        for name, value in zip(("stationarity", "primal_feasibility", "dual_feasibility", "complementarity"),
                               res, strict=True):
            if not value <= self.tol:  # NaN fails too
                return name, res
        return "ok", res

    # -- the refinement ---------------------------------------------------------------------
    def refine(self, zeta0: ArrayLike, duals0: ArrayLike | None, q: ArrayLike, b: ArrayLike) -> RefinedAnswer:
        """Refine the back-end's ``(ζ₀, y₀)`` for the instance ``(q, b) = (f̃, ẽ)`` (module docstring).

        ``duals0`` may be ``None`` or empty (then the guess uses the slacks only). Never raises for
        a bad back-end answer (non-finite ``ζ₀`` gives ``certified=False``); wrong sizes raise
        :class:`CloudRefineError`.
        """
        t0 = time.perf_counter()
        nv, nc = self.n_variables, self.n_constraints
        z0 = np.asarray(zeta0, dtype=np.float64).reshape(-1)
        y0 = np.zeros(0) if duals0 is None else np.asarray(duals0, dtype=np.float64).reshape(-1)
        q_ = np.asarray(q, dtype=np.float64).reshape(-1)
        b_ = np.asarray(b, dtype=np.float64).reshape(-1)
        if z0.size != nv or q_.size != nv or b_.size != nc or y0.size not in (0, nc):
            raise CloudRefineError(f"expected ζ₀, q of size {nv}, b of size {nc} and y₀ of size 0 or {nc}; "
                                   f"got {z0.size}, {q_.size}, {b_.size}, {y0.size}")

        def give_up(reason: str, it: int, active: int) -> RefinedAnswer:
            res = self.residuals(z0, y0, q_, b_) if (y0.size == nc and np.isfinite(z0).all()) else (np.inf,) * 4
            return RefinedAnswer(z0, y0, False, reason, active, it, *res, time.perf_counter() - t0)

        if not (np.isfinite(q_).all() and np.isfinite(b_).all()):
            return give_up("instance data not finite", 0, 0)
        # scaled data (exact): ξ = S⁻¹ζ, q̂ = Sq, rows ĝᵢ = (G̃S)ᵢ/nᵢ, b̂ᵢ = bᵢ/nᵢ, λ̂ = N_G λ̃
        qs = self._s * q_
        bs = b_ / self._n if nc else b_
        if np.isfinite(z0).all():
            xi0 = z0 / self._s
            slack = bs - self._Gs @ xi0
            if y0.size == nc and nc and np.isfinite(y0).all():
                # interior-point indicator in the scaled units (unit rows, unit diagonal of H):
                # active rows have ŷᵢ = O(λ) ≫ ŝᵢ = O(μ/λ), inactive ones the reverse; an active-set
                # back-end's yᵢ > 0 marks exactly its working set.
                active = np.maximum(y0, 0.0) * self._n > np.maximum(slack, 0.0)
            else:
                scale = self._gs_rows * float(np.abs(xi0).max(initial=0.0)) + np.abs(bs)
                active = slack <= self.active_tol * scale
        else:  # no usable primal: start from the empty set (the loop adds the violated rows)
            active = np.zeros(nc, dtype=bool)
        seen: set[bytes] = set()
        it = 0
        for it in range(1, self.max_iter + 1):
            act = np.flatnonzero(active)
            xi, lam_a = self._kkt(qs, bs, act)
            viol = self._Gs @ xi - bs
            lam_scale = max(1.0, float(np.abs(lam_a).max(initial=0.0)))
            bad_primal = viol > self.tol * (self._gs_rows * float(np.abs(xi).max(initial=0.0)) + np.abs(bs))
            bad_dual = lam_a < -self.tol * lam_scale
            # the candidate pair (multipliers clipped at 0) is accepted whenever it certifies, so a
            # weakly active row whose multiplier is 0 up to rounding does not make the set cycle
            lam_hat = np.zeros(nc)
            lam_hat[act] = np.maximum(lam_a, 0.0)
            zeta = self._s * xi
            lam = lam_hat / self._n if nc else lam_hat  # multipliers of the given (unscaled) rows
            reason, res = self._certify(zeta, lam, q_, b_)
            if reason == "ok":
                return RefinedAnswer(zeta, lam, True, "ok", int(act.size), it, *res, time.perf_counter() - t0)
            if not bad_primal.any() and not bad_dual.any():
                return give_up(f"{reason} not certified", it, int(act.size))
            seen.add(active.tobytes())
            new_active = active | bad_primal
            new_active[act[bad_dual]] = False
            if new_active.tobytes() in seen:  # cycling: single moves (most violated in, else most negative out)
                new_active = active.copy()
                if bad_primal.any():
                    new_active[int(np.argmax(viol))] = True
                else:
                    new_active[act[int(np.argmin(lam_a))]] = False
                if new_active.tobytes() in seen:
                    return give_up("active set cycles", it, int(active.sum()))
            active = new_active
        return give_up("active set not found within max_iter", it, int(active.sum()))
