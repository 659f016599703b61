"""Exact spectrum attack on the affine-and-permutation mechanism (R, r, P).

The cloud receives ``G̃ = P G R`` and, per instance ``i``, ``ẽ_i = P(W + O x_i − G r)``
(eq:gen_trans_param, with G, W, O of eq:constraint_all_block_matrices) under a fixed key
over a few instances (Assumption "multiple_MPC", Assum: multiple_MPC). By Kerckhoffs it knows
N, the mechanism and the box structure ``G = col(I, −I, 𝓖, −𝓖)``. The attack:

0. Rows of G̃ that carry no decision variable are dropped with their bounds
   (:func:`null_rows`): when the leading Markov parameters of an output channel vanish
   (``C_i B = 0``: relative degree ``d_i ≥ 2``, e.g. an input delay) its rows of output times
   ``t < d_i`` are zero and say nothing about R. The remaining rows are treated by effective
   time ``τ = t − d_i + 1`` (steps 1–3 below), ``d_i`` follows from the number of rows each
   output label keeps, and ``h_i(k) = 0`` for ``k < d_i`` enters the realisation as data.
1. Rows come in ``±`` pairs, and a pair's bound sum ``ẽ_a + ẽ_b`` is its box width
   (``u_max − u_min`` or ``y_max − y_min``), independent of the key, of r and of the state:
   when the input widths differ from the output widths, ONE instance separates the input rows
   ``±R`` from the output rows ``±𝓖R`` (each channel's width repeats N times; the count N·m
   and, if needed, the structure of steps 2–4 pick the split). A width class that holds
   several channels may mix inputs and outputs (an input width equal to an output width); then,
   without bound variation, the structure of G̃ gives every candidate split
   (:mod:`.structural`: span groups per time step and block-Toeplitz alignment). Otherwise rows
   whose bound ``ẽ`` does not change between instances have a zero ``O``-row: they are the inputs.
2. One row of each input pair gives ``R̂ = DΠR``; ``M = (𝓖R) R̂⁻¹ = D'Π' 𝓖 Πᵀ D`` is 𝓖 up
   to signed row and column permutations.
3. The zero pattern of 𝓖 (block lower triangular: ``u_j`` reaches ``y_k`` only for
   ``k > j``) orders rows and columns in time (peeling the rows of the earliest output time);
   a beam search over the signed permutations of each time step aligns the block-Toeplitz
   structure and yields the Markov parameters ``h(k) = C A^{k−1} B`` (eq:markov) up to an
   input/output relabelling and the global sign ``h(k) ↦ (−1)^{k−1} h(k)``.
4. Ho–Kalman (Lemma 1, lem:G_known) gives (A, B, C) up to similarity, hence spec(A) up to
   the global sign (the data cannot fix it: it is a symmetry of every observation). With the
   labels fixed, ``R̂`` is the key up to ``I_N ⊗ S_u`` (S_u a signed permutation), so the
   transformation is removed and Theorem 3 (thrm:GWOx0HFx0) applies as without it.

5. Every answer is verified a posteriori (:func:`_verify`, precondition "data_reproduced"):
   the realisation, with the recovered labels and relative degrees, must reproduce every entry
   of ``M = Ỹ R̂⁻¹`` (and the dropped zero rows) within the attack's own per-entry rounding bound
   ``_SAFETY·κ(R̂)·eps·‖M‖``. A wrong row split (e.g. the only split by bound widths when an
   input width equals an output width and m ≠ p, issue 16) or a too small order is refused.

With ``R = I`` (permutation alone) the same steps apply: the cloud recovers G itself up to
the relabelling, hence the Markov parameters, (A, B, C) up to similarity and the bound
ranges ``u_max − u_min``, ``y_max − y_min``: permuting constraints hides nothing.

Modules: :mod:`.row_pairing` (steps 0–1), :mod:`.toeplitz` (step 3), :mod:`.identification`
(steps 2, 4, 5, the choice among splits, sign and labels); this module composes them.

Floating-point thresholds are derived from the data: the bound variation is compared with
the rounding scale of ``ẽ``, and the entries of ``M`` with ``eps·κ(R̂)·‖M‖`` (the forward
error of the solve with ``R̂``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exact_common import (
    EPS,
    SAFETY,
    ExactSpectrumError,
    as_instances,
    box_dimensions,
    fixed_structure,
)
from .identification import Identification, choose_split, identify, relabel, resolve_sign
from .result import AttackRefused, AttackResult
from .row_pairing import (
    bound_rounding,
    flat_pairs,
    null_rows,
    pair_rows,
    separate_rows,
    width_classes,
    width_splits,
)
from .structural import span_flag, structural_split
from .toeplitz import align_block_toeplitz, signed_permutations, time_order, toeplitz_average

Array = NDArray[np.float64]

__all__ = [
    "ExactSpectrumError",
    "align_block_toeplitz",
    "exact_spectrum_attack",
    "null_rows",
    "pair_rows",
    "separate_rows",
    "signed_permutations",
    "time_order",
    "toeplitz_average",
    "width_splits",
]


def _select_split(G0: Array, E: Array, pairs: NDArray[np.intp], N: int, m: int, p: int,
                  n: int | None, dropped: int = 0) -> tuple[Identification, dict]:
    """Step 1 (input vs output pairs) and steps 2–4, trying the bound widths first.

    1. :func:`width_splits` gives the count-consistent splits by bound width (one instance
       suffices). With two or more instances, splits that put a varying pair among the inputs
       are dropped (:func:`flat_pairs`).
    2. Each remaining split is identified (:func:`identify`, which verifies it a posteriori);
       a split must realise its Markov data exactly (Hankel tail ``s_{n+1}/s_1`` and shift
       residual at rounding), a single count-consistent split as well (with m ≠ p and an input
       width equal to an output width the only union of classes with m channels is wrong,
       issue 16). When several
       do (m = p and two width classes: the swapped split reads ``R (𝓖R)⁻¹ = 𝓖⁻¹``, also
       block lower-triangular Toeplitz), the one of least order wins: the swapped data are the
       Markov parameters of ``z⁻¹(z·G(z))⁻¹``, of McMillan degree ``n + rank h(1) > n``.
       Splits whose residual exceeds ``SAFETY`` times the best one are dropped first (their
       inexactness is structural; an ill-conditioned wrong R̂ can loosen its own threshold).
    3. If the widths do not separate the rows, the multi-instance rule :func:`separate_rows`
       (bound variation, refined by widths) decides, or refuses ("rows_separable").
    ``diagnostics["separated_by"]`` records the criterion: "bound_width" (widths alone give one
    split), "bound_width+bound_variation", "bound_width+structure" or "bound_variation"/"bound_width"
    (the multi-instance rule's own labels, prefixed "instances:").
    """
    candidates, diag = width_splits(E, pairs, N, m, dropped)
    diag["width_splits"] = len(candidates)
    criterion = "bound_width"
    labels = width_classes(E, pairs)
    no_variation = E.shape[1] == 1 or bool(flat_pairs(E, pairs).all())  # one instance, or identical ones
    if no_variation and np.bincount(labels).max() > N:
        # A width class holds several channels: they may mix inputs and outputs (issue 16: one
        # input width equal to one output width), and then no union of whole classes is the true
        # split. Without bound variation (one instance, or identical ones) the structure decides (complete: every
        # choice of input rows per time step consistent with a block-Toeplitz 𝓖), restricted to
        # splits that take whole channels of every class.
        candidates, criterion = _structural_candidates(G0, pairs, labels, N, m, p, dropped, diag)
    if E.shape[1] >= 2 and candidates:
        flat = flat_pairs(E, pairs)
        kept = [c for c in candidates if flat[c].all()]
        if len(kept) < len(candidates):
            criterion = "bound_width+bound_variation"
        candidates = kept
    if len(candidates) > 1 and criterion == "bound_width":
        criterion = "bound_width+structure"
    tried: list[tuple[NDArray[np.bool_], AttackRefused]] = []
    found: list[Identification] = []
    # Exactness is judged at the resolution of the best-conditioned candidate key R̂: the true
    # split's residual is its rounding (≈ κ(R)·eps), far below √(SAFETY·κ_min·eps); a wrong split
    # with an ill-conditioned R̂ must not loosen the test with its own rounding estimate.
    conds = [float(np.linalg.cond(G0[pairs[c][:, 0]])) for c in candidates]
    finite = [c for c in conds if np.isfinite(c)]
    split_ref = float(np.sqrt(SAFETY * EPS * min(finite))) if finite else 0.0
    for cand in candidates:
        try:
            ident = identify(G0, pairs, cand, N, m, p, n, dropped)
        except AttackRefused as exc:
            tried.append((cand, exc))
            continue
        if ident.residual <= split_ref:  # a single split too (issue 16): the count alone proves nothing
            found.append(ident)
        else:
            tried.append((cand, AttackRefused("rows_separable", "a bound-width split does not realise "
                                                                "its Markov data exactly")))
    if found:
        best = choose_split(found, "bound-width")
        diag["separated_by"] = criterion
        diag["fitting_split_orders"] = sorted(f.hk.n for f in found)
        return best, diag
    # The widths do not decide: the multi-instance rule (bound variation), unless it repeats a split
    # already tried, whose refusal is then the reason.
    try:
        is_input, sep = separate_rows(E, pairs, N, m, dropped)
    except AttackRefused as exc:
        conditions = sorted({t.condition for _, t in tried})
        # A failure that depends on the split (the answer of a wrong split does not reproduce the
        # data, or shows more modes than the given n) names no cause when several splits fail so.
        split_dependent = len(tried) > 1 and set(conditions) <= {"data_reproduced", "order_consistent"}
        if len(conditions) == 1 and not split_dependent:
            raise tried[0][1] from exc  # every width split fails the same way: that is the reason
        if conditions:
            raise AttackRefused("rows_separable", f"no bound-width split fits the structure of G̃ (they fail: "
                                f"{', '.join(conditions)}) and {len(E[0])} instance(s) do not separate rows "
                                "by variation") from exc
        why = str(exc).split("failed: ", 1)[-1]
        raise AttackRefused("rows_separable",
                            f"{diag.get('width_reason', 'the bound widths do not separate the rows')}; {why}") from exc
    for cand, earlier in tried:
        if np.array_equal(cand, is_input):
            raise earlier
    diag.update(sep)
    diag["separated_by"] = f"instances:{sep['separated_by']}"
    return identify(G0, pairs, is_input, N, m, p, n, dropped), diag


def _structural_candidates(G0: Array, pairs: NDArray[np.intp], labels: NDArray[np.intp], N: int, m: int, p: int,
                           dropped: int, diag: dict[str, object]) -> tuple[list[NDArray[np.bool_]], str]:
    """Input masks over the pairs from the structure of G̃ (:func:`~.structural.structural_split`)
    whose input pairs fill every width class with whole channels (multiples of ``N`` pairs).

    Unavailable when zero rows were dropped (the span groups need ``m + p`` rows per time step):
    then no candidate, and the reason is in ``diag["width_reason"]``.
    """
    criterion = "bound_width+structure:span_flag"
    if dropped:
        diag["width_reason"] = ("a bound-width class holds several channels and zero rows were dropped "
                                "(CB = 0): one instance cannot split the rows")
        return [], criterion
    V = G0[pairs[:, 0]]
    try:
        masks = structural_split(V, span_flag(V, N, m, p), m, p, classes=labels)
    except AttackRefused as exc:
        diag["width_reason"] = ("a bound-width class holds several channels and the structure does not split "
                                f"the rows ({exc.condition})")
        return [], criterion
    classes = int(labels.max()) + 1
    kept = [mk for mk in masks if not np.any(np.bincount(labels[mk], minlength=classes) % N)]
    if not kept:
        diag["width_reason"] = "no structural split fills the bound-width classes with whole channels"
    diag["structural_splits"] = len(kept)
    return kept, criterion


def exact_spectrum_attack(
    G_tilde: object,
    e_tilde_list: Sequence[object],
    *,
    m: int | None = None,
    p: int | None = None,
    N: int,
    n: int | None = None,
    sign_reference: ArrayLike | None = None,
    H_tilde: object = None,
) -> AttackResult:
    """Recover spec(A) (up to a global sign) from ``(G̃, ẽ_1 … ẽ_I)`` of eq:gen_trans_param.

    ``G_tilde``: ``(2N(m+p), Nm)`` or a list of per-instance copies (a fixed key is required);
    ``e_tilde_list``: one ``(2N(m+p),)`` bound vector per instance. ONE instance suffices when
    the input and output bound widths differ (they separate the rows, :func:`_select_split`);
    otherwise two or more with different states (Assum: multiple_MPC) are needed.
    ``m``, ``p`` follow from the box structure if omitted. The order is the minimal one the data
    show (:func:`~.identification.realise`: the Hankel singular values above the rounding bound,
    the next one at the rounding level, else "order_identifiable"); ``n`` (side information:
    the state order) only confirms it below Lemma 1's horizon (lem:G_known: ``N ≥ 2n+1``), and a
    smaller minimal order is detected and reported (``order_detected``, ``order_given``), a
    larger one refused ("order_consistent").
    ``sign_reference``: optional spectrum (e.g. from the Theorem 6 attack,
    thrm:iden_R_r_P_with_F) used to resolve the global sign; otherwise it is reported as
    ambiguous.

    Estimates: ``eigenvalues`` (n,), ``eigenvalues_flipped`` (= −eigenvalues, equally
    consistent), ``markov`` (N, p, m) in the recovered labels, ``A``, ``B``, ``C`` (a
    realisation up to similarity), ``input_rows`` (the rows of G̃ read as input constraints),
    ``key_R`` (the key R up to ``I_N ⊗ S_u``, S_u a signed
    permutation, and the global sign), ``G`` (``G̃ key_R⁻¹ = P G (I_N ⊗ S_u)``: the plain
    constraint matrix, rows still permuted), ``u_range`` (m,) and ``y_range`` (p,) (the bound
    widths ``u_max − u_min``, ``y_max − y_min``, labels as recovered) and, if ``H_tilde``
    (``R̃ᵀHR``, shape ``(Nm, Nm)``) is given, ``H`` (the plain Hessian of eq:LQ_merged up to
    the same relabelling): the transformation is removed, and Theorem 3 (thrm:GWOx0HFx0)
    applies as without it once the offset r is handled.
    Plants with vanishing leading Markov parameters (``CB = 0``, per output channel in MIMO)
    are handled by dropping the zero rows of G̃ (step 0): diagnostics ``dropped_zero_rows``,
    ``relative_degree`` (per output label), ``unlabelled_input_steps`` (the last
    ``d_min − 1`` input steps reach no kept row: their columns of ``key_R`` carry arbitrary
    labels). Every answer carries ``verification_residual`` and ``verification_bound``
    (step 5). Raises ``AttackRefused`` naming the failed condition (among them
    "relative_degree_identifiable": no output row left, or relative degrees that differ by
    N − 1 or more; "data_reproduced": the a-posteriori check failed); ``ExactSpectrumError``
    for malformed input.
    """
    if n is not None and n < 1:
        raise ExactSpectrumError(f"state order n must be >= 1, got {n}")
    G0 = fixed_structure(G_tilde)
    m_, p_ = box_dimensions(G0.shape, N, m, p)
    E = as_instances(e_tilde_list, G0.shape[0])
    diag: dict[str, object] = {"instances": E.shape[1], "N": N, "m": m_, "p": p_,
                               "scale_G": float(np.abs(G0).max())}

    # Step 0: rows that carry no decision variable (zero output rows of a vanishing leading
    # Markov parameter, CB = 0) hold no information about R: drop them and their bounds.
    null = null_rows(G0)
    dropped = int(null.sum()) // 2
    if null.sum() % 2:
        raise AttackRefused("rows_paired", f"{int(null.sum())} zero constraint rows: they must come in ± pairs")
    if dropped >= N * p_:
        raise AttackRefused("relative_degree_identifiable",
                            f"every output row of G̃ is zero (relative degree > N = {N}): no Markov parameter")
    Gk, Ek = G0[~null], E[~null]
    diag["dropped_zero_rows"] = int(null.sum())
    # Step 1: ± pairs, then input pairs vs output pairs (bound widths, else bound variation).
    # Negating a row of G before multiplying by R is exact in floating point, so true pairs
    # match to the rounding of a length-Nm dot product; SAFETY·Nm·eps bounds it generously.
    pairs = pair_rows(Gk, Ek, rtol=SAFETY * G0.shape[1] * EPS, e_tol=bound_rounding(Ek))
    ident, sep = _select_split(Gk, Ek, pairs, N, m_, p_, n, dropped)
    pre: dict[str, bool] = {"rows_paired": True, "rows_separable": True, **ident.pre}
    diag.update(sep)
    diag.update(ident.diag)
    markov, hk, eig, split = ident.markov, ident.hk, ident.eig, ident.split

    eig, markov, hk, sign_resolved = resolve_sign(eig, markov, hk, split, N, sign_reference)
    diag.update({"order": hk.n, "hankel_gap": hk.gap, "hankel_shift_residual": hk.shift_residual,
                 "hankel_tail_rel": ident.hankel_tail, "global_sign_resolved": sign_resolved})

    key_R, u_range, y_range = relabel(ident, Ek, N)
    estimates: dict[str, Any] = {
        "eigenvalues": eig, "eigenvalues_flipped": -eig, "markov": markov, "A": hk.A, "B": hk.B, "C": hk.C,
        "key_R": key_R, "G": np.linalg.solve(key_R.T, G0.T).T, "u_range": u_range, "y_range": y_range,
        # rows of G̃ read as input constraints (both rows of each pair): their bounds must not vary
        # between instances of the key, which lets a later instance check the split (eavesdropper)
        "input_rows": np.sort(np.flatnonzero(~null)[ident.in_pairs.ravel()])}
    if H_tilde is not None:
        Ht = np.asarray(H_tilde, dtype=np.float64)
        if Ht.shape != (N * m_, N * m_):
            raise ExactSpectrumError(f"H̃ must have shape {(N * m_, N * m_)}, got {Ht.shape}")
        K_inv = np.linalg.inv(key_R)
        estimates["H"] = K_inv.T @ Ht @ K_inv
    return AttackResult(
        name="exact_spectrum",
        estimates=estimates,
        diagnostics=diag,
        preconditions=pre,
    )
