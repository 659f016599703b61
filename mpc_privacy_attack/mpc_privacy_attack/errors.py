"""The attack package's errors, all derived from the project's root :class:`~mpc_privacy_cloud.errors.MpcPrivacyError`.

Callers catch these (or :class:`AttackError`, or the root); a ``ValueError`` that numpy raises
for a shape slip inside an attack is a bug and propagates instead of becoming a refusal. Errors
about bad values keep ``ValueError`` as a second base (and the others ``RuntimeError``), so code
written against the built-in classes keeps working. No message ever carries key material.

Hierarchy (the classes defined elsewhere are re-based on :class:`AttackError` where they live)::

    MpcPrivacyError (mpc_privacy_cloud.errors)
    └── AttackError
        ├── AttackRefused                       an attack's precondition failed (attacks.result)
        ├── AttackInputError (ValueError)       malformed input to an attack (shapes, non-finite data)
        │   └── ExactSpectrumError                  ... of the exact-spectrum attack (attacks.exact_common)
        │       └── ScaledExactSpectrumError            its row-scaled variant (attacks.exact_spectrum_scaled)
        ├── BagError (RuntimeError)             a bag cannot be written or read (bag)
        └── the studies' errors, re-based where they live: BenchError (studies.bench.config),
            FiguresError (studies.figures), PlotError (studies.plots), RekeyStudyError
            (studies.rekey), StudyError and PlantClassError (studies.study, studies.plant_classes)
"""

from __future__ import annotations

from mpc_privacy_cloud.errors import MpcPrivacyError

__all__ = ["AttackError", "AttackInputError", "AttackRefused", "BagError"]


class AttackError(MpcPrivacyError):
    """Root of the attack package's errors (attacks, eavesdropper, bags, studies)."""


class AttackRefused(AttackError):  # noqa: N818 (name fixed by the shared API contract)
    """An attack's precondition failed; ``.condition`` names it (e.g. ``"N >= 2n+1"``).

    The message says what failed and why; it never contains matrix data.
    """

    def __init__(self, condition: str, reason: str) -> None:
        super().__init__(f"attack refused: precondition '{condition}' failed: {reason}")
        self.condition = condition
        self.reason = reason


class AttackInputError(AttackError, ValueError):
    """Malformed input to an attack (shapes, non-finite data): the caller's data, not a precondition.

    An eavesdropper that feeds attacks with what it saw catches this (and :class:`AttackRefused`);
    a numpy ``ValueError`` from inside an attack is then a bug and propagates.
    """


class BagError(AttackError, RuntimeError):
    """A bag cannot be written or read; the text says which bag and why."""
