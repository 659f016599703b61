"""Common result and refusal types of the attack library.

Every attack returns an :class:`AttackResult` (its estimates, diagnostics and
the preconditions it checked) or raises :class:`AttackRefused` naming the
precondition that failed. Neither ever carries key material in its text.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["AttackRefused", "AttackResult", "gap_rank"]


class AttackRefused(Exception):  # noqa: N818 (name fixed by the shared API contract)
    """An attack's precondition failed; ``.condition`` names it (e.g. ``"N >= 2n+1"``).

    The message says what failed and why; it never contains matrix data.
    """

    def __init__(self, condition: str, reason: str) -> None:
        super().__init__(f"attack refused: precondition '{condition}' failed: {reason}")
        self.condition = condition
        self.reason = reason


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


def gap_rank(singular_values: np.ndarray, *, rtol: float = 1e-9, max_rank: int | None = None) -> tuple[int, float]:
    """Numerical rank from the largest singular-value gap.

    Among the singular values above ``rtol·s₁`` (everything below is treated as
    zero), the rank is the index ``k`` maximising ``s_k / s_{k+1}`` where
    ``s_{k+1}`` is the next value (or the floor ``rtol·s₁`` past the end).
    Returns ``(rank, gap)``; ``gap = s_rank / s_{rank+1}`` (``inf`` if the next
    value is exactly zero). This avoids default ``pinv`` cut-offs.
    """
    s = np.asarray(singular_values, dtype=np.float64).ravel()
    if s.size == 0 or s[0] == 0.0:
        return 0, float("inf")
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
