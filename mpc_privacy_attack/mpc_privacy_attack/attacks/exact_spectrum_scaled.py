"""Exact spectrum attack on the row-scaled defence ``G̃ = D P G R`` (mechanism ``affine_permuted_scaled``).

The proxy scales every constraint row by a secret ``d_i > 0``: ``G̃ = DPGR`` and
``ẽ_i = DP(W + Ox_i − Gr)`` (eq:gen_trans_param with ``D = diag(d)``). The rows are no longer
exact negatives and the pair sums ``ẽ_a + ẽ_b`` are no longer the box widths, so
:func:`~.exact_spectrum.exact_spectrum_attack` refuses ("rows_paired"). By Kerckhoffs the
cloud knows the scheme; the attack undoes ``D`` from the data:

1. **Normalise** each row and its bound by the row norm: ``ĝ_i = g̃_i/‖g̃_i‖``, ``ê_i = ẽ_i/‖g̃_i‖``.
   ``d_i`` cancels exactly: ``ĝ_i = g_{π(i)}R/‖g_{π(i)}R‖`` is a function of the plain row only.
2. **Pair** rows by anti-parallel direction (:func:`~.exact_spectrum.pair_rows`). When two plain
   rows are parallel (the tank: ``h(1) = CB`` is diagonal, so the time-1 output rows are parallel
   to the time-0 input rows), the true partner is the one whose normalised bound sum is constant
   across instances; with one instance such a pairing is ambiguous ("rows_paired").
3. **Rescale by the pair sum**: for a true pair ``(a, b)`` of ``±g``, ``ê_a + ê_b = w/‖gR‖`` with
   ``w`` the box width of the row's channel (eq:constraint_all_block_matrices), so dividing both
   rows and bounds by it gives ``±gR/w``: the plain rows scaled by a *time-invariant* per-channel
   factor. Without this step the per-row scalings would leave a one-parameter symmetry
   ``h(k) ↦ λᵏ h(k)`` (scalings ``λᵏ`` of the outputs of time ``k``, ``λ⁻ʲ`` of the inputs of
   time ``j``), i.e. spec(A) only up to a real factor; with it the remaining freedom is
   ``h(k) ↦ W_y⁻¹ h(k) W_u`` (``W_u``, ``W_y`` the width diagonals), which keeps spec(A).
4. The rescaled data ``(W⁻¹PGR, W⁻¹P(W + Ox_i − Gr))`` are an instance of eq:gen_trans_param
   for the system ``(A, B W_u, W_y⁻¹ C)`` with unit box widths, so the exact-spectrum attack
   applies. All widths now being 1, they no longer tell input from output rows: with ≥ 2
   instances the bound variation splits them (input rows have zero ``O``-rows).
5. With ONE instance (a key per instance), the split comes from the structure of G̃ alone
   (:func:`span_flag`, :func:`structural_split`): the rows of times ≤ t (inputs u_0 … u_{t−1},
   outputs y_1 … y_t; 𝓖 is block lower triangular) span exactly ``tm`` dimensions, so the nested
   spans ``S_1 ⊂ S_2 ⊂ …`` are found greedily (the first ``m`` rows whose span holds ``m + p``
   rows, then the same in the complement of ``S_t``), giving the groups ``{u_{t−1}, y_t}`` in
   time order. Which ``m`` rows of each group are inputs is decided by a beam over the
   ``C(m+p, m)`` choices per group, kept when the partial ``Ỹ R̂⁺`` aligns as block-Toeplitz
   (:func:`~.exact_spectrum.align_block_toeplitz`), and finally by the exactness of the
   realisation and the least order (as in the unscaled attack's width splits).

Rows that carry no decision variable (``CB = 0``: zero output rows of 𝓖) stay zero under any
``D``; they are dropped with their bounds before step 1 and the unscaled attack handles the
missing rows (its step 0). With one instance such plants are refused ("span_flag": the groups
``Γ_t`` no longer hold ``m + p`` rows); two instances break them.

So neither row scaling nor a fresh key per instance defends against this attack.
"""

from __future__ import annotations

from collections.abc import Sequence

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
from .exact_spectrum import exact_spectrum_attack
from .identification import Identification, choose_split, identify, relabel, resolve_sign
from .result import AttackRefused, AttackResult
from .row_pairing import null_rows, pair_rows
from .structural import span_flag, structural_split

__all__ = [
    "ScaledExactSpectrumError",
    "normalise_rows",
    "scaled_exact_spectrum_attack",
    "span_flag",
    "structural_split",
    "unscale_pairs",
]

class ScaledExactSpectrumError(ExactSpectrumError):
    """Malformed input to the row-scaled exact-spectrum attack (shapes, non-finite data)."""


def normalise_rows(G: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: ``(G/‖gᵢ‖, E/‖gᵢ‖)`` row-wise; ``G`` ``(c, Nm)``, ``E`` ``(c, I)``.

    Removes any positive row scaling ``D`` of ``G̃ = DPGR`` exactly (up to rounding). Raises
    ``AttackRefused`` ("rows_paired") if a row is zero (it has no direction to pair by).
    """
    norms = np.linalg.norm(G, axis=1)
    if np.any(norms == 0.0):
        raise AttackRefused("rows_paired", "a constraint row is zero")
    return G / norms[:, None], E / norms[:, None]


def _row_rounding(E: np.ndarray) -> np.ndarray:
    """Rounding scale of each row's normalised bounds ``E`` (``(c, I)``), shape ``(c,)``.

    As :func:`~.row_pairing.bound_rounding` (``SAFETY·c·eps·scale``), with the scale of the
    row itself, floored by the median scale over rows: a near-zero row of G̃ (a structural
    zero computed with rounding) has normalised bounds ~1/eps larger than the others, which
    must not loosen the tests of the others; the median floor keeps a margin for rows whose
    bound is small by cancellation.
    """
    scale = np.abs(E).max(axis=1)
    floor = float(np.median(scale)) if scale.size else 0.0
    return SAFETY * E.shape[0] * EPS * np.maximum(scale, max(floor, float(np.finfo(float).tiny)))


def unscale_pairs(G: np.ndarray, E: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3: divide both rows of each ``±`` pair, and their bounds, by the pair's bound sum.

    ``G`` ``(c, Nm)`` and ``E`` ``(c, I)`` are row-normalised, ``pairs`` ``(c/2, 2)``. For a true
    pair the sum ``ê_a + ê_b = w/‖gR‖`` (``w`` the channel's box width) is constant across
    instances, so the result is ``(W⁻¹PGR, W⁻¹P(W + Ox − Gr))`` with a time-invariant width
    diagonal ``W``. Returns ``(G_unit, E_unit, sums)``; raises ``AttackRefused``
    ("positive_widths") if a sum is not positive beyond rounding (no box of positive width).
    """
    sums = E[pairs[:, 0]].mean(axis=1) + E[pairs[:, 1]].mean(axis=1)
    # Rounding of each sum at the scale of its own two rows (a pair of near-zero rows, whose
    # normalised bounds are huge, must not loosen the test of the others): _row_rounding.
    own = np.maximum(_row_rounding(E)[pairs[:, 0]], _row_rounding(E)[pairs[:, 1]])
    if np.any(sums <= 2.0 * own):
        raise AttackRefused("positive_widths", "a ± row pair has a non-positive bound sum (zero-width box)")
    scale = np.empty(G.shape[0])
    scale[pairs[:, 0]] = sums
    scale[pairs[:, 1]] = sums
    return G / scale[:, None], E / scale[:, None], sums


def _one_instance_identification(G1: np.ndarray, pairs: NDArray[np.intp], N: int, m: int, p: int,
                                 n: int | None) -> Identification:
    """Steps 5a–5b and the final choice: exact realisation (residual within ``SAFETY`` of the
    best), then least order, which must be unique (else "rows_separable")."""
    V = G1[pairs[:, 0]]
    masks = structural_split(V, span_flag(V, N, m, p), m, p)
    found: list[Identification] = []
    for mask in masks:
        try:
            found.append(identify(G1, pairs, mask, N, m, p, n))
        except AttackRefused:
            continue
    return choose_split(found, "structural")


def scaled_exact_spectrum_attack(
    G_tilde: object,
    e_tilde_list: Sequence[object],
    *,
    m: int | None = None,
    p: int | None = None,
    N: int,
    n: int | None = None,
    sign_reference: ArrayLike | None = None,
) -> AttackResult:
    """Recover spec(A) (up to a global sign) from ``(G̃ = DPGR, ẽ_1 … ẽ_I)`` under secret row scalings.

    ``G_tilde``: ``(2N(m+p), Nm)`` (or identical per-instance copies); ``e_tilde_list``: one
    ``(2N(m+p),)`` bound vector per instance of a fixed key (Assum: multiple_MPC); ``n`` the state
    order for Ho–Kalman (Lemma 1, lem:G_known), ``sign_reference`` as in
    :func:`~.exact_spectrum.exact_spectrum_attack`. With ≥ 2 instances (different states) the
    row split uses bound variation; with one it uses the structure of G̃ (steps 5a–5b of the
    module docstring).

    Estimates: ``eigenvalues`` (n,), ``eigenvalues_flipped``; ``markov`` (N, p, m), equal to
    ``W_y⁻¹ h(k) W_u`` in the recovered labels (the box widths are hidden by the scaling);
    ``A``, ``B``, ``C`` a realisation of those; ``key_R``: the key ``R`` up to
    ``I_N ⊗ (W_u⁻¹ S_u)``, S_u a signed permutation. Diagnostics: those of the exact-spectrum
    attack on the unscaled data plus ``row_scale_spread`` (max/min of the row norms of G̃) and
    ``pair_sum_spread``. Raises ``AttackRefused`` naming the failed condition
    ("rows_paired", "positive_widths", "span_flag", "rows_separable", …); ``ScaledExactSpectrumError`` for
    malformed input.
    """
    try:
        G0 = fixed_structure(G_tilde)
        m_, p_ = box_dimensions(G0.shape, N, m, p)
        E = as_instances(e_tilde_list, G0.shape[0])
    except AttackRefused:
        raise
    except ExactSpectrumError as exc:
        raise ScaledExactSpectrumError(str(exc)) from None
    if n is not None and n < 1:
        raise ScaledExactSpectrumError(f"state order n must be >= 1, got {n}")
    norms = np.linalg.norm(G0, axis=1)
    # Rows that carry no decision variable (CB = 0: zero output rows of 𝓖) stay exactly zero
    # under any scaling D: drop them and their bounds (issue 12); the unscaled attack handles
    # the missing rows. Near-zero rows (a structural zero computed with rounding) are normalised
    # like the others and, after step 3, are again of rounding size: the unscaled attack drops them.
    zero = norms == 0.0
    keep = np.flatnonzero(~zero)
    Gn, En = normalise_rows(G0[keep], E[keep])
    # Normalisation costs a few roundings per entry; a true anti-parallel pair then matches to
    # the rounding of a length-Nm row, which SAFETY·Nm·eps bounds generously (as unscaled).
    pairs = pair_rows(Gn, En, rtol=SAFETY * G0.shape[1] * EPS, e_tol=_row_rounding(En))
    G1k, E1k, sums = unscale_pairs(Gn, En, pairs)
    G1 = np.zeros_like(G0)
    E1 = np.zeros_like(E)
    G1[keep], E1[keep] = G1k, E1k
    diag: dict[str, object] = {"row_scale_spread": float(norms[keep].max() / norms[keep].min()),
                               "pair_sum_spread": float(sums.max() / sums.min()), "rows_normalised": True}
    if E.shape[1] >= 2:
        inner = exact_spectrum_attack(G1, list(E1.T), m=m_, p=p_, N=N, n=n, sign_reference=sign_reference)
        names = ("eigenvalues", "eigenvalues_flipped", "markov", "A", "B", "C", "key_R", "input_rows")
        return AttackResult(
            name="scaled_exact_spectrum",
            estimates={k: inner.estimates[k] for k in names},
            diagnostics={**inner.diagnostics, **diag},
            preconditions={"rows_paired": True, "positive_widths": True, **inner.preconditions},
        )
    if zero.any() or null_rows(G1k).any():
        # The span flag needs every group {u_{t−1}, y_t} to have m + p rows (h(1) without zero rows).
        raise AttackRefused("span_flag", "zero output rows (a vanishing leading Markov parameter, CB = 0): "
                            "one instance cannot split the rows by structure; two or more can")
    G1 = G1k
    ident = _one_instance_identification(G1, pairs, N, m_, p_, n)
    eig, markov, hk = ident.eig, ident.markov, ident.hk
    eig, markov, hk, sign_resolved = resolve_sign(eig, markov, hk, ident.split, N, sign_reference)
    key_R, _, _ = relabel(ident, E1k, N)
    diag.update(ident.diag)
    diag.update({"instances": 1, "N": N, "m": m_, "p": p_, "separated_by": "structure:span_flag",
                 "order": hk.n, "hankel_gap": hk.gap, "hankel_shift_residual": hk.shift_residual,
                 "hankel_tail_rel": ident.hankel_tail, "global_sign_resolved": sign_resolved})
    return AttackResult(
        name="scaled_exact_spectrum",
        estimates={"eigenvalues": eig, "eigenvalues_flipped": -eig, "markov": markov, "A": hk.A, "B": hk.B,
                   "C": hk.C, "key_R": key_R, "input_rows": np.sort(keep[ident.in_pairs.ravel()])},
        diagnostics=diag,
        preconditions={"rows_paired": True, "positive_widths": True, "span_flag": True, **ident.pre},
    )
