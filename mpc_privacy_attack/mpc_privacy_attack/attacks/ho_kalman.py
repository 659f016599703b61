"""Ho–Kalman realisation from Markov parameters (used by Lemma 1, lem:G_known).

Given ``h(k) = C A^{k−1} B`` (eq:markov) for ``k = 1 … K``, build the block
Hankel matrix ``𝓗₀`` (block (i, j) = h(i+j+1)) and its shift ``𝓗₁``
(block (i, j) = h(i+j+2)) with ``r`` block rows and ``c`` block columns,
``r + c ≤ K``; factor ``𝓗₀ = U Σ Vᵀ``, truncate to the order ``n`` and set

    𝒪 = U_n Σ_n^{1/2},  𝒞 = Σ_n^{1/2} V_nᵀ,
    A = Σ_n^{−1/2} U_nᵀ 𝓗₁ V_n Σ_n^{−1/2},  B = 𝒞[:, :m],  C = 𝒪[:p, :].

The result is a realisation ``(T⁻¹AT, T⁻¹B, CT)`` of the true system for an
unknown nonsingular ``T``. With ``K ≥ 2n+1`` (the horizon condition of
Lemma 1) the split ``c = ⌊K/2⌋``, ``r = K − c`` gives ``r ≥ n+1`` and
``c ≥ n``, enough for a minimal system with generic observability and
controllability indices. The order is chosen from the largest gap of the
Hankel singular values (not a default pseudo-inverse cut-off) unless given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .result import AttackRefused, gap_rank

Array = NDArray[np.float64]

__all__ = ["HoKalmanResult", "block_hankel", "ho_kalman"]


@dataclass(frozen=True)
class HoKalmanResult:
    """A realisation ``(A, B, C)`` (up to similarity) of order ``n``.

    ``singular_values``: Hankel singular values of 𝓗₀ (descending);
    ``gap``: ``s_n / s_{n+1}`` (``inf`` when ``s_{n+1} = 0``);
    ``rows``/``cols``: block rows/columns used; ``order_identifiable``: whether
    ``n`` is strictly below ``min(r·p, c·m)``, i.e. the Hankel matrix could
    have shown a larger order (if not, ``n`` is only a lower bound);
    ``shift_residual``: relative ‖𝒪 A 𝒞 − 𝓗₁‖ / ‖𝓗₁‖ (0 for exact data).
    """

    A: Array
    B: Array
    C: Array
    n: int
    singular_values: Array
    gap: float
    rows: int
    cols: int
    order_identifiable: bool
    shift_residual: float

    def __repr__(self) -> str:
        return (f"HoKalmanResult(n={self.n}, gap={self.gap:.3g}, rows={self.rows}, cols={self.cols}, "
                f"order_identifiable={self.order_identifiable})")


def block_hankel(markov: Array, rows: int, cols: int, shift: int = 0) -> Array:
    """Block Hankel matrix with block (i, j) = ``markov[i + j + shift]``, shape ``(rows·p, cols·m)``."""
    K, p, m = markov.shape
    if rows + cols - 1 + shift > K:
        raise ValueError(f"need {rows + cols - 1 + shift} Markov parameters, have {K}")
    idx = np.arange(rows)[:, None] + np.arange(cols)[None, :] + shift
    return markov[idx].transpose(0, 2, 1, 3).reshape(rows * p, cols * m)


def ho_kalman(markov: Array, n: int | None = None, *, rtol: float = 1e-9,
              entry_tol: float | None = None, band: float = 1e3) -> HoKalmanResult:
    """Realise ``(A, B, C)`` from Markov parameters ``markov`` of shape ``(K, p, m)``.

    ``markov[k-1] = h(k) = C A^{k−1} B`` (eq:markov). If ``n`` is ``None`` the order is chosen
    from the singular values of 𝓗₀: with ``entry_tol`` (a bound on the rounding of each entry
    of ``markov``) it is the number of values above the rounding bound
    ``entry_tol·√(rows·p·cols·m) ≥ ‖Δ𝓗₀‖_F ≥ ‖Δ𝓗₀‖₂`` (Weyl), and the next value must be at the
    rounding level (``gap_rank`` with ``noise``, margin ``band``), else
    ``AttackRefused("order_identifiable")``; without it, the largest gap among values above
    ``rtol·s₁``. Raises :class:`AttackRefused` if there are too few Markov parameters
    (``K < 2n+1`` for the given ``n``, or ``K < 3``), the data are zero, or the order exceeds
    what the Hankel matrix can show.
    """
    h = np.asarray(markov, dtype=np.float64)
    if h.ndim != 3:
        raise ValueError(f"markov must have shape (K, p, m), got {h.shape}")
    K, p, m = h.shape
    if not np.all(np.isfinite(h)):
        raise ValueError("markov contains non-finite entries")
    if n is not None and n < 1:
        raise ValueError(f"order n must be >= 1, got {n}")
    if n is not None and K < 2 * n + 1:
        raise AttackRefused("N >= 2n+1", f"{K} Markov parameters, order {n} needs {2 * n + 1} (Lemma 1)")
    if K < 3:
        raise AttackRefused("N >= 2n+1", f"{K} Markov parameters are too few for any order (need >= 3)")
    cols = K // 2
    rows = K - cols
    H0 = block_hankel(h, rows, cols, 0)
    H1 = block_hankel(h, rows, cols, 1)
    U, s, Vt = np.linalg.svd(H0, full_matrices=False)
    if s[0] == 0.0:
        raise AttackRefused("nonzero Markov parameters", "all Markov parameters are zero")
    if n is None:
        noise = None if entry_tol is None else float(entry_tol) * float(np.sqrt(H0.size))
        order, gap = gap_rank(s, rtol=rtol, noise=noise, band=band)
    else:
        if n > s.size:
            raise AttackRefused("N >= 2n+1", f"Hankel matrix has only {s.size} singular values, order {n}")
        order = n
        nxt = s[n] if n < s.size else 0.0
        gap = float(s[n - 1] / nxt) if nxt > 0 else float("inf")
        if s[n - 1] <= rtol * s[0]:
            raise AttackRefused("rank(Hankel) >= n", f"singular value {n} is numerically zero")
    sq = np.sqrt(s[:order])
    Ob = U[:, :order] * sq
    Cb = sq[:, None] * Vt[:order]
    A = (U[:, :order].T @ H1 @ Vt[:order].T) / np.outer(sq, sq)
    B = Cb[:, :m]
    C = Ob[:p, :]
    resid = float(np.linalg.norm(Ob @ A @ Cb - H1) / max(np.linalg.norm(H1), np.finfo(float).tiny))
    return HoKalmanResult(
        A=A, B=B, C=C, n=order, singular_values=s, gap=gap, rows=rows, cols=cols,
        order_identifiable=order < min(rows * p, cols * m), shift_residual=resid,
    )
