"""Steps 3a–3b of the exact-spectrum attack: time order and block-Toeplitz alignment of ``M = Ỹ R̂⁻¹``.

``M`` is 𝓖 (eq:constraint_all_block_matrices, block lower-triangular Toeplitz in the Markov
parameters ``h(k) = C A^{k−1} B``, eq:markov) up to signed row and column permutations. The zero
pattern orders rows and columns in time (:func:`time_order`), a beam over the signed
permutations of each time step aligns the Toeplitz structure (:func:`align_block_toeplitz`) and
:func:`label_all` extends one alignment to every row and column (also when zero rows of a
vanishing leading Markov parameter were dropped).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .exact_common import MAX_BEAM, MAX_LABELS
from .result import AttackRefused

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Hypothesis:
    """One consistent alignment: row signed permutations S_k, column ones T_j, Markov h(1..k)."""

    S: tuple[Array, ...]
    T: tuple[Array, ...]
    h: tuple[Array, ...]
    residual: float


def signed_permutations(q: int) -> Array:
    """All ``2^q q!`` signed permutation matrices of size ``q``, shape ``(2^q q!, q, q)``."""
    perms = np.array(list(itertools.permutations(range(q))), dtype=np.int64)
    signs = np.array(list(itertools.product((1.0, -1.0), repeat=q)))
    eye = np.eye(q)
    P = eye[perms]  # (q!, q, q): row i is e_{perm[i]}
    out = signs[None, :, :, None] * P[:, None, :, :]
    return out.reshape(-1, q, q)


def time_order(support: NDArray[np.bool_], N: int, m: int,
               p: int, *, dropped: int = 0) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Step 3a: order rows (outputs y_1 … y_N) and columns (inputs u_0 … u_{N−1}) in time.

    ``support`` (shape ``(Np, Nm)``) is the numerical non-zero pattern of 𝓖 up to row and
    column permutations. In 𝓖 (eq:constraint_all_block_matrices) the rows of time ``t``
    touch only columns of times ``< t``; once earlier columns are removed they touch only
    the ``m`` columns of time ``t−1`` (through h(1) = CB), while every later row also touches
    ``h(2)`` entries. Peeling the ``p`` rows of smallest remaining support, whose union is
    the ``m`` columns of the previous time, orders both. Returns ``(row_time, col_time)``
    with row times in ``1 … N`` and column times in ``0 … N−1``. Raises ``AttackRefused``
    ("time_order") when there is no strict support gap or the union is not ``m`` columns,
    i.e. when structural zeros of ``h(1)``/``h(2)`` hide the order.

    With ``dropped > 0`` zero output rows removed (a vanishing leading Markov parameter,
    :func:`null_rows`) see :func:`_time_order_dropped`: row times are then *effective* times.
    """
    if dropped:
        return _time_order_dropped(support, N, m, p)
    n_rows, n_cols = support.shape
    row_time = np.full(n_rows, -1, dtype=np.intp)
    col_time = np.full(n_cols, -1, dtype=np.intp)
    rows_left = np.arange(n_rows)
    cols_left = np.arange(n_cols)
    for t in range(1, N + 1):
        sub = support[np.ix_(rows_left, cols_left)]
        counts = sub.sum(axis=1)
        order = np.argsort(counts, kind="stable")
        if rows_left.size > p and counts[order[p - 1]] >= counts[order[p]]:
            raise AttackRefused(
                "time_order",
                f"no strict support gap at output time {t} (structural zeros in h(1) = CB or h(2))")
        chosen = order[:p]
        union = sub[chosen].any(axis=0)
        if int(union.sum()) != m:
            raise AttackRefused(
                "time_order",
                f"rows of output time {t} reach {int(union.sum())} input columns, expected {m} "
                "(a zero row or column in h(1) = CB)")
        row_time[rows_left[chosen]] = t
        col_time[cols_left[union]] = t - 1
        keep = np.ones(rows_left.size, dtype=bool)
        keep[chosen] = False
        rows_left = rows_left[keep]
        cols_left = cols_left[~union]
    return row_time, col_time


def _time_order_dropped(support: NDArray[np.bool_], N: int, m: int,
                        p: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Step 3a when zero output rows were dropped: effective row times and column times.

    Output channel ``i`` of relative degree ``d_i`` (``h_i(k) = C_i A^{k−1} B = 0`` for
    ``k < d_i``) keeps its rows of times ``t = d_i … N``; row ``(t, i)`` touches the inputs of
    times ``0 … τ−1`` with ``τ = t − d_i + 1`` (its *effective* time), through ``h_i(d_i) ≠ 0``
    at ``u_{τ−1}``. The inputs of times ``> N − d_min`` reach no kept row: their columns are
    zero, ``(d_min − 1)·m`` of them, so ``N' = N − d_min + 1`` effective times remain. Peeling
    as in :func:`time_order`, step ``τ`` takes the largest number ``q_τ ≤ q_{τ−1}`` (channels
    end at different effective times ``N − d_i + 1``) of rows of least remaining support with a
    strict gap after them and whose union is ``m`` columns. Returns ``(row_time, col_time)``:
    effective row times in ``1 … N'``, column times in ``0 … N'−1`` and ``−1`` for the zero
    columns. Raises ``AttackRefused`` ("time_order", or "relative_degree_identifiable" if no
    input reaches a kept row).
    """
    n_rows, n_cols = support.shape
    live = support.any(axis=0)
    dead = n_cols - int(live.sum())
    if dead % m:
        raise AttackRefused("time_order", f"{dead} input columns reach no output row: not whole input steps of {m}")
    steps = N - dead // m
    if steps < 1 or n_rows == 0:
        raise AttackRefused("relative_degree_identifiable", "no input reaches a non-zero output row")
    row_time = np.full(n_rows, -1, dtype=np.intp)
    col_time = np.full(n_cols, -1, dtype=np.intp)
    rows_left = np.arange(n_rows)
    cols_left = np.flatnonzero(live)
    q_prev = p
    for t in range(1, steps + 1):
        if rows_left.size == 0:
            raise AttackRefused("time_order", f"no output row left for effective time {t} of {steps}")
        sub = support[np.ix_(rows_left, cols_left)]
        counts = sub.sum(axis=1)
        order = np.argsort(counts, kind="stable")
        chosen, union = None, None
        for q in range(min(q_prev, rows_left.size), 0, -1):
            if q < rows_left.size and counts[order[q - 1]] >= counts[order[q]]:
                continue
            union_q = sub[order[:q]].any(axis=0)
            if int(union_q.sum()) == m:
                chosen, union, q_prev = order[:q], union_q, q
                break
        if chosen is None or union is None:
            raise AttackRefused("time_order", f"no set of rows of effective time {t} reaches exactly the {m} "
                                "inputs of one step (structural zeros in the first non-zero Markov parameter)")
        row_time[rows_left[chosen]] = t
        col_time[cols_left[union]] = t - 1
        keep = np.ones(rows_left.size, dtype=bool)
        keep[chosen] = False
        rows_left = rows_left[keep]
        cols_left = cols_left[~union]
    if rows_left.size or cols_left.size:
        raise AttackRefused("time_order", f"{rows_left.size} rows and {cols_left.size} columns left after "
                            f"{steps} effective times")
    return row_time, col_time


def time_blocks(M: Array, row_time: NDArray[np.intp], col_time: NDArray[np.intp], N: int) -> Array:
    """Blocks ``Mb[k−1, j] = M[rows of time k, cols of time j]``, shape ``(N, N, p, m)``."""
    rows = np.argsort(row_time, kind="stable")
    cols = np.argsort(col_time, kind="stable")
    Ms = M[np.ix_(rows, cols)]
    p = Ms.shape[0] // N
    m = Ms.shape[1] // N
    return Ms.reshape(N, p, N, m).transpose(0, 2, 1, 3)


def align_block_toeplitz(Mb: Array, tol: float) -> list[Hypothesis]:
    """Step 3b: fix the signed permutations of each time step by the block-Toeplitz structure.

    ``Mb`` (shape ``(N, N, p, m)``) holds ``Mb[k−1, j] = S_k h(k−j) T_j`` for ``k > j``
    (S_k, T_j unknown signed permutations of outputs at time k and inputs at time j).
    Fix ``S_1 = T_0 = I`` (this defines the labels) and, for ``k = 2 … N``, keep every pair
    (S_k, T_{k−1}) with ``S_kᵀ Mb[k−1, j] T_jᵀ = h(k−j)`` for ``j = 1 … k−1`` within ``tol``
    per entry; ``h(k) = S_kᵀ Mb[k−1, 0]``. The global sign symmetry
    ``(S_k, T_j) ↦ ((−1)^{k−1} S_k, (−1)^j T_j)`` is quotiented out at k = 2. Structural
    zeros in h(1) only widen the beam; later blocks prune it. Returns the surviving
    hypotheses; raises ``AttackRefused`` ("block_toeplitz_alignment" if none survives,
    "alignment_unique" if the beam exceeds its cap).
    """
    N = Mb.shape[0]
    beam = alignment_start(Mb[0, 0])
    for k in range(2, N + 1):
        beam = alignment_step(beam, Mb[k - 1, :k], tol)
    return beam


def alignment_start(h1: Array) -> list[Hypothesis]:
    """The beam of :func:`align_block_toeplitz` after output time 1: ``S_1 = T_0 = I`` fix the
    labels, ``h(1)`` is the block ``Mb[0, 0]`` (``h1``, shape ``(p, m)``). Raises
    ``AttackRefused`` ("m, p <= 5") when the signed permutations would be too many to enumerate."""
    p, m = h1.shape
    if max(p, m) > MAX_LABELS:
        raise AttackRefused("m, p <= 5", f"label alignment enumerates signed permutations; m={m}, p={p}")
    return [Hypothesis(S=(np.eye(p),), T=(np.eye(m),), h=(np.array(h1, dtype=np.float64),), residual=0.0)]


def alignment_step(beam: Sequence[Hypothesis], row: Array, tol: float) -> list[Hypothesis]:
    """One output time ``k`` of :func:`align_block_toeplitz`: extend every hypothesis of ``beam``.

    ``row`` (shape ``(k, p, m)``) holds the blocks ``Mb[k−1, j]``, ``j = 0 … k−1``, of output
    time ``k`` (``k − 1`` = the length of the hypotheses so far). Returns the extended beam (the
    global sign quotiented out at ``k = 2``); raises ``AttackRefused``
    ("block_toeplitz_alignment" if none survives, "alignment_unique" beyond the cap).
    """
    k = row.shape[0]
    p, m = row.shape[1:]
    Sp = _signed_permutations_cached(p)
    Tm = _signed_permutations_cached(m)
    new: list[Hypothesis] = []
    for hyp in beam:
        h = hyp.h
        # Constraints on S_k alone: blocks j = 1 … k−2 (T_j known), target h(k−j).
        if k > 2:
            U = np.einsum("jqm,jlm->jql", row[1:k - 1], np.stack(hyp.T[1:k - 1]))  # Mb[k−1, j] T_jᵀ
            target = np.stack(h[k - 2:0:-1])  # h(k−j) for j = 1 … k−2
            cand = np.einsum("sqp,jqm->sjpm", Sp, U)  # Sᵀ U for every S
            errS = np.abs(cand - target[None]).reshape(len(Sp), -1).max(axis=1)
        else:
            errS = np.zeros(len(Sp))
        for si in np.flatnonzero(errS <= tol):
            S = Sp[si]
            V = S.T @ row[k - 1]  # = h(1) T_{k−1}
            errT = np.abs(np.einsum("qm,tlm->tql", V, Tm) - h[0][None]).reshape(len(Tm), -1).max(axis=1)
            for ti in np.flatnonzero(errT <= tol):
                T = Tm[ti]
                new.append(Hypothesis(
                    S=(*hyp.S, S), T=(*hyp.T, T), h=(*h, S.T @ row[0]),
                    residual=max(hyp.residual, float(errS[si]), float(errT[ti]))))
    if k == 2:
        new = _quotient_global_sign(new)
    if not new:
        raise AttackRefused(
            "block_toeplitz_alignment",
            f"no signed relabelling of output time {k} matches the block-Toeplitz structure")
    if len(new) > MAX_BEAM:
        raise AttackRefused(
            "alignment_unique",
            f"more than {MAX_BEAM} consistent relabellings at output time {k} "
            "(decoupled or symmetric model)")
    return new


_SIGNED: dict[int, Array] = {}


def _signed_permutations_cached(q: int) -> Array:
    """:func:`signed_permutations` of size ``q``, computed once per size (read-only)."""
    if q not in _SIGNED:
        out = signed_permutations(q)
        out.setflags(write=False)
        _SIGNED[q] = out
    return _SIGNED[q]


def toeplitz_average(Mb: Array, S: Sequence[Array], T: Sequence[Array]) -> Array:
    """Least-squares Markov parameters given the alignment: ``h(d)`` = mean of its copies.

    Every ``h(d)`` appears in the ``N−d+1`` blocks ``S_kᵀ Mb[k−1, k−d] T_{k−d}ᵀ`` of the
    aligned block-Toeplitz 𝓖 (eq:constraint_all_block_matrices); with independent rounding
    their mean is the least-squares estimate. Returns shape ``(N, p, m)``.
    """
    N = Mb.shape[0]
    St = np.stack(S).transpose(0, 2, 1)  # S_kᵀ, index k−1
    Tt = np.stack(T).transpose(0, 2, 1)  # T_jᵀ, index j
    k = np.arange(N)[:, None]  # k−1
    j = np.arange(N)[None, :]
    aligned = np.einsum("kpq,kjqr,jrm->kjpm", St, Mb, Tt)
    d = k - j  # = (k−1) − j ∈ {0 … N−1} ↔ h(d+1)
    out = np.zeros((N, *Mb.shape[2:]))
    for lag in range(N):
        out[lag] = aligned[d == lag].mean(axis=0)
    return out


def _quotient_global_sign(hyps: list[Hypothesis]) -> list[Hypothesis]:
    """Keep one of each pair (S_2, T_1) ~ (−S_2, −T_1) (the (−1)^{k−1} symmetry of h)."""
    kept: list[Hypothesis] = []
    for hyp in hyps:
        if not any(np.array_equal(hyp.S[1], -o.S[1]) and np.array_equal(hyp.T[1], -o.T[1]) for o in kept):
            kept.append(hyp)
    return kept


@dataclass(frozen=True)
class Labels:
    """Labels of one alignment hypothesis on the whole of M (see :class:`Identification`)."""

    row_time: NDArray[np.intp]
    row_label: NDArray[np.intp]
    row_sign: Array
    col_time: NDArray[np.intp]
    col_label: NDArray[np.intp]
    col_sign: Array
    relative_degree: NDArray[np.intp]
    markov: Array
    ambiguous_columns: int


def label_all(M: Array, Mb: Array, hyp: Hypothesis, eff_time: NDArray[np.intp], col_time: NDArray[np.intp],
               main_rows: NDArray[np.intp], main_cols: NDArray[np.intp], N: int, N2: int, steps: int,
               dropped: int, tol: float) -> Labels:
    """Extend one alignment of the full-rank square part to every row and column of M.

    The alignment (:func:`align_block_toeplitz`) covers the effective times ``τ ≤ N2`` at
    which all ``p`` channels have a row, and yields ``h'_i(l) = h_i(l + d_i − 1)`` (the
    Markov parameters from the first non-zero one on) for ``l ≤ N2``. A channel with a
    smaller relative degree has rows up to effective time ``N − d_i + 1 > N2``: each such
    row of time ``τ`` must match exactly one live label ``i`` and sign ``s`` on the aligned
    blocks ``j = 1 … N2−1`` (``s·M_row,j T_jᵀ = h'_i(τ − j)`` within ``tol`` per entry), and its
    block ``j = 0`` extends ``h'_i`` by ``h'_i(τ)``; the labels of the later input times then
    follow from those rows (the signed permutation matching them best). ``d_i = N − L_i + 1``
    with ``L_i`` the number of rows of label ``i``, and ``Σ (d_i − 1)`` must equal the number
    of dropped zero rows. Raises ``AttackRefused`` ("alignment_unique",
    "block_toeplitz_alignment", "relative_degree_identifiable").
    """
    m = hyp.T[0].shape[0]
    p = hyp.S[0].shape[0]
    n_rows, n_cols = M.shape
    row_label = np.full(n_rows, -1, dtype=np.intp)
    row_sign = np.zeros(n_rows)
    col_label = np.full(n_cols, -1, dtype=np.intp)
    col_sign = np.zeros(n_cols)
    full_col_time = col_time.copy()
    rows_sorted = main_rows[np.argsort(eff_time[main_rows], kind="stable")].reshape(N2, p)
    cols_sorted = main_cols[np.argsort(col_time[main_cols], kind="stable")].reshape(N2, m)
    for k in range(N2):
        S, T = hyp.S[k], hyp.T[k]
        lab = np.abs(S).argmax(axis=1)
        row_label[rows_sorted[k]] = lab
        row_sign[rows_sorted[k]] = S[np.arange(p), lab]
        lab = np.abs(T).argmax(axis=0)
        col_label[cols_sorted[k]] = lab
        col_sign[cols_sorted[k]] = T[lab, np.arange(m)]
    hp = toeplitz_average(Mb, hyp.S, hyp.T)
    h_ext: list[list[Array]] = [[hp[k, i] for k in range(N2)] for i in range(p)]

    def aligned(r: int, j: int) -> Array:
        cs = cols_sorted[j]
        v = np.zeros(m)
        v[col_label[cs]] = col_sign[cs] * M[r, cs]
        return v

    for tau in range(N2 + 1, steps + 1):
        alive = [i for i in range(p) if len(h_ext[i]) == tau - 1]
        taken: set[int] = set()
        new: list[tuple[int, int, float, Array]] = []
        for r in np.flatnonzero(eff_time == tau):
            blocks = np.stack([aligned(int(r), j) for j in range(N2)])  # (N2, m), label space
            matches = []
            for i in alive:
                target = np.stack([h_ext[i][tau - j - 1] for j in range(1, N2)])
                for s in (1.0, -1.0):
                    if float(np.abs(s * blocks[1:] - target).max()) <= tol:
                        matches.append((i, s))
            if len(matches) != 1:
                raise AttackRefused(
                    "alignment_unique" if matches else "block_toeplitz_alignment",
                    f"an output row of effective time {tau} fits {len(matches)} channel labels (expected one)")
            i, s = matches[0]
            if i in taken:
                raise AttackRefused("block_toeplitz_alignment", f"two output rows of effective time {tau} "
                                    "fit the same channel")
            taken.add(i)
            new.append((int(r), i, s, s * blocks[0]))
        for row, i, s, h_new in new:
            row_label[row], row_sign[row] = i, s
            h_ext[i].append(h_new)
    # Input times N2 … steps−1: reached by the rows of the channels still alive only.
    ambiguous = 0
    if steps > N2:
        Tm = signed_permutations(m)
        late = np.flatnonzero(eff_time > N2)
        for j in range(N2, steps):
            cs = np.flatnonzero(col_time == j)
            rows = late[eff_time[late] > j]
            X = M[np.ix_(rows, cs)] * row_sign[rows, None]  # (rows, m positions)
            target = np.stack([h_ext[row_label[r]][eff_time[r] - j - 1] for r in rows])
            err = np.abs(np.einsum("rq,tlq->trl", X, Tm) - target[None]).reshape(len(Tm), -1).max(axis=1)
            ok = np.flatnonzero(err <= tol)
            if ok.size == 0:
                raise AttackRefused("block_toeplitz_alignment", f"no signed relabelling of input time {j} "
                                    "matches the block-Toeplitz structure")
            ambiguous += int(ok.size > 1)
            T = Tm[ok[np.argmin(err[ok])]]
            lab = np.abs(T).argmax(axis=0)
            col_label[cs] = lab
            col_sign[cs] = T[lab, np.arange(m)]
    dead = np.flatnonzero(col_time < 0)  # inputs of times > N − d_min reach no kept row: any labels
    full_col_time[dead] = steps + np.arange(dead.size) // m
    col_label[dead] = np.arange(dead.size) % m
    col_sign[dead] = 1.0
    lengths = np.array([len(h) for h in h_ext], dtype=np.intp)
    degree = N - lengths + 1
    if int((degree - 1).sum()) != dropped:
        raise AttackRefused("relative_degree_identifiable",
                            f"the kept rows give relative degrees {degree.tolist()}, which do not account for the "
                            f"{dropped} zero output row pairs")
    markov = np.zeros((N, p, m))
    for i in range(p):
        markov[degree[i] - 1:, i] = np.stack(h_ext[i])
    row_time = eff_time + degree[row_label] - 1
    return Labels(row_time=row_time, row_label=row_label, row_sign=row_sign, col_time=full_col_time,
                   col_label=col_label, col_sign=col_sign, relative_degree=degree, markov=markov,
                   ambiguous_columns=ambiguous)
