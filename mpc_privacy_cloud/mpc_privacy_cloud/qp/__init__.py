"""QP back-end of the cloud: a result object and a Clarabel solver updated in place.

``ClarabelQPSolver(H, G)`` builds the solver once for a problem structure and
``solve(q, b)`` updates only the data that change between MPC steps.
"""

from mpc_privacy_cloud.qp.clarabel_backend import ClarabelQPSolver, solve_qp
from mpc_privacy_cloud.qp.result import QPInputError, QPResult, QPStatus

__all__ = ["ClarabelQPSolver", "QPInputError", "QPResult", "QPStatus", "solve_qp"]
