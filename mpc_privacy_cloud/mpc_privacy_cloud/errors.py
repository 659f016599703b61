"""The project's errors: one root (:class:`MpcPrivacyError`) and the errors of the base layer.

Every error the project raises on purpose derives from :class:`MpcPrivacyError`, so a caller that
means "the project refused this" catches the root (or a subclass) and nothing else: a ``ValueError``
that numpy raises for a shape slip, an ``IndexError`` or a ``TypeError`` is a bug and propagates.
The plant and attack packages derive their own errors from the root in
``mpc_privacy_plant.errors`` and ``mpc_privacy_attack.errors`` (dependency direction: attack →
plant → cloud; this module imports nothing of the project).

Errors about bad values keep ``ValueError`` as a second base (and the others their historical
built-in base: ``ModuleNotFoundError``, ``KeyError`` …), so code written against the built-in
classes keeps working; new code catches the project classes.

Hierarchy of this module::

    MpcPrivacyError
    ├── QPError                      the QP layer (mpc_privacy_cloud.qp)
    │   ├── QPInputError (ValueError)      malformed QP data, options
    │   │   └── HessianError                  H not square/finite/symmetric/PSD (or not PD for DAQP)
    │   ├── UnknownBackendError (ValueError)   a back-end name that is not registered
    │   ├── BackendUnavailableError (ModuleNotFoundError)  registered, its package not installed
    │   └── CloudRefineError (ValueError)  the cloud's active-set refinement (qp.refine)
    ├── MPCError (ValueError)        the MPC builders (mpc.dense, mpc.sparse)
    │   ├── SeparateMPCError              the separate form's handshake / instance (mpc.separate)
    │   └── LTIError                      the LTI helpers (mpc.lti)
    ├── ProtocolError (ValueError)   protocol objects that do not fit together (protocol)
    ├── StructureError (ValueError)  a structure the cloud service cannot adopt (service)
    ├── CiphertextError (ValueError) a malformed ciphertext blob (encrypted)
    ├── MessageError (ValueError)    a malformed message field (ros.msg_convert)
    ├── ParameterError (ValueError)  a node parameter value (ros.params)
    ├── DomainError (ValueError)     a DDS domain id (ros.domains)
    └── ProfileError (ValueError)    a link profile (ros.transport; re-based where it lives)

``test/cloud/test_errors.py`` scans the three packages: every exception class they define must
derive from :class:`MpcPrivacyError`.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "BackendUnavailableError",
    "CiphertextError",
    "CloudRefineError",
    "DomainError",
    "HessianError",
    "LTIError",
    "MPCError",
    "MessageError",
    "MpcPrivacyError",
    "ParameterError",
    "ProtocolError",
    "QPError",
    "QPInputError",
    "SeparateMPCError",
    "StructureError",
    "UnknownBackendError",
]


class MpcPrivacyError(Exception):
    """Root of every error the project raises on purpose (catch this, never a bare ``ValueError``)."""


# -- the QP layer -----------------------------------------------------------------------------------
class QPError(MpcPrivacyError):
    """An error of the QP layer (back-ends, registry, refinement)."""


class QPInputError(QPError, ValueError):
    """The QP data or options handed to a solver are malformed (shapes, non-finite or non-convex data)."""


class HessianError(QPInputError):
    """The Hessian fails the one Hessian check (:func:`mpc_privacy_cloud.qp.base.check_hessian`).

    Not square, not finite, not symmetric, not positive semidefinite, or (for a back-end that needs
    it, DAQP) not positive definite.
    """


class UnknownBackendError(QPError, ValueError):
    """A QP back-end name that is not registered (:func:`mpc_privacy_cloud.qp.backends`)."""


class BackendUnavailableError(QPError, ModuleNotFoundError):
    """A registered QP back-end whose package is not installed here (e.g. OSQP outside ``make bench``)."""


class CloudRefineError(QPError, ValueError):
    """Malformed input to the refinement (shapes, non-finite structure, ``H̃`` not positive definite)."""


# -- MPC builders -----------------------------------------------------------------------------------
class MPCError(MpcPrivacyError, ValueError):
    """Malformed data of an MPC problem (model matrices, weights, bounds, horizon, state)."""


class SeparateMPCError(MPCError):
    """A malformed or unsolvable handshake / instance of the separate form."""


class LTIError(MPCError):
    """Malformed input to an LTI helper (shapes, non-finite entries)."""


# -- what crosses the wire, the cloud service ---------------------------------------------------------
class ProtocolError(MpcPrivacyError, ValueError):
    """Protocol objects that do not fit together (an instance of another key, missing data)."""


class StructureError(MpcPrivacyError, ValueError):
    """A QP structure cannot be used (non-square, asymmetric, indefinite, non-finite …)."""


class CiphertextError(MpcPrivacyError, ValueError):
    """A ciphertext blob is malformed (wrong length, out of range or not a unit mod n²)."""


# -- the ROS layer (raised by plain functions of mpc_privacy_cloud.ros) ------------------------------
class MessageError(MpcPrivacyError, ValueError):
    """A message field is malformed; the text names the field and the problem."""


class ParameterError(MpcPrivacyError, ValueError):
    """A parameter value a node cannot start with (or a change it refuses).

    ``str()`` is one line naming the parameter, the value and what is allowed, e.g.
    ``parameter 'mode' = 'fast' is invalid: must be one of 'lockstep', 'realtime'``.
    """

    def __init__(self, name: str, value: Any, allowed: str, *, node_name: str = "") -> None:
        self.name = name
        self.value = value
        self.allowed = allowed
        self.node_name = node_name
        super().__init__(f"parameter {name!r} = {value!r} is invalid: must be {allowed}")


class DomainError(MpcPrivacyError, ValueError):
    """A requested domain id is invalid, or no free domain is left."""
