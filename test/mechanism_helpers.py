"""Shared by the mechanism tests: the exact (certified) plain closed-loop controller."""

from __future__ import annotations

import numpy as np

from mpc_privacy_plant.closed_loop import ControlStep, DenseMPCController
from mpc_privacy_plant.mechanisms import KKTPolisher


class CertifiedPlain:
    """Plain dense MPC whose answer is polished and certified: the exact plain closed loop."""

    def __init__(self, model, N: int) -> None:
        self.model = model
        self.ctrl = DenseMPCController(model, N)
        self.pol = KKTPolisher(self.ctrl.dense.H, self.ctrl.dense.G)

    def __call__(self, k: int, x: np.ndarray) -> ControlStep:
        res = self.ctrl.solve(x)
        assert res.ok
        pr = self.pol.polish(res.x, self.ctrl.dense.linear_term(x), self.ctrl.dense.rhs(x))
        assert pr.refined
        return ControlStep(u=pr.z[:self.model.m], status=res.status, solve_time=res.solve_time)
