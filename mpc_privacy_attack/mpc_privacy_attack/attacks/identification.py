"""Steps 2, 4 and 5 of the exact-spectrum attack: identification of one row split, verified a posteriori.

Given which ``±`` pairs are inputs, :func:`identify` forms ``R̂`` and ``M = Ỹ R̂⁻¹``, aligns
``M`` (:mod:`.toeplitz`), realises the Markov parameters by Ho–Kalman (Lemma 1, lem:G_known;
:func:`realise`) and checks that the realisation reproduces every entry of ``M``
(:func:`verify_realisation`). :func:`choose_split` picks the one exact, least-order answer among
several candidate splits; :func:`relabel` and :func:`resolve_sign` finish an answer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from .exact_common import EPS, SAFETY
from .ho_kalman import HoKalmanResult, ho_kalman
from .result import AttackRefused
from .toeplitz import Hypothesis, Labels, align_block_toeplitz, label_all, time_blocks, time_order

Array = NDArray[np.float64]


def realise(markov: Array, n: int | None, split: float, entry_tol: float) -> tuple[HoKalmanResult, str]:
    """Ho–Kalman (Lemma 1, lem:G_known) on ``markov`` (K, p, m); returns it and the condition used.

    The order is the minimal one the data show (:func:`~.ho_kalman.ho_kalman` with ``entry_tol``,
    the per-entry rounding bound of ``markov``: singular values above the rounding bound are
    signal, the next one must be at the rounding level, else "order_identifiable"), whether or
    not ``n`` is given:

    * ``n`` unknown: the order must be identifiable (strictly below the Hankel size, else
      "N >= 2n+1": the Hankel matrix is full rank);
    * ``n`` given and the data show fewer modes (a non-minimal plant): the minimal order is used
      and reported ("minimal_order_detected"); more modes than ``n``: "order_consistent";
      exactly ``n``: Lemma 1 ("N >= 2n+1") when ``K ≥ 2n+1``, otherwise a MIMO Hankel matrix of
      rank ``n`` below that horizon (block rows·p ≥ n, block columns·m ≥ n) is accepted
      ("hankel_rank == n") when the shift equation holds (relative residual ≤ ``split``);
    * ``n`` given and the order ambiguous (a value between the rounding level and its bound): the
      given ``n`` is used only if every value after the n-th is at the rounding level.

    Vanishing leading Markov parameters (``h(1) = … = h(d−1) = 0``) are data like any other: the
    Hankel matrix ``𝒪𝒞`` still has rank ``n`` for a minimal system once it has ``n`` block rows
    and columns, so Lemma 1's horizon is unchanged.
    """
    K, p, m = markov.shape
    try:
        hk = ho_kalman(markov, None, entry_tol=entry_tol, band=SAFETY)
    except AttackRefused as exc:
        if n is None or exc.condition != "order_identifiable" or K < 2 * n + 1:
            raise
        hk = ho_kalman(markov, n)
        rows, cols = hk.rows, hk.cols
        noise = entry_tol * float(np.sqrt(rows * p * cols * m))
        after = hk.singular_values[n] if hk.singular_values.size > n else 0.0
        if after > noise / SAFETY:
            raise
        return hk, "N >= 2n+1"
    if n is None:
        if not hk.order_identifiable:
            raise AttackRefused("N >= 2n+1", "the Hankel matrix is full rank: the order is not identifiable")
        return hk, "hankel_order_identifiable"
    if hk.n > n:
        raise AttackRefused("order_consistent", f"the Hankel matrix shows order {hk.n}, more than the given n = {n}")
    if hk.n < n:
        if not hk.order_identifiable:  # a full-rank Hankel matrix shows only a lower bound on the order
            raise AttackRefused("N >= 2n+1", f"horizon {K} < 2n+1 = {2 * n + 1}: the Hankel matrix is full "
                                f"rank at order {hk.n} and cannot show order {n}")
        return hk, "minimal_order_detected"
    if K >= 2 * n + 1:
        return hk, "N >= 2n+1"
    if hk.shift_residual > split:
        raise AttackRefused(
            "N >= 2n+1",
            f"horizon {K} < 2n+1 = {2 * n + 1} and the Hankel matrix does not show order {n}")
    return hk, "hankel_rank == n"


@dataclass(frozen=True)
class Identification:
    """Steps 2–4 for one input/output split: everything but the sign resolution and relabelling.

    Per row of M (kept output pair): ``row_time`` (true output time ``t``), ``row_label``,
    ``row_sign``; per column (input pair): ``col_time``, ``col_label``, ``col_sign``, so that
    ``row_sign[r]·col_sign[c]·M[r, c] = h_{row_label}(t − j)[col_label]`` (the aligned 𝓖).
    ``relative_degree`` (p,): ``d_i`` per output label (1 when ``h(1)`` has no zero row);
    ``verification_residual``: :func:`verify_realisation` of the realisation against M.
    """

    in_pairs: NDArray[np.intp]
    out_pairs: NDArray[np.intp]
    R_hat: Array
    row_time: NDArray[np.intp]
    col_time: NDArray[np.intp]
    row_label: NDArray[np.intp]
    row_sign: Array
    col_label: NDArray[np.intp]
    col_sign: Array
    relative_degree: NDArray[np.intp]
    hyp: Hypothesis
    markov: Array
    hk: HoKalmanResult
    eig: NDArray[np.complex128]
    split: float
    verification_residual: float
    pre: dict[str, bool]
    diag: dict[str, object]

    @property
    def hankel_tail(self) -> float:
        """``s_{n+1}/s_1`` of the Hankel matrix at the chosen order (0 if it has only n values)."""
        s = self.hk.singular_values
        return float(s[self.hk.n] / s[0]) if s.size > self.hk.n and s[0] > 0 else 0.0

    @property
    def residual(self) -> float:
        """How far the Markov data are from an exact realisation at the chosen order (relative)."""
        return max(self.hankel_tail, self.hk.shift_residual)


def verify_realisation(M: Array, lab: Labels, hk: HoKalmanResult, N: int) -> float:
    """A-posteriori check: how well the realisation reproduces everything M shows.

    The recovered ``(A, B, C)`` gives ``ĥ(k) = C A^{k−1} B`` and the block-Toeplitz 𝓖̂
    (eq:constraint_all_block_matrices); with the recovered labels, every entry of M must equal
    ``row_sign·col_sign·M[r, c] = 𝓖̂[(t_r, i_r), (j_c, l_c)]`` and the dropped zero rows must be
    zero in 𝓖̂ (``ĥ_i(k) = 0`` for ``k < d_i``). Returns the largest misfit relative to ``‖M‖₂``.
    """
    p, m = hk.C.shape[0], hk.B.shape[1]
    h = np.empty((N, p, m))
    X = hk.B
    for k in range(N):
        h[k] = hk.C @ X
        X = hk.A @ X
    t = np.arange(1, N + 1)[:, None]
    j = np.arange(N)[None, :]
    lag = t - j
    Gh = np.where((lag >= 1)[:, :, None, None], h[np.clip(lag - 1, 0, None)], 0.0)  # (N, N, p, m)
    rows = (lab.row_time - 1, lab.row_label)
    cols = (lab.col_time, lab.col_label)
    fit = Gh[rows[0][:, None], cols[0][None, :], rows[1][:, None], cols[1][None, :]]
    aligned = lab.row_sign[:, None] * lab.col_sign[None, :] * M
    scale = max(float(np.linalg.norm(M, 2)), np.finfo(float).tiny)
    misfit = float(np.abs(aligned - fit).max()) if M.size else 0.0
    zero_part = np.arange(1, N + 1)[:, None] < lab.relative_degree[None, :]  # (t, i) rows dropped as zero
    null = float(np.abs(h[zero_part]).max()) if zero_part.any() else 0.0
    return max(misfit, null) / scale


def identify(G0: Array, pairs: NDArray[np.intp], is_input: NDArray[np.bool_], N: int, m: int, p: int,
              n: int | None, dropped: int = 0) -> Identification:
    """Steps 2–4 of the module docstring on G̃ alone, given which ``±`` pairs are inputs.

    ``dropped``: zero output row pairs removed before (:func:`null_rows`); the kept output
    pairs are then ``Np − dropped``, and time order, alignment and Markov parameters follow the
    relative degree of each channel (:func:`_time_order_dropped`, :func:`label_all`). Every
    answer is verified against M (:func:`verify_realisation`). Raises ``AttackRefused`` naming the failed
    condition ("key_invertible", "time_order", "block_lower_triangular",
    "block_toeplitz_alignment", "alignment_unique", "relative_degree_identifiable",
    "N >= 2n+1", "data_reproduced").
    """
    in_pairs, out_pairs = pairs[is_input], pairs[~is_input]
    pre: dict[str, bool] = {}
    # Step 2: R̂ = DΠR from one row of each input pair; M = 𝓖 up to signed permutations.
    R_hat = G0[in_pairs[:, 0]]
    Y_tilde = G0[out_pairs[:, 0]]
    cond = float(np.linalg.cond(R_hat))
    if not np.isfinite(cond) or cond * EPS * SAFETY >= 1.0:
        raise AttackRefused("key_invertible", "the input rows of G̃ are numerically singular")
    pre["key_invertible"] = True
    M: Array = np.asarray(np.linalg.solve(R_hat.T, Y_tilde.T).T, dtype=np.float64)  # Ỹ R̂⁻¹
    normM = float(np.linalg.norm(M, 2))
    tiny = np.finfo(float).tiny
    # Forward error of the solve: ‖δM‖ ≲ κ(R̂)·eps·‖M‖ (per entry at most that), times safety.
    tol_M = SAFETY * cond * EPS * max(normM, tiny)
    diag: dict[str, object] = {"key_condition": cond, "entry_tolerance_rel": tol_M / max(normM, tiny)}

    # Step 3: time order from the zero pattern, then the block-Toeplitz alignment.
    support = np.abs(M) > tol_M
    eff_time, col_time = time_order(support, N, m, p, dropped=dropped)
    pre["time_order"] = True
    steps = int(col_time.max()) + 1
    per_time = np.bincount(eff_time, minlength=steps + 1)[1:]
    N2 = int(np.argmin(per_time == p)) if np.any(per_time != p) else steps  # all p channels present
    if N2 == 0:
        raise AttackRefused("relative_degree_identifiable",
                            "an output channel has no non-zero constraint row (relative degree > N)")
    if N2 < steps and N2 < 2:
        raise AttackRefused("relative_degree_identifiable",
                            f"the channels' relative degrees differ by N − 1 or more (N = {N}): one common "
                            "time step is too few to label the remaining rows")
    upper = (col_time[None, :] >= eff_time[:, None]) | (col_time[None, :] < 0)  # structural zeros
    zero_resid = float(np.abs(M[upper]).max()) if upper.any() else 0.0
    if zero_resid > tol_M:
        raise AttackRefused("block_lower_triangular", "entries above the block diagonal are not zero")
    main_rows = np.flatnonzero(eff_time <= N2)
    main_cols = np.flatnonzero((col_time >= 0) & (col_time < N2))
    Mb = time_blocks(M[np.ix_(main_rows, main_cols)], eff_time[main_rows], col_time[main_cols], N2)
    beam = align_block_toeplitz(Mb, tol_M)
    pre["block_toeplitz_alignment"] = True
    diag["alignment_hypotheses"] = len(beam)
    diag["alignment_residual_rel"] = min(h.residual for h in beam) / max(normM, tiny)
    diag["structural_zero_residual_rel"] = zero_resid / max(normM, tiny)

    # Step 4: Ho–Kalman per surviving hypothesis; all must give the same spectrum up to sign.
    # Exact-data quantities (shift residual, spectral differences) sit at the rounding level
    # tol_rel ≈ κ·eps; structural ones are O(1). Their geometric middle √tol_rel separates them.
    tol_rel = tol_M / max(normM, tiny)
    split = float(np.sqrt(tol_rel))
    realisations = []
    failures: list[AttackRefused] = []
    for hyp in beam[:8]:
        try:
            lab = label_all(M, Mb, hyp, eff_time, col_time, main_rows, main_cols, N, N2, steps, dropped, tol_M)
        except AttackRefused as exc:
            failures.append(exc)
            continue
        hk, condition = realise(lab.markov, n, split, tol_M)
        realisations.append((hyp, lab, hk))
    if not realisations:
        raise failures[0]
    hyp, lab, hk = realisations[0]
    pre[condition] = True
    diag["order_detected"] = hk.n  # the minimal order the data show (reported even with n given)
    if n is not None:
        diag["order_given"] = n
    eig: NDArray[np.complex128] = np.asarray(np.linalg.eigvals(hk.A), dtype=np.complex128)
    for _, _, other in realisations[1:]:
        e2: NDArray[np.complex128] = np.asarray(np.linalg.eigvals(other.A), dtype=np.complex128)
        if e2.size != eig.size or min(_spectra_distance(eig, e2), _spectra_distance(eig, -e2)) > split:
            raise AttackRefused("alignment_unique", "consistent relabellings give different spectra "
                                "(decoupled channels: a sign per channel is not identifiable)")
    pre["alignment_unique"] = True
    # A posteriori (issue 16): the realisation must reproduce every entry of M (and the dropped
    # zero rows) within tol_M, the same per-entry rounding bound that decided the zero pattern
    # and the alignment (SAFETY·κ(R̂)·eps). Measured: true answers sit at ≤ 3e-2·tol_rel
    # (≈ κ·eps), a wrong split or a too small order at ≥ 3·tol_rel (e.g. the inverse system read
    # by a wrong width split, whose Hankel matrix has one more singular value above rounding).
    verification = verify_realisation(M, lab, hk, N)
    diag["verification_residual"] = verification
    diag["verification_bound"] = tol_rel
    diag["relative_degree"] = lab.relative_degree.tolist()
    if dropped:
        diag["unlabelled_input_steps"] = int(N - steps)
        diag["ambiguous_input_steps"] = lab.ambiguous_columns
    if not verification <= tol_rel:
        raise AttackRefused("data_reproduced", f"the realisation reproduces G̃ only to {verification:.1e} "
                            f"relative (rounding bound {tol_rel:.1e})")
    pre["data_reproduced"] = True
    return Identification(in_pairs=in_pairs, out_pairs=out_pairs, R_hat=R_hat, row_time=lab.row_time,
                           col_time=lab.col_time, row_label=lab.row_label, row_sign=lab.row_sign,
                           col_label=lab.col_label, col_sign=lab.col_sign,
                           relative_degree=lab.relative_degree, hyp=hyp, markov=lab.markov, hk=hk, eig=eig,
                           split=split, verification_residual=verification, pre=pre, diag=diag)


def relabel(ident: Identification, E: Array, N: int) -> tuple[Array, Array, Array]:
    """Key and bound widths in the recovered labels.

    Column ``c`` of M (= input pair ``c``, row ``c`` of R̂) has time ``col_time[c]``, label
    ``col_label[c]`` and sign ``col_sign[c]`` (from the alignment: ``T_j[label, pos]``); the
    relabelling ``L_c`` maps M's columns to (time, label) so that ``M L_c`` is the aligned 𝓖
    and ``key_R = L_cᵀ R̂`` is R up to ``I_N ⊗ S_u``. Inputs that reach no kept output row
    (times ``> N − d_min`` when the leading Markov parameters vanish) have arbitrary labels.
    Widths: ``ẽ_a + ẽ_b`` of a pair is ``u_max − u_min`` (input) or ``y_max − y_min`` (output).
    Returns ``(key_R (Nm, Nm), u_range (m,), y_range (p,))``.
    """
    m = ident.hyp.T[0].shape[0]
    p = ident.hyp.S[0].shape[0]
    Lc = np.zeros((N * m, N * m))
    Lc[np.arange(N * m), ident.col_time * m + ident.col_label] = ident.col_sign
    u_range, y_range = np.zeros(m), np.zeros(p)
    e_mean = E.mean(axis=1)
    width_in = e_mean[ident.in_pairs[:, 0]] + e_mean[ident.in_pairs[:, 1]]
    width_out = e_mean[ident.out_pairs[:, 0]] + e_mean[ident.out_pairs[:, 1]]
    live = ident.col_time < N - int(ident.relative_degree.min()) + 1
    u_range[ident.col_label[live]] = width_in[live]
    y_range[ident.row_label] = width_out
    return Lc.T @ ident.R_hat, u_range, y_range


#: The global sign is taken from a reference spectrum only when the reference is decisively closer
#: to one sign: matched absolute distance at most this fraction of the distance to the other sign.
#: The two hypotheses λ and −λ are 2|λ| apart, so an honest reference with errors below about |λ|
#: decides; a poor one (e.g. Theorem 6 on a short or weakly excited window) leaves the sign open
#: rather than labelling the wrong sign resolved.
SIGN_MARGIN = 0.5


def _matched_distance(a: NDArray[np.complex128], b: NDArray[np.complex128]) -> float:
    """Sum of |aᵢ − b_σ(i)| over the optimal matching σ (absolute: a reference eigenvalue near 0
    must not dominate, as it would in a relative distance)."""
    r, c = linear_sum_assignment(np.abs(a[:, None] - b[None, :]))
    return float(np.abs(a[r] - b[c]).sum())


def resolve_sign(eig: NDArray[np.complex128], markov: Array, hk: HoKalmanResult, split: float, N: int,
                 sign_reference: ArrayLike | None) -> tuple[NDArray[np.complex128], Array, HoKalmanResult, bool]:
    """Fix the global sign the exact attacks leave open (G̃ determines (A, B, C) up to A ↦ −A),
    from an approximate reference spectrum (e.g. Theorem 6's), when it decides (:data:`SIGN_MARGIN`).

    Returns ``(eig, markov, hk, resolved)``: flipped (h(k) ↦ (−1)^{k−1} h(k), realised again) when
    the reference prefers −λ; ``resolved`` is False when no reference was given, its size differs,
    or it does not decide.
    """
    if sign_reference is None:
        return eig, markov, hk, False
    ref = np.asarray(sign_reference, dtype=np.complex128).reshape(-1)
    if ref.size != eig.size or eig.size == 0:
        return eig, markov, hk, False
    keep, flip = _matched_distance(ref, eig), _matched_distance(ref, -eig)
    if min(keep, flip) > SIGN_MARGIN * max(keep, flip):
        return eig, markov, hk, False
    if flip < keep:
        eig = -eig
        markov = markov * ((-1.0) ** np.arange(N))[:, None, None]
        hk = ho_kalman(markov, hk.n)  # same order, sign-flipped data
    return eig, markov, hk, True


def _spectra_distance(a: NDArray[np.inexact[Any]], b: NDArray[np.inexact[Any]]) -> float:
    """Largest relative distance between two spectra after optimal matching."""
    cost = np.abs(a[:, None] - b[None, :]) / np.maximum(np.abs(a)[:, None], np.finfo(float).tiny)
    r, c = linear_sum_assignment(cost)
    return float(cost[r, c].max())


def choose_split(found: Sequence[Identification], what: str) -> Identification:
    """The answer among identifications of different row splits of the same G̃ (each verified).

    All splits read the same data, so the true one's residual (:attr:`Identification.residual`)
    is rounding; one more than ``SAFETY`` times the best residual is structural and is dropped.
    Among the rest the least order wins: with m = p the swapped split reads ``R (𝓖R)⁻¹ = 𝓖⁻¹``,
    also block lower-triangular Toeplitz, whose Markov data are those of ``z⁻¹(z·G(z))⁻¹``, of
    McMillan degree ``n + rank h(1) > n``. ``what`` names the kind of split in the refusal.
    Raises ``AttackRefused`` ("rows_separable") if ``found`` is empty or the least order is
    not unique.
    """
    if not found:
        raise AttackRefused("rows_separable", f"no {what} input/output split realises its Markov data")
    floor = SAFETY * max(min(f.residual for f in found), EPS)
    kept = [f for f in found if f.residual <= floor]
    order = min(f.hk.n for f in kept)
    best = [f for f in kept if f.hk.n == order]
    if len(best) > 1:
        raise AttackRefused("rows_separable", f"{len(best)} {what} input/output splits fit G̃ equally well")
    return best[0]
