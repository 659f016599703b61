"""Input/output row split of ``G̃`` from its structure alone (one instance, any row scaling).

The rows of eq:constraint_all_block_matrices of times ≤ t (inputs ``u_0 … u_{t−1}``, outputs
``y_1 … y_t``; 𝓖 is block lower triangular) span exactly ``tm`` dimensions, so the nested spans
``S_1 ⊂ S_2 ⊂ …`` give the groups ``Γ_t = {rows of u_{t−1}, rows of y_t}`` in time order
(:func:`span_flag`); which ``m`` rows of each group are inputs is decided by a beam over the
``C(m+p, m)`` choices per group, kept when the partial ``M = Ỹ R̂⁺`` aligns as block-Toeplitz
(:func:`structural_split`). Used by the row-scaled attack with one instance and by the unscaled
attack when the bound widths cannot separate the rows (a width class holding an input and an
output channel). Every returned split is only a candidate: the caller identifies and verifies it
(:func:`~.identification.identify`, :func:`~.identification.choose_split`).

Both functions are incremental (issue 16: the row-scaled attack at N = 50 must keep up with a key
per instance): :func:`span_flag` finds each group by direction clustering after projecting out one
row (``O(L·d)`` per candidate row instead of one QR per pair of rows), and
:func:`structural_split` extends ``M`` by one block row per group with a rank-``m`` update of the
pseudo-inverse of ``R̂`` instead of one least-squares solve of the whole ``R̂`` per choice.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .exact_common import EPS, MAX_BEAM, SAFETY
from .result import AttackRefused
from .toeplitz import Hypothesis, alignment_start, alignment_step

Array = NDArray[np.float64]

__all__ = ["SPAN_TOL", "span_flag", "structural_split"]

#: Relative distance below which a unit row lies in a span: the geometric middle of the
#: rounding of a member (≲ κ(R)·eps ≈ 1e-12 for paper keys) and the O(1e-2 … 1) distance of a
#: structurally independent row, i.e. √(SAFETY·eps) ≈ 5e-7.
SPAN_TOL = float(np.sqrt(SAFETY * EPS))
#: Screening tolerance of the direction clustering in :func:`_group_from` (two random
#: projections of the unit directions): far above the angle rounding of parallel rows, far below
#: the spread of unrelated directions; every screened candidate is confirmed exactly.
_SCREEN_TOL = 1e-4


def _inside(W: Array, rows: Sequence[int]) -> NDArray[np.bool_] | None:
    """Rows of ``W`` within :data:`SPAN_TOL` of the span of ``W[rows]``; ``None`` if those are dependent."""
    Q, R = np.linalg.qr(W[list(rows)].T)
    if np.abs(np.diag(R)).min() <= SPAN_TOL:
        return None
    result: NDArray[np.bool_] = np.linalg.norm(W - (W @ Q) @ Q.T, axis=1) <= SPAN_TOL
    return result


def _group_from(W: Array, m: int, size: int, probes: Array) -> NDArray[np.intp] | None:
    """Indices of ``size`` rows of ``W`` that lie in the span of ``m`` of them, or ``None``.

    For every prefix of ``m − 1`` independent rows, the rows are projected on the complement of
    the prefix's span; rows of the sought group then become parallel to one direction (or zero).
    Directions are compared through two fixed random projections (``probes``, ``(2, d)``), the
    clusters screened at :data:`_SCREEN_TOL` and each candidate confirmed by the exact distance
    test of :func:`_inside`. Falls back to the exhaustive search over all ``m``-subsets when the
    screen finds nothing (so the result never depends on the screen, only the time does).
    """
    L = W.shape[0]
    for loose in (False, True):  # clusters holding the whole group first, then any parallel pair
        found = _screened_group(W, m, size, probes, loose)
        if found is not None:
            return found
    for sub in itertools.combinations(range(L), m):  # exhaustive fallback
        inside = _inside(W, sub)
        if inside is not None and int(inside.sum()) == size:
            return np.flatnonzero(inside)
    return None


def _screened_group(W: Array, m: int, size: int, probes: Array, loose: bool) -> NDArray[np.intp] | None:
    """One screening pass of :func:`_group_from`: clusters of at least the rows still needed
    (``loose``: at least two) are confirmed exactly."""
    L = W.shape[0]
    for prefix in itertools.combinations(range(L), m - 1):
        if prefix:
            Q, R = np.linalg.qr(W[list(prefix)].T)
            if np.abs(np.diag(R)).min() <= SPAN_TOL:
                continue
            R0 = W - (W @ Q) @ Q.T
        else:
            R0 = W
        norms = np.linalg.norm(R0, axis=1)
        live = np.flatnonzero(norms > SPAN_TOL)
        base = L - live.size  # rows already in the prefix's span
        need = size - base
        if need < 1 or live.size < need:
            continue
        D = R0[live] / norms[live, None]
        proj = D @ probes.T  # (live, 2)
        sign = np.where(proj[:, 0] < 0.0, -1.0, 1.0)  # a row and its negative are the same direction
        key = proj[:, 1] * sign
        order = np.argsort(key, kind="stable")
        breaks = np.concatenate([[True], np.diff(key[order]) > _SCREEN_TOL])
        labels = np.cumsum(breaks)
        counts = np.bincount(labels)
        for lab in np.flatnonzero(counts >= (min(need, 2) if loose else need)):
            members = live[order[labels == lab]]
            for j in members:
                if prefix and j <= prefix[-1]:
                    continue
                inside = _inside(W, (*prefix, int(j)))
                if inside is not None and int(inside.sum()) == size:
                    return np.flatnonzero(inside)
                break  # one confirmation per cluster: its members share the span
    return None


def span_flag(V: Array, N: int, m: int, p: int) -> list[NDArray[np.intp]]:
    """The groups ``Γ_t = {rows of u_{t−1}, rows of y_t}``, t = 1 … N, in time order.

    ``V`` ``(N(m+p), Nm)`` holds one row per ``±`` pair (any scaling). The rows of times ≤ t span
    ``S_t`` of dimension ``tm`` (eq:constraint_all_block_matrices: 𝓖 is block lower triangular);
    working in the complement of ``S_{t−1}``, ``Γ_t`` is a set of ``m + p`` rows inside the span
    of ``m`` of them (:func:`_group_from`). Raises ``AttackRefused`` ("span_flag") when no such
    set exists (e.g. a zero row in h(1) = CB).
    """
    _, nv = V.shape
    Vu = V / np.linalg.norm(V, axis=1)[:, None]
    probes = np.random.default_rng(0).standard_normal((2, nv))  # fixed: the result is deterministic
    comp = np.eye(nv)  # orthonormal basis (columns) of the complement of S_{t−1}
    left = np.arange(V.shape[0])
    groups: list[NDArray[np.intp]] = []
    for t in range(1, N + 1):
        if t == N:
            group = left
        else:
            found = _group_from(Vu[left] @ comp, m, m + p, probes @ comp)
            if found is None:
                raise AttackRefused("span_flag", f"no {m} rows span {m + p} rows at output time {t}")
            group = left[found]
        groups.append(group)
        if t < N:
            _, _, Vt = np.linalg.svd(Vu[group] @ comp)
            comp = comp @ Vt[m:].T
            left = np.setdiff1d(left, group)
    return groups


@dataclass(frozen=True)
class _Partial:
    """One hypothesis of :func:`structural_split` after ``t`` groups.

    ``choice``: the input rows chosen per group; ``ins``: those rows in group order (``R̂_t =
    V[ins]``); ``pinv`` ``(nv, tm)``: the pseudo-inverse of ``R̂_t``; ``M`` ``(tp, tm)``:
    ``Ỹ_t R̂_t⁺`` (block lower triangular); ``beam``: its block-Toeplitz alignments; ``r2``:
    ``‖R̂_t‖_F²``; ``m2``: ``‖M‖_F²``; ``vecs``: warm starts of the power iterations for ``‖R̂‖₂``, ``‖R̂⁺‖₂``, ``‖M‖₂``.
    """

    choice: tuple[NDArray[np.intp], ...]
    ins: NDArray[np.intp]
    pinv: Array
    M: Array
    beam: list[Hypothesis]
    r2: float
    m2: float
    vecs: tuple[Array, Array, Array]


#: Power iterations per norm estimate (warm-started from the previous group's vector, whose
#: matrix differs by one block: the estimate is then within a few per cent of the norm).
_POWER_STEPS = 6


def _power_norm(A: Array, x0: Array) -> tuple[float, Array]:
    """``‖A‖₂`` by power iteration on ``AᵀA`` from ``x0`` (a lower bound, tight once converged)."""
    x = x0 / max(float(np.linalg.norm(x0)), np.finfo(float).tiny)
    est = 0.0
    for _ in range(_POWER_STEPS):
        y = A @ x
        est = float(np.linalg.norm(y))
        x = A.T @ y
        nx = float(np.linalg.norm(x))
        if nx == 0.0:
            break
        x = x / nx
    return est, x


def _extend(x: Array, size: int) -> Array:
    """A warm start of length ``size`` from a shorter one: padded with a constant (any new
    direction then has a component)."""
    out = np.full(size, 1.0 / np.sqrt(size))
    out[: x.size] += x
    return out


def _complements(V: Array, groups: Sequence[NDArray[np.intp]], m: int) -> list[Array]:
    """Orthonormal bases (columns) of the complement of ``S_{t−1}``, t = 1 … len(groups)."""
    nv = V.shape[1]
    Vu = V / np.linalg.norm(V, axis=1)[:, None]
    comp = np.eye(nv)
    out = []
    for group in groups:
        out.append(comp)
        _, _, Vt = np.linalg.svd(Vu[group] @ comp)
        comp = comp @ Vt[m:].T
    return out


def structural_split(V: Array, groups: Sequence[NDArray[np.intp]], m: int, p: int,
                     classes: NDArray[np.intp] | None = None) -> list[NDArray[np.bool_]]:
    """Input masks over the rows of ``V`` consistent with a block-Toeplitz 𝓖.

    For each group in time order, every choice of ``m`` input rows is kept when the extended
    ``M = Ỹ R̂⁺`` (outputs and inputs of the groups so far, blocks in group order) aligns as
    block-Toeplitz up to signed relabellings. ``M`` grows by one block row per group: the new
    outputs ``Y`` lie in ``S_t``, their coordinates on the new inputs ``U`` follow from the
    complement ``C`` of ``S_{t−1}`` (``(YC)(UC)⁺``) and the rest from the previous pseudo-inverse;
    earlier rows of ``M`` keep their coordinates (the new inputs are independent of ``S_{t−1}``).

    The alignment tolerance is the unscaled attack's per-entry bound ``SAFETY·κ(R̂)·eps·‖M‖₂``
    (the forward error of ``Ỹ R̂⁺``), with the three norms estimated by warm-started power
    iterations (each a lower bound within a few per cent once converged; the true split's misfit
    sits ~1e-3 below the bound, see identification.identify), after a screen with the upper bound
    ``κ ≤ ‖R̂‖_F‖R̂⁺‖_F``, ``‖M‖₂ ≤ ‖M‖_F``. Every returned split is only a candidate, identified
    and verified by the caller. A choice whose new inputs are numerically dependent on
    ``S_{t−1}`` (``κ(UC)·eps·SAFETY ≥ 1``) cannot be a key's rows and is dropped. Raises
    ``classes`` (optional, one label per row of ``V``, e.g. its bound-width class): every group
    holds one row of each channel, and the inputs are the same channels at every time, so the
    labels of the chosen inputs must be the same multiset in every group. Raises
    ``AttackRefused`` ("block_toeplitz_alignment" if no choice
    survives, "alignment_unique" if the beam exceeds its cap).
    """
    comps = _complements(V, groups, m)
    choices = [np.array(c, dtype=np.intp) for c in itertools.combinations(range(m + p), m)]
    nv = V.shape[1]
    start = (np.ones(nv), np.zeros(0), np.zeros(0))
    states: list[_Partial] = [_Partial(choice=(), ins=np.zeros(0, dtype=np.intp), pinv=np.zeros((nv, 0)),
                                       M=np.zeros((0, 0)), beam=[], r2=0.0, m2=0.0, vecs=start)]
    for t, (group, C) in enumerate(zip(groups, comps, strict=True), start=1):
        new: list[_Partial] = []
        for st in states:
            for choice in choices:
                if classes is not None and t > 1 and \
                        sorted(classes[group[choice]].tolist()) != sorted(classes[st.ins[:m]].tolist()):
                    continue
                U = V[group[choice]]
                Y = V[np.delete(group, choice)]
                Uc = U @ C
                Us, sv, Vts = np.linalg.svd(Uc, full_matrices=False)
                if sv[-1] == 0.0 or sv[0] * EPS * SAFETY >= sv[-1]:  # κ(UC)·eps·SAFETY ≥ 1
                    continue
                new_cols = C @ ((Vts.T / sv) @ Us.T)  # C (UC)⁺, (nv, m): coordinates on U of a vector of S_t
                c_new = Y @ new_cols
                if t > 1:
                    UP = U @ st.pinv
                    c_old = Y @ st.pinv - c_new @ UP
                    pinv = np.hstack([st.pinv - new_cols @ UP, new_cols])
                else:
                    c_old = np.zeros((p, 0))
                    pinv = new_cols
                row = np.hstack([c_old, c_new])  # (p, tm)
                r2 = st.r2 + float(np.sum(U * U))
                m2 = st.m2 + float(np.sum(row * row))
                blocks = row.reshape(p, t, m).transpose(1, 0, 2)  # (t, p, m): Mb[t−1, j]
                if t == 1:
                    beam = alignment_start(blocks[0])
                    ins = group[choice]
                    vecs = st.vecs
                    M = row
                else:
                    # Screen with an upper bound of the unscaled attack's per-entry tolerance
                    # SAFETY·κ(R̂)·eps·‖M‖₂ (κ ≤ ‖R̂‖_F‖R̂⁺‖_F, ‖M‖₂ ≤ ‖M‖_F): a choice that fails
                    # it fails the tolerance itself.
                    tol_hi = SAFETY * float(np.sqrt(r2 * np.sum(pinv * pinv) * m2)) * EPS
                    try:
                        alignment_step(st.beam, blocks, tol_hi)
                    except AttackRefused as exc:
                        if exc.condition != "alignment_unique":
                            continue
                    M = np.zeros((t * p, t * m))
                    M[: (t - 1) * p, : (t - 1) * m] = st.M
                    M[(t - 1) * p:] = row
                    # The tolerance itself, from power-iteration estimates of the three norms.
                    ins = np.concatenate([st.ins, group[choice]])
                    sR, vR = _power_norm(V[ins], st.vecs[0])
                    sP, vP = _power_norm(pinv, _extend(st.vecs[1], t * m))
                    sM, vM = _power_norm(M, _extend(st.vecs[2], t * m))
                    vecs = (vR, vP, vM)
                    try:
                        beam = alignment_step(st.beam, blocks, SAFETY * sR * sP * EPS * sM)
                    except AttackRefused as exc:
                        if exc.condition == "alignment_unique":
                            raise
                        continue
                new.append(_Partial(choice=(*st.choice, choice), ins=ins, pinv=pinv, M=M, beam=beam, r2=r2,
                                    m2=m2, vecs=vecs))
        if not new:
            raise AttackRefused("block_toeplitz_alignment",
                                f"no choice of input rows at time {t - 1} aligns as block-Toeplitz")
        if len(new) > MAX_BEAM:
            raise AttackRefused("alignment_unique", f"more than {MAX_BEAM} input/output splits at time {t - 1}")
        states = new
    masks = []
    for st in states:
        mask = np.zeros(V.shape[0], dtype=bool)
        for group, choice in zip(groups, st.choice, strict=True):
            mask[group[choice]] = True
        masks.append(mask)
    return masks
