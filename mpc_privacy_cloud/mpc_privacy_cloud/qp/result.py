"""Result object of a QP solve: never a bare vector.

A :class:`QPResult` holds the primal solution ``x``, the inequality multipliers
``y`` (``y ≥ 0`` for ``Gx ≤ b``), a solver-independent :class:`QPStatus`, the
objective ``½xᵀHx + qᵀx``, the iteration count, the solve time and the KKT
residuals computed from the returned ``(x, y)`` themselves (not the solver's
scaled internal residuals), so that results of different back-ends compare.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.errors import QPInputError  # re-exported: its historical home

__all__ = ["QPInputError", "QPResult", "QPStatus"]


class QPStatus(Enum):
    """Outcome of a QP solve (a back-end's own status mapped onto these)."""

    SOLVED = "solved"
    ALMOST_SOLVED = "almost_solved"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    MAX_ITERATIONS = "max_iterations"
    MAX_TIME = "max_time"
    NUMERICAL_ERROR = "numerical_error"
    INVALID_INPUT = "invalid_input"

    @property
    def ok(self) -> bool:
        """True when the returned ``x`` is an (approximately) optimal solution."""
        return self in (QPStatus.SOLVED, QPStatus.ALMOST_SOLVED)


@dataclass(frozen=True)
class QPResult:
    """Solution of ``min ½xᵀHx + qᵀx  s.t.  Gx ≤ b``.

    Attributes
    ----------
    x:
        Primal solution, shape ``(nv,)`` (for an infeasible problem: the
        solver's last iterate, not a solution).
    y:
        Inequality multipliers, shape ``(nc,)``, ``y ≥ 0``.
    status:
        :class:`QPStatus`.
    objective:
        ``½xᵀHx + qᵀx`` at ``x`` (``nan`` for infeasible problems).
    iterations:
        Interior-point iterations used.
    solve_time:
        Wall time of the solve in seconds (as reported by the back-end).
    primal_residual:
        ``‖max(0, Gx − b)‖_∞`` (0 when there are no constraints).
    dual_residual:
        ``‖Hx + q + Gᵀy + A_eqᵀy_eq‖_∞``.
    y_eq:
        Multipliers of optional equality constraints ``A_eq x = b_eq``
        (shape ``(ne,)``, empty without them).

    The equality block is an extension used by the sparse MPC form
    (eq:classic_mpc_cons); the dense problem has inequalities only. For
    equality-constrained problems ``primal_residual`` also covers
    ``‖A_eq x − b_eq‖_∞``.
    """

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    status: QPStatus
    objective: float
    iterations: int
    solve_time: float
    primal_residual: float
    dual_residual: float
    y_eq: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    @property
    def ok(self) -> bool:
        """True for ``SOLVED`` and ``ALMOST_SOLVED`` (``x`` is usable as an optimum)."""
        return self.status.ok
