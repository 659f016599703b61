"""Proposition 1 (prp:key_rev): the key of the affine transformation eq:gen_aff from the constraints.

The cloud receives ``G̃ = GR`` and ``ẽ = W + Ox₀ − Gr`` (eq:comp_trans) with the paper's
layout ``G = col(I, −I, 𝓖, −𝓖)``. The first ``Nm`` rows of ``G̃`` are ``R`` itself, and

    ẽ_u_max = 1⊗u_max − r,   ẽ_u_min = −1⊗u_min + r.

The paper recovers ``(L⊗I_m)r = −(L⊗I_m)ẽ_u_max`` with ``L = I_N − 11ᵀ/N``. Sharper (both
reported): ``ẽ_u_max + ẽ_u_min = 1⊗(u_max − u_min)`` reveals the box width, and
``r = ½(1⊗(u_max + u_min) − (ẽ_u_max − ẽ_u_min))``, so with a symmetric box (side knowledge
``u_max + u_min = 0``, or any known centre) ``r`` itself is exact.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ._linalg import as_matrix, rel_residual
from .dense import row_slice
from .result import AttackRefused, AttackResult

Array = NDArray[np.float64]

__all__ = ["proposition1_key"]


def proposition1_key(G_tilde: object, e_tilde: object, N: int, m: int, p: int, *,
                     u_center: object | None = None,
                     row_blocks: tuple[tuple[str, int, int], ...] | None = None) -> AttackResult:
    """Recover ``R`` and ``(L⊗I)r`` (and ``r`` when the box centre ``u_center (m,)`` is known).

    ``G_tilde (c, Nm)``, ``e_tilde (c,)``; ``u_center = ½(u_max + u_min)`` is side knowledge
    (``0`` for the symmetric boxes of Section 6). Refuses if the input-bound rows are missing
    or permuted (the blocks must read ``R`` and ``−R``), or if ``R`` is singular.
    """
    Gt = as_matrix(G_tilde, "G_tilde", (None, N * m))
    et = np.asarray(e_tilde, dtype=np.float64).reshape(-1)
    if et.size != Gt.shape[0]:
        raise ValueError("e_tilde must have one entry per row of G_tilde")
    su = row_slice("u_max", N, m, p, row_blocks)
    sl = row_slice("u_min", N, m, p, row_blocks)
    if su.stop - su.start != N * m or sl.stop - sl.start != N * m or Gt.shape[0] < sl.stop:
        raise AttackRefused("input bounds present", "the u_max/u_min rows are missing")
    R = Gt[su]
    pair = rel_residual(-Gt[sl], R)
    if pair > 1e-9:
        raise AttackRefused("constraints unpermuted", f"rows u_min are not -rows u_max (mismatch {pair:.1e}): "
                            "the constraint layout is hidden (permuted?)")
    s = np.linalg.svd(R, compute_uv=False)
    if s[-1] <= 1e-12 * s[0]:
        raise AttackRefused("R invertible", "the recovered R is singular")
    e1, e2 = et[su], et[sl]
    L = np.eye(N) - np.ones((N, N)) / N
    Lr = -np.kron(L, np.eye(m)) @ e1
    width = (e1 + e2).reshape(N, m)
    width_spread = float(np.max(np.ptp(width, axis=0)) / max(np.max(np.abs(width)), np.finfo(float).tiny))
    est: dict = {"R": R, "Lr": Lr, "u_width": width.mean(axis=0)}
    if u_center is not None:
        c = np.asarray(u_center, dtype=np.float64).reshape(-1)
        if c.size != m:
            raise ValueError(f"u_center must have {m} entries")
        est["r"] = 0.5 * (np.tile(2.0 * c, N) - (e1 - e2))
    return AttackResult(
        name="proposition1_key", estimates=est,
        diagnostics={"pair_mismatch": pair, "cond_R": float(s[0] / s[-1]), "width_spread": width_spread,
                     "r_exact": u_center is not None},
        preconditions={"constraints unpermuted": True, "input bounds present": True, "R invertible": True},
    )
