"""Shared pieces of the exact attacks on (R, r, P) and (D, R, r, P): rounding constants and input checks.

The cloud's data of eq:gen_trans_param are ``G̃ = PGR`` (or ``DPGR``) with ``2N(m+p)`` rows and
``Nm`` columns and one bound vector ``ẽ_i`` per instance. :func:`fixed_structure`,
:func:`as_instances` and :func:`box_dimensions` turn them into arrays and check their shapes;
``EPS``/``SAFETY`` are the rounding scale and safety factor every threshold of
:mod:`.row_pairing`, :mod:`.toeplitz` and :mod:`.identification` is derived from.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_attack.errors import AttackInputError

from .result import AttackRefused

Array = NDArray[np.float64]


EPS = float(np.finfo(np.float64).eps)


#: Safety factor on rounding estimates: a few orders of magnitude above the first-order
#: forward-error bound, far below any structural (non-zero) entry of a well-posed model.
SAFETY = 1e3


#: Largest beam of alignment hypotheses kept before the alignment is declared non-unique.
MAX_BEAM = 256


#: Largest signed-permutation group enumerated (2^q q! for q = 5 is 3840).
MAX_LABELS = 5


class ExactSpectrumError(AttackInputError):
    """Malformed input to the exact-spectrum attack (shapes, non-finite data)."""


def as_instances(e_tilde_list: Sequence[object], c: int) -> Array:
    """Stack one bound vector ``ẽ_i`` (c,) per instance into ``(c, I)``, checking sizes."""
    cols = []
    for i, e in enumerate(e_tilde_list):
        v = np.asarray(e, dtype=np.float64).reshape(-1)
        if v.size != c:
            raise ExactSpectrumError(f"instance {i}: bound vector has {v.size} entries, G̃ has {c} rows")
        cols.append(v)
    if not cols:
        raise ExactSpectrumError("no instances given")
    E = np.column_stack(cols)
    if not np.all(np.isfinite(E)):
        raise ExactSpectrumError("bound vectors contain non-finite entries")
    return E


def fixed_structure(G_tilde: object) -> Array:
    """One G̃ from a matrix or a list of per-instance matrices (which must be identical)."""
    if isinstance(G_tilde, (list, tuple)):
        mats = [np.asarray(g, dtype=np.float64) for g in G_tilde]
        if not mats:
            raise ExactSpectrumError("no constraint matrix given")
        G0 = mats[0]
        for g in mats[1:]:
            if g.shape != G0.shape or not np.array_equal(g, G0):
                raise AttackRefused("fixed_key",
                                    "the constraint matrix changes between instances (key changed)")
    else:
        G0 = np.asarray(G_tilde, dtype=np.float64)
    if G0.ndim != 2:
        raise ExactSpectrumError(f"G̃ must be a matrix, got shape {G0.shape}")
    if not np.all(np.isfinite(G0)):
        raise ExactSpectrumError("G̃ contains non-finite entries")
    return G0


def box_dimensions(shape: tuple[int, int], N: int, m: int | None, p: int | None) -> tuple[int, int]:
    """m, p from the box structure: G̃ has 2N(m+p) rows and Nm columns."""
    c, cols = shape
    if N < 1:
        raise ExactSpectrumError(f"horizon N must be >= 1, got {N}")
    if cols % N:
        raise ExactSpectrumError(f"G̃ has {cols} columns, not a multiple of N = {N}")
    m_ = cols // N
    if m is not None and m != m_:
        raise ExactSpectrumError(f"m = {m} does not match G̃ with {cols} columns and N = {N}")
    if c % (2 * N):
        raise ExactSpectrumError(f"G̃ has {c} rows, not 2N(m+p) for N = {N}")
    p_ = c // (2 * N) - m_
    if p is not None and p != p_:
        raise ExactSpectrumError(f"p = {p} does not match G̃ with {c} rows (2N(m+p))")
    if m_ < 1 or p_ < 1:
        raise ExactSpectrumError(f"box structure gives m = {m_}, p = {p_}; both must be >= 1")
    return m_, p_
