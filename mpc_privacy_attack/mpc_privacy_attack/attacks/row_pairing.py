"""Step 0–1 of the exact-spectrum attack: zero rows, ± row pairs, and which pairs are inputs.

Rows of ``G = col(I, −I, 𝓖, −𝓖)`` (eq:constraint_all_block_matrices) come in ``±`` pairs, so do
those of ``G̃ = PGR``; a pair's bound sum ``ẽ_a + ẽ_b`` is its box width (independent of the
key, of r and of the state), and rows whose bound does not vary between instances have a zero
``O``-row (inputs). Pure functions of the cloud's data; thresholds from :func:`bound_rounding`.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray

from .exact_common import EPS, SAFETY
from .result import AttackRefused

Array = NDArray[np.float64]


def pair_rows(rows: Array, e_tilde: Array | None = None, *, rtol: float,
              e_tol: float | Array = 0.0) -> NDArray[np.intp]:
    """Pair each row with its negative: returns ``(k/2, 2)`` indices with ``rows[a] ≈ −rows[b]``.

    Rows of G = col(I, −I, 𝓖, −𝓖) (eq:constraint_all_block_matrices) come in ``±`` pairs and
    so do those of P G R. Candidates are rows with ``‖g_a + g_b‖ ≤ rtol·‖g_a‖`` (absolute
    distance, not direction: rows may be parallel, e.g. ``h(1)R₀`` and ``R₀`` when m = 1).
    A row can have several exact candidates when an output row coincides with an input row
    (``CB`` with a unit row, e.g. ``C = I``, ``B = I``); then the true partner is the one
    whose bound sum ``ẽ_a + ẽ_b`` (a bound width) is constant across the instances
    ``e_tilde`` (shape ``(k, I)``) within ``e_tol`` (a scalar, or one rounding scale per row:
    a pair is then judged at the larger of its two rows' scales). Raises ``AttackRefused``
    ("rows_paired") if the rows do not form unique ``±`` pairs.
    """
    tol_rows = np.broadcast_to(np.asarray(e_tol, dtype=np.float64), (rows.shape[0],))
    k = rows.shape[0]
    if k % 2:
        raise AttackRefused("rows_paired", f"odd number of rows ({k}): constraints must come in ± pairs")
    norms = np.linalg.norm(rows, axis=1)
    if np.any(norms == 0.0):
        raise AttackRefused("rows_paired", "a constraint row is zero")
    # Screen with the Gram matrix (its cancellation error is ~eps·‖g‖², far below the 1e-6
    # screen), then confirm candidates by the exact mismatch.
    sq = norms**2
    dist = (sq[:, None] + sq[None, :] + 2.0 * (rows @ rows.T)) / np.maximum(sq[:, None], sq[None, :])
    np.fill_diagonal(dist, np.inf)
    partner = np.full(k, -1, dtype=np.intp)
    for a in range(k):
        cand = np.flatnonzero(dist[a] <= 1e-6)
        cand = cand[np.linalg.norm(rows[cand] + rows[a], axis=1) <= rtol * norms[a]]
        if cand.size > 1 and e_tilde is not None and e_tilde.shape[1] > 1:
            sums = e_tilde[cand] + e_tilde[a]
            cand = cand[np.ptp(sums, axis=1) <= np.maximum(tol_rows[cand], tol_rows[a])]
        if cand.size != 1:
            raise AttackRefused(
                "rows_paired",
                f"a constraint row has {cand.size} candidate negatives (expected exactly one)")
        partner[a] = cand[0]
    idx = np.arange(k)
    if not np.array_equal(partner[partner], idx):
        raise AttackRefused("rows_paired", "the ± row matching is not mutual")
    first = idx < partner
    return np.column_stack([idx[first], partner[first]])


def bound_rounding(e_tilde: Array) -> float:
    """Rounding scale of the bounds ``ẽ`` (shape ``(c, I)``).

    Each ``ẽ`` entry is a sum of at most ``c`` terms (``W + O x − G r``) of magnitude below
    the data's scale ``max|ẽ|`` (up to cancellation); its rounding is at most about
    ``c·eps·scale`` and a difference of two instances doubles it; ``SAFETY`` covers the
    constant. Genuine variations (``𝓞(x_i − x_j)``) of a non-decayed row are far above it.
    """
    c = e_tilde.shape[0]
    return SAFETY * c * EPS * max(float(np.abs(e_tilde).max()), float(np.finfo(float).tiny))


def clusters(values: Array, tol: float) -> NDArray[np.intp]:
    """Label 1-D values by clusters whose sorted neighbours differ by at most ``tol``."""
    order = np.argsort(values, kind="stable")
    breaks = np.concatenate([[0], (np.diff(values[order]) > tol).astype(np.intp)])
    labels = np.empty(values.size, dtype=np.intp)
    labels[order] = np.cumsum(breaks)
    return labels


def separate_rows(e_tilde: Array, pairs: NDArray[np.intp], N: int, m: int,
                  dropped: int = 0) -> tuple[NDArray[np.bool_], dict]:
    """Step 1: which ``±`` row pairs of G̃ are input constraints (``±R``).

    ``e_tilde`` has shape ``(c, I)`` (one column per instance), ``pairs`` ``(N(m+p), 2)``.
    Input rows of eq:gen_trans_param have ``ẽ = P(W − G r)`` (their O-rows are zero), so
    their variation across instances is rounding; output rows vary by ``±𝓞(x_i − x_1)``.
    If exactly ``Nm`` pairs are flat they are the input pairs. A fast-decaying model makes
    late output rows flat too (``C A^k`` below the rounding of ``ẽ``); then the bound width
    ``ẽ_a + ẽ_b`` (``u_max − u_min`` of one input, or ``y_max − y_min`` of one output,
    repeated at every time) sorts pairs into classes, and the flat pairs of classes with no
    varying pair are the inputs (this needs the input widths to differ from the output
    widths). Returns (mask over pairs: input, diagnostics); raises ``AttackRefused``
    ("rows_separable") if neither rule gives ``Nm`` input pairs. With ``dropped`` zero output
    pairs removed (:func:`null_rows`) only the input classes must hold multiples of ``N`` pairs.
    """
    if e_tilde.shape[1] < 2:
        raise AttackRefused("rows_separable", "a single instance: no bound variation to separate rows")
    variation = np.abs(e_tilde[:, 1:] - e_tilde[:, :1]).max(axis=1)
    scale = float(np.abs(e_tilde).max())
    threshold = bound_rounding(e_tilde)
    flat = variation[pairs].max(axis=1) <= threshold
    diag: dict[str, object] = {"variation_threshold_rel": threshold / max(scale, np.finfo(float).tiny),
                               "flat_pairs": int(flat.sum()), "separated_by": "bound_variation"}
    n_in = N * m
    if flat.sum() < n_in:
        raise AttackRefused("rows_separable",
                            f"{int(flat.sum())} constant-bound row pairs, fewer than {n_in}")
    if flat.sum() == n_in:
        return flat, diag
    width = e_tilde[pairs[:, 0]].mean(axis=1) + e_tilde[pairs[:, 1]].mean(axis=1)
    labels = clusters(width, 2.0 * threshold)
    output_class = np.zeros(labels.max() + 1, dtype=bool)
    output_class[labels[~flat]] = True
    is_input = flat & ~output_class[labels]
    diag["separated_by"] = "bound_width"
    class_sizes = np.bincount(labels)
    checked = class_sizes[np.unique(labels[is_input])] if dropped else class_sizes
    if is_input.sum() != n_in or np.any(checked % N):
        raise AttackRefused(
            "rows_separable",
            f"{int(flat.sum())} constant-bound row pairs for {n_in} input pairs, and the bound widths do not "
            "tell inputs from late outputs (instances too few or too similar, fast decay, equal widths)")
    return is_input, diag


def width_classes(e_tilde: Array, pairs: NDArray[np.intp]) -> NDArray[np.intp]:
    """Bound-width class of every ``±`` pair (labels ``0 …``): pairs whose widths ``ẽ_a + ẽ_b``
    (the mean over instances) agree within twice the rounding of ``ẽ`` (:func:`bound_rounding`).

    Each channel's width occurs once per time step, so a class holds ``N`` pairs per channel of
    that width: a class of more than ``N`` pairs holds several channels, which may be inputs,
    outputs or both (the widths alone cannot tell).
    """
    width = e_tilde[pairs[:, 0]].mean(axis=1) + e_tilde[pairs[:, 1]].mean(axis=1)
    return clusters(width, 2.0 * bound_rounding(e_tilde))


def width_splits(e_tilde: Array, pairs: NDArray[np.intp], N: int, m: int,
                 dropped: int = 0) -> tuple[list[NDArray[np.bool_]], dict]:
    """Step 1 from the bound widths alone: candidate input masks over the ``±`` pairs (one instance suffices).

    For a pair (a, b) of rows ``±g`` of G̃, eq:gen_trans_param gives ``ẽ_a + ẽ_b = w_a + w_b``
    (the ``O x`` and ``G r`` terms cancel): ``u_max − u_min`` of one input or ``y_max − y_min``
    of one output (eq:constraint_all_block_matrices), independent of the key, of r and of the
    state. Every channel's width occurs once per time step, i.e. exactly ``N`` times. Widths
    (the mean over instances; ``e_tilde`` has shape ``(c, I)``, ``I ≥ 1``) are clustered with
    twice the rounding of ``ẽ`` (:func:`bound_rounding`); every cluster must then hold a
    multiple of ``N`` pairs (whole channels), and a candidate is a union of clusters with
    exactly ``Nm`` pairs. This is exact when no input shares its width with an output (the
    clusters are then pure); otherwise a count-consistent union can still be wrong (m ≠ p: a
    class of one input and one output has two channels), so the caller checks every candidate
    against the bound variation and the structure of G̃ and verifies the answer.
    Returns ``(candidates, diagnostics)``; ``candidates`` is empty
    when the widths cannot separate the rows (the reason is in ``diagnostics["width_reason"]``).

    ``dropped`` zero output row pairs were removed before (a vanishing leading Markov
    parameter, see :func:`null_rows`): output channel ``i`` then keeps ``N − d_i + 1`` pairs
    (``d_i`` its relative degree), so only the classes that may hold inputs (sizes multiples
    of ``N``) must be whole channels; a class of any other size is an output class.
    """
    labels = width_classes(e_tilde, pairs)
    tol = 2.0 * bound_rounding(e_tilde)
    sizes = np.bincount(labels)
    diag: dict[str, object] = {"width_classes": int(sizes.size),
                               "width_threshold_rel": tol / max(float(np.abs(e_tilde).max()), np.finfo(float).tiny)}
    whole = sizes % N == 0
    if not whole.all() and not dropped:
        diag["width_reason"] = f"bound-width classes of sizes {sorted(sizes.tolist())} are not multiples of N = {N}"
        return [], diag
    channels = sizes // N
    candidates = [labels_in for labels_in in (
        np.array(sel, dtype=bool) for sel in itertools.product((False, True), repeat=sizes.size))
        if int(channels[labels_in].sum()) == m and whole[labels_in].all()]
    if not candidates:
        diag["width_reason"] = (f"no union of bound-width classes (channels per class {channels.tolist()}) "
                                f"has the m = {m} input channels (an input width equals an output width)")
    return [sel[labels] for sel in candidates], diag


def null_rows(G: Array) -> NDArray[np.bool_]:
    """Rows of ``G̃`` (shape ``(c, Nm)``) that carry no decision variable: zero up to rounding.

    With ``h(1) = … = h(d_i − 1) = 0`` for output channel ``i`` (relative degree ``d_i ≥ 2``,
    e.g. an input delay) the rows of ``y_i`` at times ``t < d_i`` of 𝓖
    (eq:constraint_all_block_matrices) are zero, so ``P G R`` has zero rows: they say nothing
    about R. A row computed from a structural zero is exactly zero or the rounding of a
    product whose other rows are of the scale ``max‖g̃‖`` (relative error ≲ Nm·eps per
    entry); ``SAFETY·Nm·eps·max‖g̃‖`` bounds it. Every other row of 𝓖 holds a non-zero
    Markov parameter, and each input row a row of the invertible R. Returns a mask over rows.
    """
    norms = np.linalg.norm(G, axis=1)
    scale = float(norms.max()) if norms.size else 0.0
    return norms <= SAFETY * G.shape[1] * EPS * scale


def flat_pairs(e_tilde: Array, pairs: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Pairs whose bounds do not vary across instances beyond rounding (shape ``(pairs,)``).

    Input rows have ``ẽ = P(W − G r)`` (zero O-rows): a varying pair is an output pair.
    """
    variation = np.abs(e_tilde[:, 1:] - e_tilde[:, :1]).max(axis=1)
    return variation[pairs].max(axis=1) <= bound_rounding(e_tilde)
