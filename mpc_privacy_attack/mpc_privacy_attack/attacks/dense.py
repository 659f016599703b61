"""Attacks on the dense form eq:LQ_merged (Section 4): Lemma 1, Theorems 2–5.

Conventions (the project's, see ``mpc_privacy_cloud.mpc.dense``): ``H = 2(𝓡 + 𝒮ᵀ𝒬𝒮)`` and
``F = 2𝒯ᵀ𝒬𝒮`` are the *full* matrices (the appendix "Dense MPC matrices" lists the blocks
of ``H/2`` and ``F/2``); ``F`` has shape ``(n, Nm)``; ``q = Fᵀx₀`` is what "x₀ᵀF" means on the
wire; blocks are ``F_{1,j} = F[:, (j−1)m : jm]`` and ``H_{i,j}`` likewise (1-based, as in
the paper). Row layout of ``G``, ``W``, ``O``: ``row_blocks`` as in ``DenseMPC`` (the cloud
knows the structure by Standing Assumption assum:standing); ``None`` means the paper's
layout with every bound finite.

Sharper than the paper (both implemented, ``method="exact"`` is the default for Thms 4–5):
from the appendix blocks::

    H_{i,j}ᵀ = (A^{−j}B)ᵀ F_{1,i}  (i > j)    and     H_{j,j} = 2R + (A^{−j}B)ᵀ F_{1,j}

hold *exactly at every finite N* (no stability, no N → ∞). Solving them for ``K_j = A^{−j}B``
gives ``A⁻¹`` from ``A⁻¹[K_1 … K_{k−1}] = [K_2 … K_k]``, ``B = A K_1`` and ``R`` exactly;
with only ``x₀ᵀF`` (Thm 5) the same holds in the coordinates of the row space of ``F``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.mpc.dense import markov_blocks

from ._linalg import as_matrix, full_rank_solve, rel_residual, sym
from .cost_set import cost_uncertainty_set
from .ho_kalman import ho_kalman
from .result import AttackRefused, AttackResult, gap_rank

Array = NDArray[np.float64]

__all__ = [
    "F_block",
    "H_block",
    "Theorem3Stream",
    "Theorem5Stream",
    "lemma1_markov",
    "markov_from_G",
    "row_slice",
    "theorem2_full",
    "theorem3_instances",
    "theorem4_HF",
    "theorem5_instances",
]


# ----------------------------------------------------------------------------- structure helpers
def row_slice(name: str, N: int, m: int, p: int,
              row_blocks: tuple[tuple[str, int, int], ...] | None = None) -> slice:
    """Rows of the bound group ``name`` ("u_max", "u_min", "y_max", "y_min") in ``G``/``W``/``O``."""
    if row_blocks is None:
        sizes = {"u_max": N * m, "u_min": N * m, "y_max": N * p, "y_min": N * p}
        start = 0
        for key in ("u_max", "u_min", "y_max", "y_min"):
            if key == name:
                return slice(start, start + sizes[key])
            start += sizes[key]
        raise ValueError(f"unknown row group {name!r}")
    for key, a, b in row_blocks:
        if key == name:
            return slice(a, b)
    raise ValueError(f"unknown row group {name!r}")


def F_block(F: Array, j: int, m: int) -> Array:
    """``F_{1,j}`` (1-based), shape ``(n, m)``."""
    return F[:, (j - 1) * m: j * m]


def H_block(H: Array, i: int, j: int, m: int) -> Array:
    """``H_{i,j}`` (1-based), shape ``(m, m)``."""
    return H[(i - 1) * m: i * m, (j - 1) * m: j * m]


def _check_H(H: object, N: int, m: int) -> Array:
    Hm = as_matrix(H, "H", (N * m, N * m))
    return sym(Hm)


def _group_rows(M: Array, name: str, N: int, m: int, p: int, row_blocks, expected: int) -> Array:
    sl = row_slice(name, N, m, p, row_blocks)
    rows = M[sl]
    if rows.shape[0] != expected:
        raise AttackRefused(f"{name} constraints present",
                            f"row group {name} has {rows.shape[0]} rows, the attack needs all {expected}")
    return rows


# ----------------------------------------------------------------------------- Lemma 1
def markov_from_G(G: object, N: int, m: int, p: int,
                  row_blocks: tuple[tuple[str, int, int], ...] | None = None) -> tuple[Array, float]:
    """Markov parameters ``h(1 … N)`` (eq:markov), shape ``(N, p, m)``, from the 𝓖 block of ``G``.

    Returns ``(markov, toeplitz_residual)``: the relative mismatch between 𝓖 and the block
    Toeplitz matrix its first block column generates (0 for a genuine dense-MPC ``G``).
    """
    Gm = as_matrix(G, "G")
    if Gm.shape[1] != N * m:
        raise ValueError(f"G must have {N * m} columns, got {Gm.shape[1]}")
    Gcal = _group_rows(Gm, "y_max", N, m, p, row_blocks, N * p)
    h = Gcal[:, :m].reshape(N, p, m)
    i = np.arange(N)[:, None]
    j = np.arange(N)[None, :]
    idx = i - j
    rebuilt = np.where((idx >= 0)[:, :, None, None], h[np.clip(idx, 0, None)], 0.0)
    rebuilt = rebuilt.transpose(0, 2, 1, 3).reshape(N * p, N * m)
    return h, rel_residual(rebuilt, Gcal)


def lemma1_markov(G: object, N: int, m: int, p: int, *, n: int | None = None,
                  row_blocks: tuple[tuple[str, int, int], ...] | None = None, rtol: float = 1e-9) -> AttackResult:
    """Lemma 1 (lem:G_known): ``(A_t, B_t, C_t) = (T⁻¹AT, T⁻¹B, CT)`` from ``G`` by Ho–Kalman.

    The order is the largest gap of the Hankel singular values (reported) unless ``n``
    is given. Refuses ("N >= 2n+1") when the Hankel matrix cannot certify the order
    (chosen order equals its smaller dimension), or when ``n`` is given and ``N < 2n+1``.
    Sharper than the paper: with ``p, m > 1`` fewer than ``2n+1`` steps may certify the
    order; the flag ``preconditions["N >= 2n+1"]`` reports the paper's condition.
    """
    h, toe = markov_from_G(G, N, m, p, row_blocks)
    hk = ho_kalman(h, n, rtol=rtol)
    if not hk.order_identifiable:
        raise AttackRefused("N >= 2n+1", f"horizon N = {N} too short: the Hankel matrix is full rank "
                            f"({hk.n}), so the order cannot be certified")
    return AttackResult(
        name="lemma1_markov",
        estimates={"A_t": hk.A, "B_t": hk.B, "C_t": hk.C, "n": hk.n, "markov": h,
                   "eigenvalues": np.linalg.eigvals(hk.A)},
        diagnostics={"hankel_singular_values": hk.singular_values, "gap": hk.gap,
                     "hankel_rows": hk.rows, "hankel_cols": hk.cols, "shift_residual": hk.shift_residual,
                     "toeplitz_residual": toe},
        preconditions={"N >= 2n+1": N >= 2 * hk.n + 1, "order certified by Hankel rank": True,
                       "G is block Toeplitz": toe < 1e-9},
    )


# ----------------------------------------------------------------------------- Theorem 2
def _R_from_last_block(A: Array, B: Array, H: Array, F: Array, N: int, m: int) -> tuple[Array, Array]:
    """``PB = ½(Aᵀ)^{−N}F_{1,N}`` (eq:F_known) and ``R = ½H_{N,N} − BᵀPB`` (eq:H_known)."""
    AN = np.linalg.matrix_power(A, N)
    PB = 0.5 * np.linalg.solve(AN.T, F_block(F, N, m))
    R = sym(0.5 * H_block(H, N, N, m) - B.T @ PB)
    return R, PB


def theorem2_full(H: object, F: object, G: object, W: object, O: object, N: int, m: int, p: int, *,
                  row_blocks: tuple[tuple[str, int, int], ...] | None = None,
                  with_cost_set: bool = True, rtol: float = 1e-10) -> AttackResult:
    """Theorem 2 (thrm:GOHF_known): ``A, B, C, R`` exactly from ``H, F, G, W, O``.

    ``n = F.shape[0]``. ``𝒪 = col(CA … CA^N)`` is the ``−y_max`` block of ``O``;
    eq:su_known_1 gives ``A`` from ``𝒪⁻A = 𝒪⁺`` (needs ``𝒪⁻`` = first N−1 blocks of full
    column rank: "N > n"), ``C = (CA)A⁻¹``, ``B`` from the first block column of 𝓖
    (``col(C, 𝒪⁻)B``), ``R`` from eq:F_known / eq:H_known. The bounds ``u_max … y_min``
    in ``W`` are reported too. With ``with_cost_set`` the set 𝒥 (eq:J_theorem) is analysed
    by :func:`cost_set.cost_uncertainty_set`.
    """
    Fm = as_matrix(F, "F")
    n = Fm.shape[0]
    if Fm.shape[1] != N * m:
        raise ValueError(f"F must have shape ({n}, {N * m})")
    Hm = _check_H(H, N, m)
    Om = as_matrix(O, "O", (None, n))
    Gm = as_matrix(G, "G", (Om.shape[0], N * m))
    Wv = np.asarray(W, dtype=np.float64).reshape(-1)
    if Wv.size != Om.shape[0]:
        raise ValueError("W must have one entry per row of G")
    Ocal = -_group_rows(Om, "y_max", N, m, p, row_blocks, N * p)
    if N < 2:
        raise AttackRefused("N > n", f"horizon N = {N} gives no shifted observability matrix")
    O_minus, O_plus = Ocal[:-p], Ocal[p:]
    A, cond_O, resA = full_rank_solve(O_minus, O_plus, condition="N > n", rtol=rtol,
                                      what="col(CA ... CA^(N-1)) (horizon too short, (A, C) unobservable, "
                                           "or A singular)")
    sA = np.linalg.svd(A, compute_uv=False)
    if sA[-1] <= rtol * sA[0]:
        raise AttackRefused("A nonsingular", "the recovered A is singular (Assumption Assum: A_inv)")
    C = np.linalg.solve(A.T, Ocal[:p].T).T
    Gcal = _group_rows(Gm, "y_max", N, m, p, row_blocks, N * p)
    O0 = np.vstack([C, O_minus])
    B, _, resB = full_rank_solve(O0, Gcal[:, :m], condition="N > n", rtol=rtol,
                                 what="col(C, CA, …, CA^{N-1})")
    R, PB = _R_from_last_block(A, B, Hm, Fm, N, m)
    bounds = {}
    for key, size, sign in (("u_max", m, 1), ("u_min", m, -1), ("y_max", p, 1), ("y_min", p, -1)):
        sl = row_slice(key, N, m, p, row_blocks)
        if sl.stop - sl.start >= size:
            bounds[key] = sign * Wv[sl][:size]
    res = AttackResult(
        name="theorem2_full",
        estimates={"A": A, "B": B, "C": C, "R": R, "PB": PB, "bounds": bounds, "n": n,
                   "eigenvalues": np.linalg.eigvals(A)},
        diagnostics={"cond_ratio_O_minus": cond_O, "residual_A": resA, "residual_B": resB,
                     "R_min_eig": float(np.linalg.eigvalsh(R)[0])},
        preconditions={"N > n": True, "A nonsingular": True, "R > 0": bool(np.linalg.eigvalsh(R)[0] > 0)},
    )
    if with_cost_set:
        cs = cost_uncertainty_set(A, B, R, Hm, Fm, N)
        res.estimates.update({"Q_hat": cs.estimates["Q_hat"], "P_hat": cs.estimates["P_hat"]})
        res.diagnostics["cost_set"] = cs.diagnostics
        res.preconditions["J singleton"] = cs.preconditions["J singleton"]
    return res


# ----------------------------------------------------------------------------- Theorem 3
class Theorem3Stream:
    """Incremental Theorem 3 (thrm:GWOx0HFx0): ``H, G`` once, then ``(x₀ᵀF, W + Ox₀)`` per instance.

    Lemma 1 runs once on ``G``; each instance costs ``O(n·(Nm + Np))``: the ``y_min`` rows
    ``e_i = −1⊗y_min + 𝒪x₀|ᵢ`` give ``z_i = 𝒪_t⁺e_i = T⁻¹x₀|ᵢ + const`` and a Welford
    update keeps the centred cross-covariances of ``(z_i, q_i)`` (the multiplication by
    ``L = I − 11ᵀ/I`` of eq:L_for_O / eq:L_for_F). ``estimate()`` returns
    ``F_t = TᵀF = 2𝒯_tᵀ𝒬_t𝒮_t`` (the paper's eq:TtQtSt is its transpose), ``R`` from
    eq:Fx0_R / eq:Hx0_R, and the set 𝒥_t (eq:J_theorem_up_to_sim).
    """

    def __init__(self, H: object, G: object, N: int, m: int, p: int, *, n: int | None = None,
                 row_blocks: tuple[tuple[str, int, int], ...] | None = None, rtol: float = 1e-9) -> None:
        self.N, self.m, self.p, self.row_blocks, self.rtol = N, m, p, row_blocks, rtol
        self.H = _check_H(H, N, m)
        self.lemma1 = lemma1_markov(G, N, m, p, n=n, row_blocks=row_blocks, rtol=rtol)
        A_t, C_t = self.lemma1.estimates["A_t"], self.lemma1.estimates["C_t"]
        self.n = int(self.lemma1.estimates["n"])
        powers = np.stack([np.linalg.matrix_power(A_t, k) for k in range(1, N + 1)])
        O_t = np.einsum("pi,kij->kpj", C_t, powers).reshape(N * p, self.n)
        self._O_pinv, *_ = np.linalg.lstsq(O_t, np.eye(N * p), rcond=None)
        self._ymin = row_slice("y_min", N, m, p, row_blocks)
        if self._ymin.stop - self._ymin.start != N * p:
            raise AttackRefused("y_min constraints present", "the attack reads 𝒪x₀ from the y_min rows")
        dim = self.n + N * m
        self.count = 0
        self._mean = np.zeros(dim)
        self._M2 = np.zeros((self.n, dim))

    def update(self, q: object, rhs: object) -> None:
        """Add one instance: ``q = Fᵀx₀`` (shape ``(Nm,)``) and ``rhs = W + Ox₀`` (shape ``(c,)``)."""
        qv = np.asarray(q, dtype=np.float64).reshape(-1)
        rv = np.asarray(rhs, dtype=np.float64).reshape(-1)
        if qv.size != self.N * self.m:
            raise ValueError(f"q must have {self.N * self.m} entries")
        if rv.size < self._ymin.stop:
            raise ValueError("rhs is shorter than the constraint layout")
        z = self._O_pinv @ rv[self._ymin]
        w = np.concatenate([z, qv])
        self.count += 1
        delta = w - self._mean
        self._mean += delta / self.count
        self._M2 += np.outer(z - self._mean[: self.n], delta)

    def estimate(self, *, with_cost_set: bool = True) -> AttackResult:
        """Current estimates (refuses until the instances span ``n`` centred directions)."""
        n, N, m = self.n, self.N, self.m
        if self.count < n + 1:
            raise AttackRefused("I >= n+1", f"{self.count} instances, need at least {n + 1}")
        Czz = sym(self._M2[:, :n])
        Czq = self._M2[:, n:]
        s = np.linalg.svd(Czz, compute_uv=False)
        if s[-1] <= self.rtol * max(s[0], np.finfo(float).tiny):
            raise AttackRefused("rank X0 L = n", "the centred initial states do not span n directions "
                                "(rank X0 = n and 1 not in im X0^T fail)")
        F_t = np.asarray(np.linalg.solve(Czz, Czq), dtype=np.float64)  # = Tᵀ F, shape (n, Nm)
        A_t, B_t = self.lemma1.estimates["A_t"], self.lemma1.estimates["B_t"]
        R, PB = _R_from_last_block(A_t, B_t, self.H, F_t, N, m)
        res = AttackResult(
            name="theorem3_instances",
            estimates={"A_t": A_t, "B_t": B_t, "C_t": self.lemma1.estimates["C_t"], "R": R, "F_t": F_t,
                       "P_tB_t": PB, "n": n, "eigenvalues": np.linalg.eigvals(A_t)},
            diagnostics={"instances": self.count, "cond_ratio_X0L": float(s[-1] / s[0]),
                         "lemma1": self.lemma1.diagnostics},
            preconditions={"I >= n+1": True, "rank X0 L = n": True, **self.lemma1.preconditions},
        )
        if with_cost_set:
            cs = cost_uncertainty_set(A_t, B_t, R, self.H, F_t, N)
            res.estimates.update({"Q_t": cs.estimates["Q_hat"], "P_t": cs.estimates["P_hat"]})
            res.diagnostics["cost_set"] = cs.diagnostics
            res.preconditions["J_t singleton"] = cs.preconditions["J singleton"]
        return res


def theorem3_instances(H: object, G: object, q: object, rhs: object, N: int, m: int, p: int, *,
                       n: int | None = None, row_blocks: tuple[tuple[str, int, int], ...] | None = None,
                       with_cost_set: bool = True) -> AttackResult:
    """Theorem 3 (thrm:GWOx0HFx0) on a batch: ``q (I, Nm)`` rows ``Fᵀx₀|ᵢ``, ``rhs (I, c)`` rows ``W + Ox₀|ᵢ``."""
    stream = Theorem3Stream(H, G, N, m, p, n=n, row_blocks=row_blocks)
    Q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    Rh = np.atleast_2d(np.asarray(rhs, dtype=np.float64))
    if Q.shape[0] != Rh.shape[0]:
        raise ValueError("q and rhs must have one row per instance")
    for qi, ri in zip(Q, Rh):
        stream.update(qi, ri)
    return stream.estimate(with_cost_set=with_cost_set)


# ----------------------------------------------------------------------------- Theorems 4 and 5
def _exact_from_rowspace(H: Array, Phi: Array, N: int, m: int, rtol: float,
                         inconsistent: str = "H, F consistent") -> dict:
    """Sharper Theorems 4/5: ``K̂_j = SA^{−j}B`` from ``H_{i,j}ᵀ = K̂_jᵀΦ_{·,i}`` (i > j), with ``Φ = S^{−ᵀ}F``.

    ``Phi (n, Nm)`` spans the row space of ``F`` (``Φ = F`` gives ``S = I``). Returns
    ``A = SAS⁻¹``, ``B = SB``, ``R`` (exact), residuals and the number of ``K`` used.
    """
    n = Phi.shape[0]
    blocks_needed = -(-n // m)  # ceil(n / m): [K_1 … K_k] needs k >= this to have rank n
    Ks, res = [], []
    R2 = None  # 2R, known once K_1 is: H_{1,1} = 2R + K_1ᵀΦ_{·,1}
    for j in range(1, min(N, 2 * n + 1) + 1):
        # Strict relations i = j+1 … N; for j ≥ 2 also the diagonal one H_{j,j} − 2R = K_jᵀΦ_{·,j}.
        first = j if R2 is not None else j + 1
        if first > N:
            break
        lhs = Phi[:, (first - 1) * m:]
        rhs_blocks = [H_block(H, i, j, m).T for i in range(j + 1, N + 1)]
        if R2 is not None:
            rhs_blocks.insert(0, H_block(H, j, j, m) - R2)
        rhs = np.concatenate(rhs_blocks, axis=1)
        try:
            Kt, _, r = full_rank_solve(lhs, rhs, condition="rank [F_{1,j+1} ... F_{1,N}] = n", rtol=rtol,
                                       what=f"[F_(1,{first}) ... F_(1,{N})]", side="right")
        except AttackRefused:
            break
        Ks.append(Kt.T)
        res.append(r)
        if R2 is None:
            R2 = sym(H_block(H, 1, 1, m) - Kt @ Phi[:, :m])
    J = len(Ks)
    if res and max(res) > 1e-6:
        raise AttackRefused(inconsistent, f"the exact H-F relations do not hold (residual {max(res):.1e})")
    if J < blocks_needed + 1:
        raise AttackRefused("N long enough for the exact H-F relations",
                            f"horizon N = {N}: only {J} of the {blocks_needed + 1} matrices A^-j B needed are "
                            "determined (rank [F_(1,j+1) ... F_(1,N)] < n beyond: horizon too short, or "
                            "(A, B^T Ybar) not observable)")
    Kmat = np.concatenate(Ks, axis=1)  # n × J m
    Ainv, ratio, rA = full_rank_solve(Kmat[:, :-m], Kmat[:, m:], condition="(A, B) controllable",
                                      rtol=rtol, what="[A^-1 B ... A^-(J-1) B]", side="right")
    A = np.linalg.inv(Ainv)
    B = A @ Ks[0]
    R = sym(0.5 * (H_block(H, 1, 1, m) - Ks[0].T @ Phi[:, :m]))
    return {"A": A, "B": B, "R": R, "K1": Ks[0], "residual_K": float(max(res)), "residual_Ainv": rA,
            "cond_ratio_K": ratio, "J": J}


def _paper_from_rowspace(H: Array, Phi: Array, N: int, m: int, rtol: float) -> dict:
    """Paper's Theorems 4/5 (eq:F_block_N_large, eq:A_eq_N_large, eq:B_eq_N_large): exact only as N → ∞.

    ``Aᵀ𝒞 ≈ 𝒞⁺`` with ``𝒞 = [Φ_{1} … Φ_{n}]``, ``𝒞⁺ = [Φ_{2} … Φ_{n+1}]``; ``Bᵀ𝒞 ≈
    [H_{2,1}ᵀ … H_{n+1,1}ᵀ]``; ``R ≈ ½H_{1,1} − Bᵀ(½A^{−ᵀ}Φ_{1})``. Returns ``A = SAS⁻¹``,
    ``B = SB`` (approximately) with ``Φ = S^{−ᵀ}F``.
    """
    n = Phi.shape[0]
    if N < n + 1:
        raise AttackRefused("N >= n+1", f"horizon N = {N} too short for the blocks F_(1,1..n+1) and H_(2..n+1,1)")
    Cc = Phi[:, : n * m]
    Cp = Phi[:, m: (n + 1) * m]
    # Solve Aᵀ 𝒞 = 𝒞⁺ for Aᵀ (right solve: X 𝒞 = 𝒞⁺).
    AT, ratio, rA = full_rank_solve(Cc, Cp, condition="(A, B^T Ybar) observable", rtol=rtol,
                                    what="[F_(1,1) ... F_(1,n)]", side="right")
    rhsB = np.concatenate([H_block(H, j + 1, 1, m).T for j in range(1, n + 1)], axis=1)
    BT, _, rB = full_rank_solve(Cc, rhsB, condition="(A, B^T Ybar) observable", rtol=rtol,
                                what="[F_(1,1) ... F_(1,n)]", side="right")
    A = AT.T
    B = BT.T
    YB = 0.5 * np.linalg.solve(A.T, Phi[:, :m])
    R = sym(0.5 * H_block(H, 1, 1, m) - B.T @ YB)
    return {"A": A, "B": B, "R": R, "residual_A": rA, "residual_B": rB, "cond_ratio_C": ratio}


def theorem4_HF(H: object, F: object, N: int, m: int, *, method: str = "exact", rtol: float = 1e-10) -> AttackResult:
    """Theorem 4 (thrm:HF_knwon): ``A, B, R`` from ``H`` and ``F`` alone.

    ``method="paper"``: the proof's relations, exact only as N → ∞ for Schur-stable A
    (errors ε_A, ε_B shrink with N; ``R_exact`` is reported beside the paper's ``R``).
    ``method="exact"`` (sharper, see the module docstring): ``A``, ``B``, ``R`` exactly at
    finite N, with no stability needed. Refuses on short horizons or rank-deficient blocks.
    """
    if method not in ("paper", "exact"):
        raise ValueError("method must be 'paper' or 'exact'")
    Fm = as_matrix(F, "F")
    n = Fm.shape[0]
    if Fm.shape[1] != N * m:
        raise ValueError(f"F must have shape ({n}, {N * m})")
    Hm = _check_H(H, N, m)
    core = (_exact_from_rowspace if method == "exact" else _paper_from_rowspace)(Hm, Fm, N, m, rtol)
    A, B, R = core.pop("A"), core.pop("B"), core.pop("R")
    eig = np.linalg.eigvals(A)
    est = {"A": A, "B": B, "R": R, "eigenvalues": eig}
    if method == "paper":
        try:
            est["R_exact"] = _exact_from_rowspace(Hm, Fm, N, m, rtol)["R"]
        except AttackRefused:
            pass
    return AttackResult(
        name=f"theorem4_HF[{method}]", estimates=est,
        diagnostics={**core, "spectral_radius": float(np.max(np.abs(eig)))},
        preconditions={"horizon long enough": True, "rank conditions": True,
                       "A Schur stable (estimate)": bool(np.max(np.abs(eig)) < 1.0)},
    )


class Theorem5Stream:
    """Incremental Theorem 5 (thrm:Hx0F_knwon): ``H`` once, then ``q_i = Fᵀx₀|ᵢ`` per instance.

    The row space of ``Φ = X₀ᵀF`` is that of ``F`` once ``rank X₀ = n``; a basis
    ``Φ_b = T⁻¹F`` (eq:X0_top_T) is kept cheaply: rows are buffered and, when the buffer
    exceeds ``2Nm`` rows, replaced by the triangular factor of their QR decomposition
    (same row space and Gram matrix; amortised ``O((Nm)²)`` per instance). ``n`` is the
    gap-chosen rank (the cloud does not know it). Estimates: ``(A_t, B_t) = (SAS⁻¹, SB)``
    for an unknown invertible ``S = Tᵀ`` (the pair up to similarity), ``R`` and the eigenvalues.
    """

    def __init__(self, H: object, N: int, m: int, *, method: str = "exact", n: int | None = None,
                 rtol: float = 1e-9) -> None:
        if method not in ("paper", "exact"):
            raise ValueError("method must be 'paper' or 'exact'")
        self.H = _check_H(H, N, m)
        self.N, self.m, self.method, self.n_given, self.rtol = N, m, method, n, rtol
        self.count = 0
        self._rows: list[Array] = []
        self._R = np.zeros((0, N * m))

    def update(self, q: object) -> None:
        """Add one instance ``q = Fᵀx₀`` (shape ``(Nm,)``)."""
        qv = np.asarray(q, dtype=np.float64).reshape(-1)
        if qv.size != self.N * self.m:
            raise ValueError(f"q must have {self.N * self.m} entries")
        self._rows.append(qv)
        self.count += 1
        if len(self._rows) + self._R.shape[0] > 2 * self.N * self.m:
            self._compress()

    def _compress(self) -> None:
        if self._rows:
            stacked = np.vstack([self._R, *self._rows])
            self._R = np.asarray(np.linalg.qr(stacked, mode="r"), dtype=np.float64)
            self._rows = []

    def estimate(self) -> AttackResult:
        """Current estimates; refuses until the instances reveal the row space of ``F``."""
        self._compress()
        if self.count < 2:
            raise AttackRefused("I > n", f"{self.count} instances are too few")
        _, s, Vt = np.linalg.svd(self._R, full_matrices=False)
        if self.n_given is None:
            n, gap = gap_rank(s, rtol=self.rtol)
        else:
            n = self.n_given
            if n > s.size or s[n - 1] <= self.rtol * s[0]:
                raise AttackRefused("rank X0 = n", f"the instances q_i have rank < {n}")
            gap = float(s[n - 1] / s[n]) if n < s.size and s[n] > 0 else float("inf")
        if n >= self.count:
            raise AttackRefused("I > n", f"{self.count} instances show rank {n}: more instances are needed "
                                "to certify rank X0 = n")
        Phi = Vt[:n]
        if self.method == "exact":
            core = _exact_from_rowspace(self.H, Phi, self.N, self.m, self.rtol, inconsistent="rank X0 = n")
        else:
            core = _paper_from_rowspace(self.H, Phi, self.N, self.m, self.rtol)
        A, B, R = core.pop("A"), core.pop("B"), core.pop("R")
        return AttackResult(
            name=f"theorem5_instances[{self.method}]",
            estimates={"A_t": A, "B_t": B, "R": R, "n": n, "eigenvalues": np.linalg.eigvals(A)},
            diagnostics={**core, "instances": self.count, "singular_values": s, "gap": gap},
            preconditions={"I > n": True, "rank X0 = n": True},
        )


def theorem5_instances(H: object, q: object, N: int, m: int, *, method: str = "exact",
                       n: int | None = None) -> AttackResult:
    """Theorem 5 (thrm:Hx0F_knwon) on a batch: ``q (I, Nm)`` rows ``Fᵀx₀|ᵢ``."""
    stream = Theorem5Stream(H, N, m, method=method, n=n)
    for qi in np.atleast_2d(np.asarray(q, dtype=np.float64)):
        stream.update(qi)
    return stream.estimate()


def markov_of(A: Array, B: Array, C: Array, count: int) -> Array:
    """Markov parameters of an estimate (re-export of ``dense_mpc.markov_blocks``)."""
    return markov_blocks(A, B, C, count)
