"""QP back-ends of the cloud behind one registry: name → :class:`~mpc_privacy_cloud.qp.base.BackendInfo`.

Every back-end implements :class:`~mpc_privacy_cloud.qp.base.QPBackend` (the contract of
:mod:`mpc_privacy_cloud.qp.base`): built once per structure ``(H, G)`` and updated in place per
instance, ``solve(q, b)`` returns a :class:`QPResult` with a :class:`QPStatus`. Registered:

* ``"clarabel"`` (interior point, any convex ``H``; the cloud's default),
* ``"daqp"`` (dual active set, needs ``H ≻ 0``; the cloud's second back-end),
* ``"osqp"`` (ADMM; optional, ``requirements/bench.txt``: the bench's peer, not offered by the cloud).

Callers build solvers only through :func:`make_qp_solver` and ask the registry what exists
(:func:`backends`, :func:`available`, :func:`backend_info`). To add a back-end: write
``qp/<name>_backend.py`` with a class that satisfies the protocol (copy ``daqp_backend.py``: it
takes ``H`` through :func:`~mpc_privacy_cloud.qp.base.check_hessian` and uses the shared helpers of
:mod:`~mpc_privacy_cloud.qp.base`), add its :class:`BackendInfo` to the registration below, and add
its name to ``test_registry_lists_the_three_back_ends_and_the_cloud_offers_two`` in
``test/cloud/test_qp_base.py``; every other test there runs on each registered back-end.
"""

from __future__ import annotations

import inspect
from typing import Any

import scipy.sparse as sp
from numpy.typing import ArrayLike

from mpc_privacy_cloud.errors import BackendUnavailableError, HessianError, QPError, QPInputError, UnknownBackendError
from mpc_privacy_cloud.qp.base import DEFAULT_EPS, BackendInfo, CheckedHessian, QPBackend, check_hessian
from mpc_privacy_cloud.qp.clarabel_backend import ClarabelQPSolver, solve_qp
from mpc_privacy_cloud.qp.daqp_backend import DaqpQPSolver
from mpc_privacy_cloud.qp.osqp_backend import OsqpQPSolver, osqp_available
from mpc_privacy_cloud.qp.result import QPResult, QPStatus

__all__ = [
    "DEFAULT_EPS",
    "OPTIONAL_QP_BACKENDS",
    "QP_BACKENDS",
    "BackendInfo",
    "BackendUnavailableError",
    "CheckedHessian",
    "ClarabelQPSolver",
    "DaqpQPSolver",
    "HessianError",
    "OsqpQPSolver",
    "QPBackend",
    "QPError",
    "QPInputError",
    "QPResult",
    "QPSolver",
    "QPStatus",
    "UnknownBackendError",
    "available",
    "available_qp_backends",
    "backend_info",
    "backends",
    "check_hessian",
    "make_qp_solver",
    "osqp_available",
    "register_backend",
    "solve_qp",
]

_REGISTRY: dict[str, BackendInfo] = {}

#: Any solver object of the registered back-ends (kept for type hints written before the protocol).
QPSolver = QPBackend


def register_backend(info: BackendInfo) -> None:
    """Add a back-end to the registry (registration order is the order of :func:`backends`).

    Raises
    ------
    QPError
        A back-end of that name is already registered.
    """
    if info.name in _REGISTRY:
        raise QPError(f"QP back-end {info.name!r} is already registered")
    _REGISTRY[info.name] = info


def backends() -> tuple[str, ...]:
    """Names of every registered back-end, installed or not, in registration order."""
    return tuple(_REGISTRY)


def available() -> tuple[str, ...]:
    """Names of the registered back-ends whose package is importable here."""
    return tuple(name for name, info in _REGISTRY.items() if info.available)


def backend_info(name: str) -> BackendInfo:
    """The registry entry of back-end ``name``.

    Raises
    ------
    UnknownBackendError
        ``name`` is not registered.
    """
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownBackendError(f"unknown QP back-end {name!r}; known: {', '.join(_REGISTRY)}") from None


def make_qp_solver(backend: str, H: ArrayLike | sp.spmatrix | CheckedHessian, G: ArrayLike | sp.spmatrix,
                   **opts: Any) -> QPBackend:
    """A solver of back-end ``backend`` for ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` (eq:LQ_merged, eq:comp_trans).

    Parameters
    ----------
    backend:
        A registered name (:func:`backends`).
    H:
        The Hessian, or a :class:`CheckedHessian` from :func:`check_hessian` (then it is not
        checked, i.e. not eigendecomposed, again).
    G:
        The constraint matrix ``(nc, nv)``.
    **opts:
        ``eps`` (default :data:`DEFAULT_EPS`), ``max_iter``, ``time_limit`` and the back-end's own
        options (Clarabel ``direct_solve_method``, ``A_eq``; OSQP ``polish``); the defaults are
        ``backend_info(backend).defaults``.

    Returns
    -------
    QPBackend
        The solver object.

    Raises
    ------
    UnknownBackendError
        ``backend`` is not registered (a ``ValueError``).
    BackendUnavailableError
        It is registered but its package is not installed (a ``ModuleNotFoundError``).
    QPInputError
        Data the back-end refuses (:class:`HessianError` for ``H``; DAQP: a singular ``H``).
    """
    info = backend_info(backend)
    if not info.available:
        raise BackendUnavailableError(
            f"the optional QP back-end {backend!r} is not installed ({info.module}; requirements/bench.txt)")
    return info.factory(check_hessian(H), G, **opts)


def _defaults(factory: Any) -> dict[str, object]:
    """The keyword options of a back-end's constructor with their defaults (read, not repeated)."""
    return {name: p.default for name, p in inspect.signature(factory).parameters.items()
            if p.kind is inspect.Parameter.KEYWORD_ONLY}


for _info in (
    BackendInfo("clarabel", ClarabelQPSolver, "clarabel", cloud=True, equalities=True,
                defaults=_defaults(ClarabelQPSolver),
                description="interior point (Clarabel), any convex H; the cloud's default"),
    BackendInfo("daqp", DaqpQPSolver, "daqp", cloud=True, needs_definite=True, defaults=_defaults(DaqpQPSolver),
                description="dual active set (DAQP), needs H positive definite; exact on its active set"),
    BackendInfo("osqp", OsqpQPSolver, "osqp", cloud=False, defaults=_defaults(OsqpQPSolver),
                description="ADMM with polishing (OSQP); optional, the bench's peer"),
):
    register_backend(_info)
del _info

#: Back-ends the cloud offers (its ``solver`` parameter, ``mpc-privacy session --solver``; the first is the default).
QP_BACKENDS: tuple[str, ...] = tuple(name for name in backends() if backend_info(name).cloud)
#: Registered back-ends the cloud does not offer (built by :func:`make_qp_solver` when installed: the bench's peers).
OPTIONAL_QP_BACKENDS: tuple[str, ...] = tuple(name for name in backends() if not backend_info(name).cloud)


def available_qp_backends() -> tuple[str, ...]:
    """Every back-end :func:`make_qp_solver` can build here (same as :func:`available`)."""
    return available()
