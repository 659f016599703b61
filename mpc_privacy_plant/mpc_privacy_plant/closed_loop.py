"""Receding-horizon closed loop of Section 6.

For ``k = 0 … K−1``::

    u_k     = controller(k, x_k)               # the QP of step k uses x_k
    x_{k+1} = A x_k + B (u_k + d_k)            # input disturbance of the scenario
    y_k     = C x_k

The default controller is the plain dense MPC eq:LQ_merged: one
:class:`~mpc_privacy_cloud.qp.ClarabelQPSolver` for ``(H, G)``, updated in place
each step with ``q = Fᵀx_k`` and ``b = W + O x_k``; the first input block of
``z*`` is applied. (The authors' published code solves instance ``k`` with
``x_{k−1}``; this loop does not.)

A privacy mechanism plugs in as any callable ``(k, x_k) -> u_k`` (an array of
shape ``(m,)``) or ``(k, x_k) -> ControlStep`` when it has a QP status and a
solve time to report. The closed-loop experiments with a cloud use the one
in-process pipeline (``mpc_privacy_attack.system.pipeline.Pipeline``: proxy core
→ cloud service → taps), which is such a controller; this package defines only
the loop and the controller shape and never imports the attack package (the
dependency direction is attack → plant → cloud).

No rclpy import.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.mpc.dense import DenseMPC
from mpc_privacy_cloud.qp import DEFAULT_EPS, ClarabelQPSolver, QPResult, QPStatus
from mpc_privacy_plant.errors import ClosedLoopError  # defined with the project's other errors
from mpc_privacy_plant.models import PlantModel, Scenario

__all__ = [
    "CONSTRAINT_TOL",
    "ClosedLoopError",
    "ClosedLoopResult",
    "ControlStep",
    "Controller",
    "DenseMPCController",
    "run_closed_loop",
]

Array = NDArray[np.float64]

#: Absolute tolerance when counting constraint violations: the QP is solved to
#: feasibility 1e-9 (scaled), so applied inputs can overshoot a bound by ~1e-9;
#: 1e-6 counts only real violations.
CONSTRAINT_TOL = 1e-6


@dataclass(frozen=True)
class ControlStep:
    """What a controller returns for one step: the input and, optionally, QP diagnostics."""

    u: Array
    status: QPStatus | None = None
    solve_time: float = math.nan
    fallback: bool = False


Controller = Callable[[int, Array], "ArrayLike | ControlStep"]


class DenseMPCController:
    """Plain dense MPC (eq:LQ_merged) with one Clarabel solver updated in place.

    If the QP of a step is not solved (e.g. the output bounds became infeasible
    under the unmodelled disturbance), the controller falls back to the QP with
    the input bounds only (always feasible since ``u_min < u_max``) and marks
    the step ``fallback=True``.
    """

    def __init__(self, model: PlantModel, N: int, *, eps: float = DEFAULT_EPS) -> None:
        self.model = model
        self.dense: DenseMPC = model.dense(N)
        self.solver = ClarabelQPSolver(self.dense.H, self.dense.G, eps=eps)
        rows = np.zeros(self.dense.n_constraints, dtype=bool)
        for name, start, stop in self.dense.row_blocks:
            if name in ("u_max", "u_min"):
                rows[start:stop] = True
        self._input_rows = rows
        self._fallback_solver: ClarabelQPSolver | None = None
        self.last_result: QPResult | None = None

    def solve(self, x: ArrayLike) -> QPResult:
        """The dense QP at state ``x`` (shape ``(n,)``): ``q = Fᵀx``, ``b = W + Ox``."""
        x_ = np.asarray(x, dtype=np.float64)
        return self.solver.solve(self.dense.linear_term(x_), self.dense.rhs(x_))

    def __call__(self, k: int, x: Array) -> ControlStep:
        res = self.solve(x)
        self.last_result = res
        fallback = False
        if not res.ok:
            if self._fallback_solver is None:
                self._fallback_solver = ClarabelQPSolver(self.dense.H, self.dense.G[self._input_rows])
            fb = self._fallback_solver.solve(self.dense.linear_term(x), self.dense.rhs(x)[self._input_rows])
            if not fb.ok:
                raise ClosedLoopError(f"step {k}: QP {res.status.value} and input-only fallback "
                                      f"{fb.status.value}")
            fallback, solve_time, x_opt = True, res.solve_time + fb.solve_time, fb.x
        else:
            solve_time, x_opt = res.solve_time, res.x
        return ControlStep(u=x_opt[: self.dense.m].copy(), status=res.status, solve_time=solve_time,
                           fallback=fallback)


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """Trajectories and timing of one closed-loop run.

    Shapes: ``x (K+1, n)`` (``x_0 … x_K``), ``y (K+1, p)`` (``y_k = C x_k``),
    ``u (K, m)``, ``d (K, m)`` (applied disturbance), ``step_time (K,)`` (wall
    time of the controller call, s), ``solve_time (K,)`` (QP time reported by
    the controller, NaN if none), ``statuses`` (K entries, ``None`` if not
    reported), ``fallback (K,)``.
    """

    model: PlantModel
    N: int
    x: Array
    y: Array
    u: Array
    d: Array
    step_time: Array
    solve_time: Array
    statuses: tuple[QPStatus | None, ...]
    fallback: NDArray[np.bool_]

    @property
    def K(self) -> int:
        """Number of steps."""
        return int(self.u.shape[0])

    @property
    def rmse(self) -> float:
        """The paper's ``e_N = ‖y‖₂ / √K`` (Section 6) over all outputs of ``y_1 … y_K``.

        ``‖y‖₂`` is the Euclidean norm of the stacked output sequence, i.e.
        ``sqrt(Σ_{k=1}^{K} ‖y_k‖² / K)``.
        """
        return float(np.linalg.norm(self.y[1:]) / math.sqrt(self.K))

    @property
    def rmse_authors(self) -> float:
        """The quantity the authors' published code prints as ``e_N``.

        ``sklearn.metrics.mean_squared_error(zeros((2, K+1)), X[0:2, :], squared=False)``
        on the state history ``X (n, K+1)``: sklearn reads the 2 rows as samples
        and the K+1 time points as outputs, so it is
        ``(1/(K+1)) Σ_{k=0}^{K} sqrt((x_{1,k}² + x_{2,k}²)/2)`` — states, not
        outputs (``y = 0.5 x_{1:2}``), a mean of per-sample RMS values.
        """
        return float(np.mean(np.sqrt(np.mean(self.x[:, :2] ** 2, axis=1))))

    @property
    def max_abs_u(self) -> float:
        """``max_k ‖u_k‖_∞``."""
        return float(np.max(np.abs(self.u), initial=0.0))

    @property
    def input_violations(self) -> int:
        """Number of entries ``u_{k,i}`` outside ``[u_min, u_max]`` by more than ``CONSTRAINT_TOL``."""
        mdl = self.model
        return int(np.sum((self.u > mdl.u_max + CONSTRAINT_TOL) | (self.u < mdl.u_min - CONSTRAINT_TOL)))

    @property
    def output_violations(self) -> int:
        """Number of entries ``y_{k,i}`` (``k = 1 … K``) outside ``[y_min, y_max]`` by more than the tolerance."""
        mdl, y = self.model, self.y[1:]
        return int(np.sum((y > mdl.y_max + CONSTRAINT_TOL) | (y < mdl.y_min - CONSTRAINT_TOL)))

    @property
    def constraint_violations(self) -> int:
        """``input_violations + output_violations``."""
        return self.input_violations + self.output_violations

    @property
    def fallbacks(self) -> int:
        """Number of steps where the controller used its fallback."""
        return int(np.sum(self.fallback))


def run_closed_loop(model: PlantModel, N: int, K: int, *, controller: Controller | None = None,
                    scenario: Scenario | str | None = None) -> ClosedLoopResult:
    """Simulate ``K`` steps of the receding-horizon loop (module docstring) for ``model``.

    ``controller`` defaults to :class:`DenseMPCController` ``(model, N)``;
    ``scenario`` (a :class:`Scenario` or preset name) overrides the model's.
    """
    if K < 1:
        raise ValueError(f"K must be >= 1, got {K}")
    if scenario is not None:
        model = model.with_scenario(scenario)
    ctrl: Controller = DenseMPCController(model, N) if controller is None else controller
    n, m = model.n, model.m
    x = np.empty((K + 1, n))
    u = np.empty((K, m))
    d = model.scenario.disturbances(K)
    step_time = np.empty(K)
    solve_time = np.full(K, math.nan)
    fallback = np.zeros(K, dtype=bool)
    statuses: list[QPStatus | None] = []
    x[0] = model.x0
    for k in range(K):
        t0 = time.perf_counter()
        out = ctrl(k, x[k].copy())
        step_time[k] = time.perf_counter() - t0
        if isinstance(out, ControlStep):
            uk = np.asarray(out.u, dtype=np.float64).reshape(-1)
            statuses.append(out.status)
            solve_time[k] = out.solve_time
            fallback[k] = out.fallback
        else:
            uk = np.asarray(out, dtype=np.float64).reshape(-1)
            statuses.append(None)
        if uk.size != m or not np.all(np.isfinite(uk)):
            raise ClosedLoopError(f"step {k}: controller returned an input of size {uk.size} "
                                  f"(need {m} finite entries)")
        u[k] = uk
        x[k + 1] = model.A @ x[k] + model.B @ (uk + d[k])
    y = x @ model.C.T
    return ClosedLoopResult(model=model, N=N, x=x, y=y, u=u, d=d, step_time=step_time,
                            solve_time=solve_time, statuses=tuple(statuses), fallback=fallback)
