"""QP back-end of the cloud: a result object and a Clarabel solver updated in place.

``ClarabelQPSolver(H, G)`` builds the solver once for a problem structure and
``solve(q, b)`` updates only the data that change between MPC steps. ``DaqpQPSolver`` (dual active set, needs a
positive definite ``H``) is the second back-end; :func:`make_qp_solver` picks one by name.
"""

from typing import Any

from mpc_privacy_cloud.qp.clarabel_backend import ClarabelQPSolver, solve_qp
from mpc_privacy_cloud.qp.daqp_backend import DaqpQPSolver
from mpc_privacy_cloud.qp.result import QPInputError, QPResult, QPStatus

__all__ = ["QP_BACKENDS", "ClarabelQPSolver", "DaqpQPSolver", "QPInputError", "QPResult", "QPStatus",
           "make_qp_solver", "solve_qp"]

#: Back-end names accepted by :func:`make_qp_solver` (the first is the default).
QP_BACKENDS = ("clarabel", "daqp")


def make_qp_solver(backend: str, H: Any, G: Any, **opts: Any) -> ClarabelQPSolver | DaqpQPSolver:
    """A solver of back-end ``backend`` (:data:`QP_BACKENDS`) for ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b``.

    ``opts`` go to the back-end's constructor (``eps``, ``max_iter``, ``time_limit``; Clarabel also
    ``direct_solve_method``, ``A_eq``). Raises ValueError for an unknown back-end and
    :class:`QPInputError` for data the back-end refuses (DAQP: a singular ``H``).
    """
    if backend == "clarabel":
        return ClarabelQPSolver(H, G, **opts)
    if backend == "daqp":
        return DaqpQPSolver(H, G, **opts)
    raise ValueError(f"unknown QP back-end {backend!r}; known: {', '.join(QP_BACKENDS)}")
