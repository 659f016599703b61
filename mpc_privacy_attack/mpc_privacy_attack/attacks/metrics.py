"""Comparison metrics that respect what each attack claims (similarity-invariant where needed)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_discrete_lyapunov
from scipy.optimize import linear_sum_assignment

from mpc_privacy_cloud.mpc.dense import markov_blocks
from mpc_privacy_cloud.mpc.lti import transmission_zeros

Array = NDArray[np.float64]

__all__ = [
    "eig_error",
    "epsilon_Y",
    "markov_error",
    "match_values",
    "relative_error",
    "similarity_residual",
    "transmission_zeros_of",
    "unmatched_count",
    "zero_error",
]


def relative_error(true: object, est: object) -> float:
    """``‖est − true‖_F / ‖true‖_F`` (eq:A_error_index: ε_A, ε_B where an attack claims A itself)."""
    t = np.asarray(true, dtype=np.float64)
    e = np.asarray(est, dtype=np.float64)
    if t.shape != e.shape:
        raise ValueError(f"shapes differ: {t.shape} vs {e.shape}")
    return float(np.linalg.norm(e - t) / max(float(np.linalg.norm(t)), np.finfo(float).tiny))


def match_values(true: object, est: object) -> tuple[NDArray, NDArray]:
    """Optimal one-to-one matching of two multisets of complex numbers (min total |difference|).

    Returns ``(true_matched, est_matched)`` of equal length ``min(len)``.
    """
    t = np.asarray(true, dtype=complex).reshape(-1)
    e = np.asarray(est, dtype=complex).reshape(-1)
    cost = np.abs(t[:, None] - e[None, :])
    rows, cols = linear_sum_assignment(cost)
    return t[rows], e[cols]


def eig_error(true: object, est: object) -> float:
    """Permutation-invariant eigenvalue error: max over matched pairs of ``|λ̂ − λ| / |λ|``.

    The two multisets are matched by an optimal assignment (scipy.optimize.linear_sum_assignment
    on ``|λ̂ − λ|``); every entry left unmatched (the counts differ: an estimate of the wrong
    order, a missing or an extra eigenvalue) scores ``inf``, so the result is ``inf`` whenever
    the counts differ, and also when either set is empty (issue 16: a wrong order is never a
    good score). See :func:`unmatched_count` for how many entries are unmatched.
    """
    t = np.asarray(true, dtype=complex).reshape(-1)
    e = np.asarray(est, dtype=complex).reshape(-1)
    if t.size == 0 or e.size == 0 or t.size != e.size:
        return float("inf")
    t, e = match_values(t, e)
    return float(np.max(np.abs(e - t) / np.maximum(np.abs(t), np.finfo(float).tiny)))


def unmatched_count(true: object, est: object) -> int:
    """Entries of the two spectra that :func:`eig_error` cannot match: ``|#true − #est|``."""
    return abs(np.asarray(true).size - np.asarray(est).size)


def zero_error(true_zeros: object, est_zeros: object) -> float:
    """Relative error of transmission zeros after optimal matching (``inf`` if counts differ)."""
    t = np.asarray(true_zeros, dtype=complex).reshape(-1)
    e = np.asarray(est_zeros, dtype=complex).reshape(-1)
    if t.size != e.size:
        return float("inf")
    if t.size == 0:
        return 0.0
    return eig_error(t, e)


def transmission_zeros_of(A: ArrayLike, B: ArrayLike, C: ArrayLike) -> NDArray:
    """Transmission zeros of an estimate (Figure 3); wraps ``mpc_privacy_cloud.mpc.lti.transmission_zeros``."""
    return transmission_zeros(A, B, C)


def markov_error(true: tuple[ArrayLike, ArrayLike, ArrayLike], est: tuple[ArrayLike, ArrayLike, ArrayLike],
                 count: int = 20) -> float:
    """Relative error of the first ``count`` Markov parameters ``CA^{k−1}B`` (similarity invariant)."""
    At, Bt, Ct = (np.asarray(x, dtype=np.float64) for x in true)
    Ae, Be, Ce = (np.asarray(x, dtype=np.float64) for x in est)
    ht = markov_blocks(At, Bt, Ct, count)
    he = markov_blocks(Ae, Be, Ce, count)
    return relative_error(ht, he)


def similarity_residual(A: object, B: object, A_hat: object, B_hat: object) -> float:
    """How far ``(Â, B̂)`` is from ``(SAS⁻¹, SB)`` for the best ``S`` (pairs without ``C``).

    ``S`` is fitted from the controllability matrices, ``S = 𝒦̂𝒦⁺``; returns
    ``max(‖Â S − S A‖, ‖B̂ − SB‖) / (‖Â‖‖S‖)`` (0 iff similar, for controllable pairs).
    """
    A_, B_, Ah, Bh = (np.asarray(x, dtype=np.float64) for x in (A, B, A_hat, B_hat))
    n = A_.shape[0]
    K = np.hstack([np.linalg.matrix_power(A_, k) @ B_ for k in range(n)])
    Kh = np.hstack([np.linalg.matrix_power(Ah, k) @ Bh for k in range(n)])
    S = np.linalg.lstsq(K.T, Kh.T, rcond=None)[0].T
    scale = max(float(np.linalg.norm(Ah) * np.linalg.norm(S)), np.finfo(float).tiny)
    return float(max(np.linalg.norm(Ah @ S - S @ A_), np.linalg.norm(Bh - S @ B_) * np.linalg.norm(Ah)) / scale)


def epsilon_Y(A: object, Q: object, P: object, N: int) -> float:
    """ε_Y = ‖Ȳ − Y_N‖_F / ‖Ȳ‖_F with ``Y_N = Σ_{i<N}(Aᵀ)^iQA^i + (Aᵀ)^NPA^N`` and ``AᵀȲA − Ȳ = −Q`` (eq:Y_infty)."""
    A_, Q_, P_ = (np.asarray(x, dtype=np.float64) for x in (A, Q, P))
    Ybar = solve_discrete_lyapunov(A_.T, Q_)
    AN = np.linalg.matrix_power(A_, N)
    Y = Ybar - AN.T @ Ybar @ AN + AN.T @ P_ @ AN
    return relative_error(Ybar, Y)
