"""The simulated plant, without ROS: x⁺ = A x + B (u + d_k), y = C x (eq:lin_sys with the
input disturbance of the scenario, Section 6).

The plant is the last line of defence: :meth:`PlantSimulator.admissible` refuses any input that is
not finite, has the wrong size or leaves the box [u_min, u_max], and :meth:`PlantSimulator.hold_input`
gives the safe input it applies instead (the last applied input, projected into the box).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_plant.models import PlantModel

Array = NDArray[np.float64]

#: Inputs may exceed a bound by this much (absolute, in input units) and are then clipped:
#: the proxy's recovered inputs carry rounding of ~1e-12 on bounds of order 1.
BOUND_SLACK = 1e-8


@dataclass
class PlantSimulator:
    """State of a simulated LTI plant; ``step(u)`` advances one sampling period."""

    model: PlantModel
    x: Array = field(init=False)
    k: int = field(init=False, default=0)
    last_input: Array = field(init=False)

    def __post_init__(self) -> None:
        self.x = np.array(self.model.x0, dtype=np.float64)
        self.last_input = np.clip(np.zeros(self.model.m), self.model.u_min, self.model.u_max)

    @property
    def y(self) -> Array:
        """Output ``y_k = C x_k``."""
        return self.model.C @ self.x

    def admissible(self, u: object) -> tuple[Array | None, str]:
        """``(u, "")`` if ``u`` may be applied (clipped within :data:`BOUND_SLACK`), else ``(None, why)``."""
        arr = np.asarray(u, dtype=np.float64).reshape(-1)
        if arr.size != self.model.m:
            return None, f"input has {arr.size} entries, expected {self.model.m}"
        if not np.isfinite(arr).all():
            return None, "input contains NaN or Inf"
        lo, hi = self.model.u_min, self.model.u_max
        if np.any(arr < lo - BOUND_SLACK) or np.any(arr > hi + BOUND_SLACK):
            return None, "input outside [u_min, u_max]"
        return np.clip(arr, lo, hi), ""

    def hold_input(self) -> Array:
        """The safe input used when no admissible input arrived: the last applied one, in the box."""
        return np.clip(self.last_input, self.model.u_min, self.model.u_max)

    def step(self, u: Array) -> None:
        """Apply the admissible input ``u`` for one period: ``x ← A x + B(u + d_k)``, ``k ← k + 1``."""
        arr, reason = self.admissible(u)
        if arr is None:
            raise ValueError(f"refusing to apply an inadmissible input: {reason}")
        d = self.model.disturbance(self.k)
        self.x = self.model.A @ self.x + self.model.B @ (arr + d)
        self.last_input = arr
        self.k += 1
