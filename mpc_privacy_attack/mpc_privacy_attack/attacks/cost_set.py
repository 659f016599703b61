"""The cost uncertainty set 𝒥 of Theorem 2 (eq:J_theorem) / 𝒥_t of Theorem 3 (eq:J_theorem_up_to_sim).

Given the recovered ``A, B, R`` (or ``A_t, B_t, R``) and the cost matrices ``H`` and ``F``
(or ``F_t = TᵀF``), the consistency set eq:set_Q_P_original is the affine set of
symmetric pairs ``(Q̂, P̂)`` with

    𝒮ᵀ𝒬̂𝒮 = ½H − 𝓡,    𝒯ᵀ𝒬̂𝒮 = ½F,     𝒬̂ = bdiag(Q̂, …, Q̂, P̂),

intersected with ``Q̂ ⪰ 0, P̂ ⪰ 0``. Its linear part is computed numerically (a gap-chosen
null space of the vectorised equations) and compared with the paper's parametrisation
``(X − AᵀXA, X)``, ``XB = 0`` (eq:DeltaP_DeltaQ), whose dimension is ``(n−r)(n−r+1)/2`` with
``r = rank B``. A small semidefinite program in Clarabel (PSD triangle cones) finds a
central consistent pair (maximising the smallest eigenvalue of ``Q̂`` and ``P̂``) and
measures the extent of 𝒥: the range of each null-space coordinate over the PSD set.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from mpc_privacy_cloud.mpc.dense import prediction_matrices

from ._linalg import as_matrix, sym
from .result import AttackRefused, AttackResult, gap_rank

Array = NDArray[np.float64]

__all__ = ["cost_uncertainty_set", "smat", "svec"]

_SQRT2 = np.sqrt(2.0)


def _triu_index(n: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Upper triangle, column-major (Clarabel's PSDTriangleConeT order): (i, j) with i ≤ j."""
    jj, ii = np.meshgrid(np.arange(n), np.arange(n))
    mask = ii <= jj
    return ii.T[mask.T], jj.T[mask.T]


def svec(X: Array) -> Array:
    """Scaled vectorisation of a symmetric matrix (off-diagonals × √2), Clarabel's order."""
    i, j = _triu_index(X.shape[0])
    v = X[i, j].copy()
    v[i != j] *= _SQRT2
    return v


def smat(v: Array, n: int) -> Array:
    """Inverse of :func:`svec`."""
    i, j = _triu_index(n)
    w = np.asarray(v, dtype=np.float64).copy()
    w[i != j] /= _SQRT2
    X = np.zeros((n, n))
    X[i, j] = w
    X[j, i] = w
    return X


def _solve_sdp(P_obj: Array, q: Array, A_psd: list[Array], b_psd: list[Array], n: int,
               extra_A: Array | None = None, extra_b: Array | None = None) -> tuple[str, Array | None]:
    """min qᵀx s.t. smat(b_k − A_k x) ⪰ 0 (each n×n), extra_b − extra_A x ≥ 0."""
    blocks_A = [*A_psd]
    blocks_b = [*b_psd]
    cones: list = [clarabel.PSDTriangleConeT(n) for _ in A_psd]
    if extra_A is not None:
        blocks_A.append(extra_A)
        blocks_b.append(np.zeros(extra_A.shape[0]) if extra_b is None else extra_b)
        cones.append(clarabel.NonnegativeConeT(extra_A.shape[0]))
    A = sp.csc_matrix(np.vstack(blocks_A))
    b = np.concatenate(blocks_b)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(sp.csc_matrix(P_obj), q, A, b, cones, settings)
    sol = solver.solve()
    status = str(sol.status)
    x = np.asarray(sol.x) if "Solved" in status else None
    return status, x


def cost_uncertainty_set(A: object, B: object, R: object, H: object, F: object, N: int, *,
                         rtol: float = 1e-9, extent: bool = True) -> AttackResult:
    """Analyse 𝒥 (eq:J_theorem) for recovered ``A (n,n)``, ``B (n,m)``, ``R (m,m)`` and ``H (Nm,Nm)``, ``F (n,Nm)``.

    Estimates: ``Q_hat``, ``P_hat`` (a consistent PSD pair, central in the sense of the
    largest common smallest eigenvalue), ``null_basis`` (``d`` pairs ``(ΔQ, ΔP)``,
    orthonormal in the Frobenius sense). Diagnostics: ``dimension`` (``d``), the paper's
    predicted dimension, the equation residual, ``extent`` (per null direction the interval
    of coordinates keeping both PSD; ``inf`` when unbounded), ``singleton``.
    Refuses if the equations have no PSD solution (the recovered matrices are inconsistent).
    """
    Am = as_matrix(A, "A")
    n = Am.shape[0]
    Bm = as_matrix(B, "B", (n, None))
    m = Bm.shape[1]
    Rm = as_matrix(R, "R", (m, m))
    Hm = as_matrix(H, "H", (N * m, N * m))
    Fm = as_matrix(F, "F", (n, N * m))
    S_cal, T_cal, _, _ = prediction_matrices(Am, Bm, N)
    lhs_H = sym(0.5 * Hm - np.kron(np.eye(N), Rm))
    lhs_F = 0.5 * Fm
    nt = n * (n + 1) // 2
    # Linear map (svec Q̂, svec P̂) ↦ (𝒮ᵀ𝒬̂𝒮, 𝒯ᵀ𝒬̂𝒮); columns by evaluating on basis matrices.
    Sb = S_cal.reshape(N, n, N * m)  # block rows
    Tb = T_cal.reshape(N, n, n)
    cols = []
    eye_t = np.eye(nt)
    for which in ("Q", "P"):
        for k in range(nt):
            E = smat(eye_t[k], n)
            if which == "Q":
                SE = np.einsum("kab,kbc->kac", np.broadcast_to(E, (N - 1, n, n)), Sb[:-1])
                outH = np.einsum("kai,kaj->ij", Sb[:-1], SE)
                outF = np.einsum("kai,kaj->ij", Tb[:-1], SE)
            else:
                SE = E @ Sb[-1]
                outH = Sb[-1].T @ SE
                outF = Tb[-1].T @ SE
            cols.append(np.concatenate([svec(sym(outH)), outF.ravel()]))
    L = np.array(cols).T  # rows: equations, cols: 2 nt unknowns
    rhs = np.concatenate([svec(lhs_H), lhs_F.ravel()])
    # Column equilibration first, so the singular-value gap reflects rank, not column scaling
    # (the P columns carry one block of 𝒬, the Q columns N − 1 of them).
    col = np.linalg.norm(L, axis=0)
    col[col == 0.0] = 1.0
    Ls = L / col
    U, s, Vt = np.linalg.svd(Ls, full_matrices=True)
    rank, gap = gap_rank(s, rtol=rtol, max_rank=2 * nt)
    if s.size < 2 * nt:
        s = np.concatenate([s, np.zeros(2 * nt - s.size)])
    x_p = (Vt[:rank].T @ ((U[:, :rank].T @ rhs) / s[:rank])) / col
    eq_res = float(np.linalg.norm(L @ x_p - rhs) / max(np.linalg.norm(rhs), np.finfo(float).tiny))
    if eq_res > 1e-6:
        raise AttackRefused("H, F consistent with (A, B, R)",
                            f"no symmetric (Q, P) reproduces H and F (relative residual {eq_res:.1e})")
    null = Vt[rank:].T / col[:, None]  # null space in the original coordinates …
    if null.shape[1]:
        null = np.linalg.qr(null)[0]  # … orthonormal (Frobenius on (ΔQ, ΔP), svec is an isometry)
    d = null.shape[1]
    rB = int(np.linalg.matrix_rank(Bm))
    predicted = (n - rB) * (n - rB + 1) // 2
    Q0, P0 = smat(x_p[:nt], n), smat(x_p[nt:], n)
    scale = max(float(np.linalg.norm(Q0)), float(np.linalg.norm(P0)), 1.0)

    # Central PSD point: maximise t s.t. Q̂ − tI ⪰ 0, P̂ − tI ⪰ 0 over Q̂, P̂ = x_p + null·y, t ≤ scale.
    svec_I = svec(np.eye(n))
    dq = null[:nt]
    dp = null[nt:]
    Aq = -np.hstack([dq, -svec_I[:, None]])
    Ap = -np.hstack([dp, -svec_I[:, None]])
    cap_A = np.zeros((1, d + 1))
    cap_A[0, -1] = 1.0
    c = np.zeros(d + 1)
    c[-1] = -1.0
    status, sol = _solve_sdp(np.zeros((d + 1, d + 1)), c, [Aq, Ap], [x_p[:nt], x_p[nt:]], n,
                             cap_A, np.array([scale]))
    if sol is None:
        raise AttackRefused("consistent PSD (Q, P) exists", f"no consistent PSD pair (SDP status {status})")
    y, t = sol[:d], float(sol[-1])
    if t < -1e-7 * scale:
        raise AttackRefused("consistent PSD (Q, P) exists",
                            f"best smallest eigenvalue {t:.2e} < 0: the recovered matrices are inconsistent")
    Q_hat = smat(x_p[:nt] + dq @ y, n)
    P_hat = smat(x_p[nt:] + dp @ y, n)

    widths: list[tuple[float, float]] = []
    if extent and d > 0:
        b_q = svec(Q_hat)
        b_p = svec(P_hat)
        for k in range(d):
            lo_hi = []
            for sign in (1.0, -1.0):
                ck = np.zeros(d)
                ck[k] = sign
                st, xs = _solve_sdp(np.zeros((d, d)), ck, [-dq, -dp], [b_q, b_p], n)
                if xs is None:
                    lo_hi.append(-np.inf if "DualInfeasible" in st else np.nan)
                else:
                    lo_hi.append(float(sign * xs[k]))
            widths.append((-lo_hi[1], lo_hi[0]))  # (max, min) per direction
    extent_list = [(mn, mx) for mx, mn in widths]
    max_width = max((mx - mn for mn, mx in extent_list), default=0.0)
    singleton = d == 0 or max_width <= 1e-7 * scale
    return AttackResult(
        name="cost_uncertainty_set",
        estimates={"Q_hat": Q_hat, "P_hat": P_hat,
                   "null_basis": [(smat(dq[:, k], n), smat(dp[:, k], n)) for k in range(d)]},
        diagnostics={"dimension": d, "dimension_predicted_XB0": predicted, "equation_residual": eq_res,
                     "rank_gap": gap, "central_min_eig": t, "extent": extent_list,
                     "max_width": max_width, "singleton": singleton, "sdp_status": status},
        preconditions={"consistent PSD (Q, P) exists": True, "J singleton": bool(singleton),
                       "dimension matches (X - A'XA, X), XB = 0": d == predicted},
    )
