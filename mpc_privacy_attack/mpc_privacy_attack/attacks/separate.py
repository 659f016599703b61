"""Attacks on the separate form (Section 3): Theorem 1, Corollaries 1–2 and the two remarks.

The cloud receives the transformed model ``(Ã, B̃, C̃)`` of eq:lin_transformed and the
stage weight ``M̃ = 𝐋ᵀ M 𝐋`` of eq:mod_cost (eq:L_form_tr); with the side knowledge that
``M = bdiag(Q, R)`` (Assumption assum:cloud_knowledge) it peels ``M̃`` block by block
(proof of Theorem 1, eq_M_tilde):

    R̂ = M̃₂₂ = 𝐆⁻ᵀR𝐆⁻¹,  𝐅𝐓⁻¹ = −R̂⁻¹M̃₂₁,  Q̂ = M̃₁₁ − (𝐅𝐓⁻¹)ᵀR̂(𝐅𝐓⁻¹),  Â = Ã + B̃(𝐅𝐓⁻¹).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from ._linalg import as_matrix, rel_residual, sym
from .result import AttackRefused, AttackResult, gap_rank

Array = NDArray[np.float64]

__all__ = [
    "corollary1_affine",
    "corollary2_lifted",
    "homogeneous_part",
    "polynomial_input_remark",
    "structured_noise_remark",
    "theorem1_separate",
]


def _split_M(M_t: Array, n: int, m: int) -> tuple[Array, Array, Array, float]:
    if M_t.shape != (n + m, n + m):
        raise ValueError(f"M_tilde must have shape {(n + m, n + m)}, got {M_t.shape}")
    asym = rel_residual(M_t, M_t.T)
    M = sym(M_t)
    return M[:n, :n], M[n:, :n], M[n:, n:], asym


def _min_eig_ratio(X: Array) -> float:
    w = np.linalg.eigvalsh(sym(X))
    scale = max(float(np.max(np.abs(w))), np.finfo(float).tiny)
    return float(w[0] / scale)


def theorem1_separate(A_tilde: object, B_tilde: object, M_tilde: object, *, rtol: float = 1e-10) -> AttackResult:
    """Theorem 1 (thrm:LQ_sep_main): peel ``M̃`` and undo the fake feedback.

    Inputs (what the cloud sees): ``Ã (n, n)``, ``B̃ (n, m)``, ``M̃ (n+m, n+m)``.
    Side knowledge: ``M`` is block diagonal. Estimates: ``R_hat = 𝐆⁻ᵀR𝐆⁻¹ (m, m)``,
    ``FT_inv = 𝐅𝐓⁻¹ (m, n)``, ``Q_hat = 𝐓⁻ᵀQ𝐓⁻¹ (n, n)``, ``A_hat = 𝐓A𝐓⁻¹ (n, n)``,
    ``eigenvalues`` of ``A``. Refuses if ``M̃₂₂`` is singular (then ``R ≻ 0`` fails).
    """
    A_t = as_matrix(A_tilde, "A_tilde")
    n = A_t.shape[0]
    B_t = as_matrix(B_tilde, "B_tilde", (n, None))
    m = B_t.shape[1]
    M11, M21, M22, asym = _split_M(as_matrix(M_tilde, "M_tilde"), n, m)
    s = np.linalg.svd(M22, compute_uv=False)
    if s[-1] <= rtol * max(s[0], np.finfo(float).tiny):
        raise AttackRefused("M22 nonsingular (R > 0)", "block (2,2) of M_tilde is singular")
    R_hat = M22
    FT = -np.linalg.solve(R_hat, M21)
    Q_hat = sym(M11 - FT.T @ R_hat @ FT)
    A_hat = A_t + B_t @ FT
    return AttackResult(
        name="theorem1_separate",
        estimates={"R_hat": R_hat, "FT_inv": FT, "Q_hat": Q_hat, "A_hat": A_hat,
                   "eigenvalues": np.linalg.eigvals(A_hat)},
        diagnostics={"M_asymmetry": asym, "cond_R_hat": float(s[0] / s[-1]),
                     "Q_hat_min_eig_ratio": _min_eig_ratio(Q_hat),
                     "R_hat_min_eig_ratio": _min_eig_ratio(R_hat)},
        preconditions={"M22 nonsingular (R > 0)": True,
                       "M_tilde symmetric": asym < 1e-9,
                       "Q_hat PSD (block-diagonal M consistent)": _min_eig_ratio(Q_hat) > -1e-9},
    )


def corollary1_affine(A_tilde: object, B_tilde: object, M_tilde: object, *,
                      offset: object | None = None, linear_term: object | None = None,
                      rtol: float = 1e-10) -> AttackResult:
    """Corollary 1 (cor:affine): the affine transformation eq:affine_tr changes nothing quadratic.

    The transformed system eq:aff_tr_system has the same ``Ã, B̃`` plus a constant
    ``offset (n,)``; the cost eq:aff_tr_cost has the same quadratic weight ``M̃`` plus a
    linear term ``linear_term (n+m,)`` and constants. Theorem 1 on ``(Ã, B̃, M̃)`` gives
    the same estimates; the offsets are only checked for shape and reported as ignored.
    """
    res = theorem1_separate(A_tilde, B_tilde, M_tilde, rtol=rtol)
    n = res.estimates["A_hat"].shape[0]
    m = res.estimates["R_hat"].shape[0]
    if offset is not None and np.asarray(offset).size != n:
        raise ValueError(f"offset must have {n} entries")
    if linear_term is not None and np.asarray(linear_term).size != n + m:
        raise ValueError(f"linear_term must have {n + m} entries")
    res.name = "corollary1_affine"
    res.diagnostics["offsets_ignored"] = [k for k, v in (("offset", offset), ("linear_term", linear_term))
                                          if v is not None]
    return res


def corollary2_lifted(A_tilde: object, B_tilde: object, M_tilde: object, *, rtol: float = 1e-9) -> AttackResult:
    """Corollary 2 (cor:high_dim_sep): the lifted transformation eq:T_high.

    Inputs: ``Ã = T̄(A − BḠˡF̄)T̄ˡ (n̄, n̄)``, ``B̃ = T̄BḠˡ (n̄, m̄)``, ``M̃ (n̄+m̄, n̄+m̄)`` of
    eq:M_tilde_high. ``M̃₂₂ = (Ḡˡ)ᵀRḠˡ`` has rank ``m`` (gap-chosen); the particular
    solution ``(F̄T̄ˡ)_p = −M̃₂₂⁺M̃₂₁`` (eq:FTL) is enough because any kernel part is
    annihilated by ``B̃`` and by ``M̃₂₂``. Estimates: ``A_hat = T̄AT̄ˡ``, ``Q_hat =
    (T̄ˡ)ᵀQT̄ˡ``, ``R_hat = M̃₂₂``, ``FT_particular``, ``n`` and ``m`` (the hidden
    dimensions, from the ranks of ``Â`` and ``M̃₂₂``; A is nonsingular by
    Assumption Assum: A_inv) and ``eigenvalues_nonzero`` (the multiset mspec_nz(A):
    the ``n`` eigenvalues of ``Â`` of largest modulus).
    """
    A_t = as_matrix(A_tilde, "A_tilde")
    nb = A_t.shape[0]
    B_t = as_matrix(B_tilde, "B_tilde", (nb, None))
    mb = B_t.shape[1]
    M11, M21, M22, asym = _split_M(as_matrix(M_tilde, "M_tilde"), nb, mb)
    U, s, Vt = np.linalg.svd(M22)
    if s[0] == 0.0:
        raise AttackRefused("M22 nonzero (R > 0)", "block (2,2) of M_tilde is zero")
    m, gap_m = gap_rank(s, rtol=rtol)
    # Pseudo-inverse on the gap-chosen range of M22 (not a default cut-off).
    M22_pinv = (Vt[:m].T / s[:m]) @ U[:, :m].T
    FT_p = -M22_pinv @ M21
    eq_res = rel_residual(-M22 @ FT_p, M21)
    Q_hat = sym(M11 - FT_p.T @ M22 @ FT_p)
    A_hat = A_t + B_t @ FT_p
    sA = np.linalg.svd(A_hat, compute_uv=False)
    n, gap_n = gap_rank(sA, rtol=rtol)
    eig = np.linalg.eigvals(A_hat)
    eig_nz = eig[np.argsort(-np.abs(eig), kind="stable")[:n]]
    return AttackResult(
        name="corollary2_lifted",
        estimates={"A_hat": A_hat, "Q_hat": Q_hat, "R_hat": M22, "FT_particular": FT_p,
                   "eigenvalues_nonzero": eig_nz, "n": n, "m": m},
        diagnostics={"M_asymmetry": asym, "rank_M22": m, "gap_M22": gap_m, "rank_A_hat": n,
                     "gap_A_hat": gap_n, "FTL_residual": eq_res, "singular_values_M22": s,
                     "singular_values_A_hat": sA},
        preconditions={"M22 nonzero (R > 0)": True, "eq:FTL consistent": eq_res < 1e-8,
                       "lifted (n < n_bar)": n < nb, "lifted (m < m_bar)": m < mb},
    )


def homogeneous_part(fun: Callable[[Array], Array | float], dim: int, degree: int, order: int,
                     *, scale: float = 1.0) -> Array:
    """Homogeneous part of exact degree ``order`` (1 or 2) of a polynomial ``fun: R^dim → R^q``.

    ``fun`` must be a polynomial of total degree ≤ ``degree``. Along a ray ``t·w`` it is
    a polynomial in ``t`` of degree ≤ ``degree``; fitting it exactly on ``degree+1``
    Chebyshev nodes in ``[−scale, scale]`` isolates the ``t^order`` coefficient. For
    ``order = 1`` returns the Jacobian at 0, shape ``(q, dim)`` (scalar ``fun``: ``(1, dim)``);
    for ``order = 2`` returns the symmetric matrix ``S`` of the quadratic form ``wᵀSw``
    (scalar ``fun`` only), shape ``(dim, dim)``, by polarisation.
    """
    if order not in (1, 2):
        raise ValueError("order must be 1 or 2")
    if degree < order:
        raise ValueError("degree must be >= order")
    k = np.arange(degree + 1)
    t = scale * np.cos((2 * k + 1) * np.pi / (2 * degree + 2))
    V = np.vander(t, degree + 1, increasing=True)

    def coeff(w: Array) -> Array:
        vals = np.array([np.atleast_1d(np.asarray(fun(ti * w), dtype=np.float64)) for ti in t])
        return np.linalg.solve(V, vals)[order]

    eye = np.eye(dim)
    if order == 1:
        return np.stack([coeff(eye[j]) for j in range(dim)], axis=1)
    diag = np.array([coeff(eye[j])[0] for j in range(dim)])
    S = np.diag(diag)
    for i in range(dim):
        for j in range(i + 1, dim):
            S[i, j] = S[j, i] = 0.5 * (coeff(eye[i] + eye[j])[0] - diag[i] - diag[j])
    return S


def polynomial_input_remark(dynamics: Callable[[Array, Array], Array], stage_cost: Callable[[Array, Array], float],
                            n: int, m: int, degree: int, *, rtol: float = 1e-10) -> AttackResult:
    """Remark "Polynomial form of eq:iso" (eq:nonlinear_input, eq:non_tr_system, eq:non_tr_cost).

    Inputs: the transformed dynamics ``x̃⁺ = dynamics(x̃, ũ)`` and stage cost
    ``stage_cost(x̃, ũ)`` as the cloud receives them (polynomials of degree ≤ ``degree``
    in ``(x̃, ũ)``, ``x̃ ∈ R^n``, ``ũ ∈ R^m``). Because ``φ`` has only monomials of degree
    ≥ 2 in ``x̃`` and none in ``ũ``, the degree-1 part of the dynamics is ``[Ã B̃]`` and
    the ``ũũ`` and ``ũx̃`` blocks of the degree-2 part of the cost are exactly ``R̂`` and
    ``−R̂𝐅𝐓⁻¹`` (the ``x̃x̃`` block is contaminated by ``2r_uᵀRφ``, so ``Q`` is *not*
    claimed). Estimates: ``R_hat = 𝐆⁻ᵀR𝐆⁻¹``, ``FT_inv``, ``A_hat = 𝐓A𝐓⁻¹``, ``eigenvalues``.
    """
    dim = n + m
    lin = homogeneous_part(lambda w: dynamics(w[:n], w[n:]), dim, degree, 1)
    if lin.shape != (n, dim):
        raise ValueError(f"dynamics must return {n} entries")
    A_t, B_t = lin[:, :n], lin[:, n:]
    S = homogeneous_part(lambda w: stage_cost(w[:n], w[n:]), dim, degree, 2)
    R_hat = S[n:, n:]
    s = np.linalg.svd(R_hat, compute_uv=False)
    if s[-1] <= rtol * max(s[0], np.finfo(float).tiny):
        raise AttackRefused("M22 nonsingular (R > 0)", "the u-u block of the quadratic cost part is singular")
    FT = -np.linalg.solve(R_hat, S[n:, :n])
    A_hat = A_t + B_t @ FT
    return AttackResult(
        name="polynomial_input_remark",
        estimates={"R_hat": R_hat, "FT_inv": FT, "A_hat": A_hat, "A_tilde": A_t, "B_tilde": B_t,
                   "eigenvalues": np.linalg.eigvals(A_hat)},
        diagnostics={"cond_R_hat": float(s[0] / s[-1]), "Q_claimed": False},
        preconditions={"M22 nonsingular (R > 0)": True},
    )


def structured_noise_remark(B_h: object, u_tilde: object, *, m: int | None = None,
                            rtol: float = 1e-9) -> AttackResult:
    """Remark "Structured noise and signal privacy" (eq:high_C_input, eq:lin_trans_high, eq:Quk).

    Inputs: ``B_h = T̄BḠˡ (n̄, m̄)`` and the received inputs ``u_tilde (K, m̄)`` (rows
    ``ũ_k = Ḡu_k + b̄_k``, ``b̄_k ∈ ker Ḡˡ``). Side knowledge: ``B`` has full column rank,
    so ``ker Ḡˡ = ker B_h``. The rank of ``B_h`` (gap-chosen) is the hidden ``m``; a row-space
    basis ``Ḡˡ_rs (m, m̄)`` of ``B_h`` gives ``Ḡˡ_rs ũ_k = Q̄u_k`` with an unknown invertible
    ``Q̄`` (eq:Quk): the noise is removed exactly. Estimates: ``m``, ``G_rs``, ``Qu (K, m)``.
    Refuses if ``B_h`` has full column rank (nothing is hidden by the noise, or the
    full-column-rank side knowledge on ``B`` does not apply) or is zero. The side knowledge
    itself cannot be checked from ``B_h`` alone (a rank-deficient ``B`` just shows a smaller
    ``m``); if the cloud also knows ``m`` it is checked ("B full column rank": rank B_h = m).
    """
    Bh = as_matrix(B_h, "B_h")
    mb = Bh.shape[1]
    U = as_matrix(u_tilde, "u_tilde")
    if U.shape[1] != mb:
        if U.shape[0] == mb:
            raise ValueError(f"u_tilde must have shape (K, {mb}); got its transpose")
        raise ValueError(f"u_tilde must have {mb} columns")
    _, s, Vt = np.linalg.svd(Bh)
    if s[0] == 0.0:
        raise AttackRefused("B_h nonzero", "B_h is zero")
    rank, gap = gap_rank(s, rtol=rtol)
    if rank >= mb:
        raise AttackRefused("B full column rank with m < m_bar",
                            f"B_h has full column rank {mb}: no kernel to remove the noise from")
    if m is not None and rank != m:
        raise AttackRefused("B full column rank", f"rank B_h = {rank} differs from the known m = {m}: "
                            "B is not of full column rank, ker B_h is larger than ker G_bar^l")
    m = rank
    G_rs = Vt[:m]
    kernel = Vt[m:].T
    return AttackResult(
        name="structured_noise_remark",
        estimates={"m": m, "G_rs": G_rs, "Qu": U @ G_rs.T, "noise": U @ kernel @ kernel.T},
        diagnostics={"singular_values_B_h": s, "gap": gap, "kernel_dim": mb - m},
        preconditions={"B full column rank with m < m_bar": True, "B_h nonzero": True},
    )
