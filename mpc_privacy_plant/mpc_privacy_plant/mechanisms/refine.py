"""Active-set KKT polish of the cloud's answer, in the proxy, on the *plain* problem.

The proxy knows the plain QP ``min ½zᵀHz + qᵀz s.t. Gz ≤ b`` (eq:com_form_without_const)
and receives from the cloud an approximate optimiser ``z̄`` (the mapped-back ``Rζ* + r``).
With the paper's keys (entries in [−10³, 10³]) ``z̄`` carries absolute errors of 1e−2 … 1e−1
(the offset inflates ``f̃ ≈ RᵀHr`` and ``ẽ`` and the interior-point method stops on relative
tolerances). The polish:

1. guesses the active set ``𝒜 = {i : bᵢ − Gᵢ z̄ ≤ τ}``;
2. solves the equality-constrained KKT system ``[H G_𝒜ᵀ; G_𝒜 0][z; λ] = [−q; b_𝒜]``;
3. adds violated rows / drops rows with negative multipliers and repeats (a few times);
4. accepts ``z`` only when it is certified optimal — primal feasible, ``λ ≥ 0``, stationary
   (then, ``H ≻ 0``, it is *the* optimiser whatever the guessed set was); otherwise returns
   ``z̄`` unchanged with ``refined=False`` (fallback).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from mpc_privacy_plant.errors import RefineError  # defined with the project's other errors

Array = NDArray[np.float64]

__all__ = ["KKTPolisher", "RefineError", "RefineResult"]

# Acceptance tolerance (relative). The KKT matrix of the plain quadruple-tank problem has
# cond ≲ 1e7 at N = 50, so a backward-stable solve leaves residuals of order
# 1e7 · 2.2e−16 ≈ 2e−9 relative at worst; 1e−8 accepts those and nothing coarser.
DEFAULT_TOL = 1e-8
# Initial active-set threshold (relative to max(1, ‖b‖∞)): above the errors of a
# well-conditioned cloud answer, below the smallest slack of clearly inactive rows.
DEFAULT_ACTIVE_TOL = 1e-5


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :meth:`KKTPolisher.polish`.

    ``z`` ``(nv,)``: the certified optimiser when ``refined``, else the input ``z̄``.
    ``active``: number of rows in the final active set. ``iterations``: KKT solves.
    ``primal_violation``: ``max(Gz − b, 0)``; ``dual_min``: ``min λ`` (0 without active rows);
    ``stationarity``: ``‖Hz + q + G_𝒜ᵀλ‖∞``; ``reason``: ``"ok"`` or why it fell back;
    ``seconds``: wall time of the polish.
    """

    z: Array
    refined: bool
    active: int
    iterations: int
    primal_violation: float
    dual_min: float
    stationarity: float
    reason: str
    seconds: float


class KKTPolisher:
    """Polish for a fixed plain QP structure ``(H, G)``; ``polish(z̄, q, b)`` per instance.

    ``H`` ``(nv, nv)`` must be positive definite (the plain dense MPC Hessian
    ``2(𝓡 + 𝓢ᵀ𝓠𝓢)`` with ``R ≻ 0``); ``G`` ``(c, nv)``.
    """

    def __init__(self, H: Array, G: Array, *, tol: float = DEFAULT_TOL,
                 active_tol: float = DEFAULT_ACTIVE_TOL, max_iter: int = 30) -> None:
        H = np.asarray(H, dtype=np.float64)
        G = np.asarray(G, dtype=np.float64)
        if H.ndim != 2 or H.shape[0] != H.shape[1]:
            raise RefineError(f"H must be square, got shape {H.shape}")
        if G.ndim != 2 or G.shape[1] != H.shape[0]:
            raise RefineError(f"G must have {H.shape[0]} columns, got shape {G.shape}")
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(G))):
            raise RefineError("H and G must be finite")
        self.H = H
        self.G = G
        self.tol = float(tol)
        self.active_tol = float(active_tol)
        self.max_iter = int(max_iter)
        try:
            self._chol = sla.cho_factor(H)
        except np.linalg.LinAlgError as exc:
            raise RefineError("H is not positive definite; the KKT polish needs a strictly convex QP") from exc
        self._h_norm = float(np.abs(H).max(initial=1.0))
        self._row_norm = np.linalg.norm(G, axis=1) if G.shape[0] else np.zeros(0)

    def _solve_kkt(self, q: Array, b: Array, act: NDArray[np.intp]) -> tuple[Array, Array]:
        nv = self.H.shape[0]
        if act.size == 0:
            return -sla.cho_solve(self._chol, q), np.zeros(0)
        GA = self.G[act]
        K = np.zeros((nv + act.size, nv + act.size))
        K[:nv, :nv] = self.H
        K[:nv, nv:] = GA.T
        K[nv:, :nv] = GA
        rhs = np.concatenate([-q, b[act]])
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", sla.LinAlgWarning)
                sol = sla.solve(K, rhs, assume_a="sym", check_finite=False)
            if not np.all(np.isfinite(sol)):
                raise np.linalg.LinAlgError("non-finite KKT solution")
        except (np.linalg.LinAlgError, sla.LinAlgWarning):
            sol = sla.lstsq(K, rhs, check_finite=False)[0]
        return sol[:nv], sol[nv:]

    def polish(self, z_bar: Array, q: Array, b: Array) -> RefineResult:
        """Refine ``z̄`` ``(nv,)`` for data ``q`` ``(nv,)``, ``b`` ``(c,)`` (see module docstring)."""
        t0 = time.perf_counter()
        z_bar = np.asarray(z_bar, dtype=np.float64).reshape(-1)
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        b = np.asarray(b, dtype=np.float64).reshape(-1)
        nv, nc = self.H.shape[0], self.G.shape[0]
        if z_bar.size != nv or q.size != nv or b.size != nc:
            raise RefineError(f"expected z̄ and q of size {nv} and b of size {nc}, "
                              f"got {z_bar.size}, {q.size}, {b.size}")
        if not np.all(np.isfinite(z_bar)):
            return RefineResult(z_bar, False, 0, 0, np.inf, np.nan, np.inf,
                                "cloud answer is not finite", time.perf_counter() - t0)
        b_scale = max(1.0, float(np.abs(b).max(initial=0.0)))
        slack = b - self.G @ z_bar
        active = slack <= self.active_tol * b_scale * np.maximum(1.0, self._row_norm)
        seen: set[bytes] = set()
        z, lam = z_bar, np.zeros(0)
        primal = dual_min = stat = np.inf
        it = 0
        for it in range(1, self.max_iter + 1):
            act = np.flatnonzero(active)
            z, lam = self._solve_kkt(q, b, act)
            viol = self.G @ z - b
            grad = self.H @ z + q
            if act.size:
                grad = grad + self.G[act].T @ lam
            lam_scale = max(1.0, float(np.abs(lam).max(initial=0.0)))
            g_scale = max(1.0, float(np.abs(q).max(initial=0.0)), self._h_norm * float(np.abs(z).max()))
            primal = float(max(viol.max(initial=0.0), 0.0))
            dual_min = float(lam.min(initial=0.0))
            stat = float(np.abs(grad).max(initial=0.0))
            bad_primal = viol > self.tol * b_scale
            bad_dual = lam < -self.tol * lam_scale
            if not bad_primal.any() and not bad_dual.any():
                if stat <= self.tol * g_scale:
                    return RefineResult(z, True, int(act.size), it, primal, dual_min, stat, "ok",
                                        time.perf_counter() - t0)
                break
            seen.add(active.tobytes())
            new_active = active | bad_primal
            new_active[act[bad_dual]] = False
            if new_active.tobytes() in seen:
                # Cycling: fall back to single moves (most violated row in, else most negative out).
                new_active = active.copy()
                if bad_primal.any():
                    new_active[int(np.argmax(viol))] = True
                else:
                    new_active[act[int(np.argmin(lam))]] = False
                if new_active.tobytes() in seen:
                    break
            active = new_active
        return RefineResult(z_bar, False, int(active.sum()), it, primal, dual_min, stat,
                            "active set not certified", time.perf_counter() - t0)
