"""Common result and refusal types of the attack library.

Every attack returns an :class:`AttackResult` (its estimates, diagnostics and
the preconditions it checked) or raises :class:`AttackRefused` naming the
precondition that failed. Neither ever carries key material in its text.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_privacy_attack.errors import AttackRefused  # defined with the project's other errors

__all__ = ["AttackRefused", "AttackResult", "gap_rank"]


@dataclass
class AttackResult:
    """Outcome of one attack.

    ``estimates`` maps names (``"A"``, ``"R"``, ``"eigenvalues"``, …) to arrays;
    ``diagnostics`` holds ranks, singular-value gaps and residuals;
    ``preconditions`` records each checked condition and whether it held.
    """

    name: str
    estimates: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    preconditions: dict[str, bool] = field(default_factory=dict)

    def __repr__(self) -> str:  # no matrices in the text
        keys = ", ".join(sorted(self.estimates))
        return f"AttackResult(name={self.name!r}, estimates=[{keys}], preconditions={self.preconditions})"

    __str__ = __repr__


def gap_rank(singular_values: np.ndarray, *, rtol: float = 1e-9, max_rank: int | None = None,
             noise: float | None = None, band: float = 1e3) -> tuple[int, float]:
    """Numerical rank of a matrix from its singular values (descending).

    Without ``noise``: the largest singular-value gap. Among the values above ``rtol·s₁``
    (everything below is treated as zero), the rank is the index ``k`` maximising
    ``s_k / s_{k+1}`` where ``s_{k+1}`` is the next value (or the floor ``rtol·s₁`` past the
    end). This avoids default ``pinv`` cut-offs but always answers, however small the gap.

    With ``noise`` (a *safe upper bound* on how far rounding moves any singular value; by Weyl's
    inequality ``|s_k − s_k^exact| ≤ ‖ΔX‖₂``, so a bound on the perturbation's norm will do):
    a value above ``noise`` cannot be rounding, so the rank is the number of values above it
    (capped by ``max_rank``). The next value must then be at the rounding level, at most
    ``noise / band``: ``band`` is the margin between the first-order rounding estimate and the
    safe bound (the attacks' ``SAFETY`` factor, 1e3). A value in ``(noise/band, noise]`` may be a
    weak mode (clustered or fast poles, a Jordan block, issue 16) or rounding; the data cannot
    tell, and ``AttackRefused("order_identifiable")`` is raised instead of guessing. The gap
    at the rank is then at least ``s_rank / (noise/band) ≥ band``.

    Returns ``(rank, gap)``; ``gap = s_rank / s_{rank+1}`` (``inf`` if the next value is exactly
    zero or absent).
    """
    s = np.asarray(singular_values, dtype=np.float64).ravel()
    if s.size == 0 or s[0] == 0.0:
        return 0, float("inf")
    if noise is not None:
        k = int(np.count_nonzero(s > noise))
        if max_rank is not None:
            k = min(k, max_rank)
        following = float(s[k]) if k < s.size else 0.0
        if k == 0:
            raise AttackRefused("order_identifiable", f"no singular value above the rounding bound "
                                f"{noise / s[0]:.1e} (relative to the largest)")
        if following > noise / band:
            raise AttackRefused(
                "order_identifiable",
                f"singular value {k + 1} ({following / s[0]:.1e} of the largest) lies between the rounding "
                f"level {noise / band / s[0]:.1e} and its bound {noise / s[0]:.1e}: weak mode or rounding")
        gap = float(s[k - 1] / following) if following > 0 else float("inf")
        return k, gap
    floor = rtol * s[0]
    padded = np.concatenate([s, [0.0]])
    if max_rank is not None:
        padded = padded[: max_rank + 1]
    nxt = np.maximum(padded[1:], floor)
    ratios = padded[:-1] / nxt
    ratios[padded[:-1] <= floor] = 0.0
    k = int(np.argmax(ratios)) + 1
    following = padded[k] if k < padded.size else 0.0
    gap = float(s[k - 1] / following) if following > 0 else float("inf")
    return k, gap
