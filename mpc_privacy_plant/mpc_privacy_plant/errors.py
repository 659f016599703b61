"""The plant package's errors, all derived from the project's root :class:`~mpc_privacy_cloud.errors.MpcPrivacyError`.

Callers catch these (or :class:`PlantError`, or the root); a ``ValueError`` that numpy raises
for a shape slip inside a mechanism is a bug and propagates. Errors about bad values keep
``ValueError`` as a second base (and the others their historical built-in base), so code written
against the built-in classes keeps working. Messages never contain key values.

Hierarchy::

    MpcPrivacyError (mpc_privacy_cloud.errors)
    └── PlantError
        ├── MechanismError (ValueError)      unknown mechanism, options that do not apply (mechanisms)
        │   ├── DenseMechanismError               bad use of a dense mechanism (mechanisms.dense)
        │   ├── SeparateMechanismError            bad use of a separate-form mechanism (mechanisms.separate)
        │   └── UnknownInstanceError (KeyError)   recover() of an instance never issued / forgotten (mechanisms.epochs)
        ├── MechanismKeyError                key errors (mechanisms.keys)
        │   ├── KeyGenerationError                no admissible key could be drawn
        │   └── KeySerialisationError (TypeError) an attempt to pickle, copy or export a key
        ├── RefineError (ValueError)         malformed input to the proxy's polish (mechanisms.refine)
        ├── CertificateError (ValueError)    bad certifier set-up (certificate)
        ├── ModelFileError (ValueError)      a malformed model file (models)
        ├── ClosedLoopError (RuntimeError)   the closed loop cannot continue (closed_loop)
        ├── ReferenceSolveError (RuntimeError) the reference solves disagree (certificate_study)
        └── OverflowRiskError (ArithmeticError) an encrypted product could wrap around (encrypted.proxy)
"""

from __future__ import annotations

from mpc_privacy_cloud.errors import MpcPrivacyError

__all__ = [
    "CertificateError",
    "ClosedLoopError",
    "DenseMechanismError",
    "KeyGenerationError",
    "KeySerialisationError",
    "MechanismError",
    "MechanismKeyError",
    "ModelFileError",
    "OverflowRiskError",
    "PlantError",
    "ReferenceSolveError",
    "RefineError",
    "SeparateMechanismError",
    "UnknownInstanceError",
]


class PlantError(MpcPrivacyError):
    """Root of the plant package's errors (proxy, mechanisms, keys, models, closed loop)."""


class MechanismError(PlantError, ValueError):
    """Unknown mechanism name or options that do not apply to it (root of the mechanisms' errors)."""


class DenseMechanismError(MechanismError):
    """Bad use of a dense mechanism (shapes, options); messages never contain key values."""


class SeparateMechanismError(MechanismError):
    """Bad use of a separate-form mechanism; messages never contain key values."""


class UnknownInstanceError(MechanismError, KeyError):
    """``recover`` for an instance that was never issued or whose epoch has been forgotten."""


class MechanismKeyError(PlantError):
    """Base class of key errors (messages never contain key values)."""


class KeyGenerationError(MechanismKeyError):
    """No admissible key could be drawn (e.g. too many ill-conditioned draws)."""


class KeySerialisationError(MechanismKeyError, TypeError):
    """An attempt to pickle, copy or export a key object."""


class RefineError(PlantError, ValueError):
    """Malformed input to the polish (shapes, non-finite data)."""


class CertificateError(PlantError, ValueError):
    """Bad certifier set-up (shapes, a key of another size, ``H`` not positive definite)."""


class ModelFileError(PlantError, ValueError):
    """A model file (or model dictionary) is malformed; the message names the field."""


class ClosedLoopError(PlantError, RuntimeError):
    """The closed loop cannot continue (bad controller output or unrecoverable QP failure)."""


class ReferenceSolveError(PlantError, RuntimeError):
    """The two reference solves of the plain problem disagree (or one failed).

    ``mpc_privacy_plant.certificate_study.ReferenceError`` is this class (its historical name,
    which shadows a built-in).
    """


class OverflowRiskError(PlantError, ArithmeticError):
    """A product ``M̂ẑ + N̂x̂`` could reach ``n/2`` and wrap around modulo ``n`` (state too large)."""
