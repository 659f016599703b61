"""Plant models: the linearised quadruple tank of Section 6 and any discrete LTI plant.

A model is loaded from the YAML model-file format of ``design.md``::

    quadruple_tank: {A1: 28, …, Ts: 2}      # eq:Quad_tank_model, ZOH at Ts
    # or
    discrete: {A: [[…]], B: [[…]], C: [[…]], Ts: 1.0}
    cost:   {Q: [[…]], R: [[…]], P: [[…]]}  # defaults 2I, I, 0 (Section 6)
    bounds: {u_min: […], u_max: […], y_min: […], y_max: […]}
    scenario: authors | paper | {name, x0, disturbance: {start, amplitude, decay}}

(``cost`` defaults to ``Q = 2I, R = I, P = 0``; ``bounds`` default to those of
Section 6 for the quadruple tank and to "unbounded" for a ``discrete:`` plant;
``scenario`` defaults to the ``authors`` preset) and validated on load
(:class:`ModelFileError` names the field and the problem): shapes, finiteness,
controllability and observability (the paper's
standing assumption of Section 2), nonsingular ``A`` (Assumption "A_inv"),
symmetric ``Q ⪰ 0``, ``R ≻ 0``, ``P ⪰ 0`` and bounds with ``lo < hi``.

Scenario presets (Section 6 and the authors' published code):

* ``paper`` — plant at rest, ``d_k = [3, −3]ᵀ·0.99^(k−200)`` for ``k ≥ 200``;
* ``authors`` (default) — ``x₀ = [2, −2, −1, 2]``, the same ``d_k`` from ``k = 100``.

In both, ``d_k`` is an input disturbance: ``x⁺ = A x + B(u + d)``.

No rclpy import.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla
import yaml
from numpy.typing import NDArray

from mpc_privacy_cloud.mpc.dense import DenseMPC, build_dense_mpc
from mpc_privacy_cloud.mpc.lti import is_controllable, is_observable
from mpc_privacy_plant.errors import ModelFileError  # defined with the project's other errors

__all__ = [
    "DEFAULT_MODEL_FILE",
    "DEFAULT_SCENARIO",
    "QUADRUPLE_TANK_PARAMETERS",
    "SCENARIO_PRESETS",
    "ModelFileError",
    "PlantModel",
    "Scenario",
    "dump_model",
    "load_model",
    "model_from_dict",
    "model_to_dict",
    "quadruple_tank",
    "quadruple_tank_continuous",
    "random_stable_model",
    "scenario_preset",
]

Array = NDArray[np.float64]

DEFAULT_MODEL_FILE = Path(__file__).resolve().parent / "data" / "quadruple_tank.yaml"
DEFAULT_SCENARIO = "authors"

#: Physical parameters of eq:Quad_tank_model at the operating point of Section 6
#: (cross-sections cm², time constants s, pump constants, valve ratios, sensor gain).
QUADRUPLE_TANK_PARAMETERS: dict[str, float] = {
    "A1": 28.0, "A2": 32.0, "A3": 28.0, "A4": 32.0,
    "T1": 63.0, "T2": 91.0, "T3": 39.0, "T4": 56.0,
    "k1": 3.14, "k2": 3.29, "gamma1": 0.43, "gamma2": 0.34,
    "kc": 0.5,
}
QUADRUPLE_TANK_TS = 2.0

# Assumption "A_inv": A is declared singular when σ_min(A) ≤ 1e-10·max(1, σ_max(A)).
# ZOH discretisation gives A = exp(A_c Ts), whose σ_min is e^{−‖A_c‖Ts}; 1e-10
# flags only matrices that are singular to working precision (κ > 1e10).
_SINGULAR_RTOL = 1e-10
# Symmetry / definiteness of cost matrices read from a text file (values with
# a few significant digits): 1e-9 relative.
_COST_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class Scenario:
    """Initial state and input disturbance of a closed-loop run (Section 6).

    ``d_k = amplitude · decay^(k − start)`` for ``k ≥ start`` and 0 before;
    it enters through ``B``: ``x⁺ = A x + B(u + d)``. Shapes: ``x0 (n,)``,
    ``amplitude (m,)``.
    """

    name: str
    x0: Array
    disturbance_start: int
    disturbance_amplitude: Array
    disturbance_decay: float

    def disturbance(self, k: int) -> Array:
        """The input disturbance ``d_k`` (shape ``(m,)``)."""
        if k < self.disturbance_start:
            return np.zeros_like(self.disturbance_amplitude)
        return self.disturbance_amplitude * self.disturbance_decay ** (k - self.disturbance_start)

    def disturbances(self, K: int) -> Array:
        """``d_0 … d_{K−1}`` stacked, shape ``(K, m)`` (vectorised :meth:`disturbance`)."""
        k = np.arange(K)
        active = k >= self.disturbance_start
        steps = np.where(active, k - self.disturbance_start, 0)
        scale = np.where(active, self.disturbance_decay**steps, 0.0)
        return scale[:, None] * self.disturbance_amplitude[None, :]


def scenario_preset(name: str, n: int = 4, m: int = 2) -> Scenario:
    """The preset ``paper`` or ``authors`` for a plant with ``n`` states and ``m`` inputs.

    Both presets are defined for the quadruple tank (``n = 4``, ``m = 2``);
    ``paper`` (at rest) also fits any plant with two inputs.
    """
    if name not in SCENARIO_PRESETS:
        raise ModelFileError(f"scenario: unknown preset {name!r} (known: {', '.join(SCENARIO_PRESETS)})")
    preset = SCENARIO_PRESETS[name]
    x0 = np.zeros(n) if preset["x0"] is None else np.asarray(preset["x0"], dtype=np.float64)
    amp = np.asarray(preset["amplitude"], dtype=np.float64)
    if x0.size != n or amp.size != m:
        raise ModelFileError(
            f"scenario: preset {name!r} fits the quadruple tank ({x0.size} states, {amp.size} inputs), "
            f"not this plant ({n} states, {m} inputs); give scenario.x0 and scenario.disturbance"
        )
    return Scenario(name=name, x0=x0, disturbance_start=int(preset["start"]),
                    disturbance_amplitude=amp, disturbance_decay=float(preset["decay"]))


SCENARIO_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"x0": None, "start": 200, "amplitude": [3.0, -3.0], "decay": 0.99},
    "authors": {"x0": [2.0, -2.0, -1.0, 2.0], "start": 100, "amplitude": [3.0, -3.0], "decay": 0.99},
}


@dataclass(frozen=True, eq=False)
class PlantModel:
    """A discrete LTI plant ``x⁺ = Ax + B(u + d), y = Cx`` (eq:lin_sys) with its MPC data.

    Shapes: ``A (n, n)``, ``B (n, m)``, ``C (p, n)``, ``Q (n, n)``, ``R (m, m)``,
    ``P (n, n)`` (eq:LQR_cost), ``u_min/u_max (m,)``, ``y_min/y_max (p,)``
    (eq:classic_u_cons, eq:classic_y_cons; ±inf = unbounded), sampling period
    ``Ts`` in seconds, and the closed-loop :class:`Scenario`.
    """

    name: str
    A: Array
    B: Array
    C: Array
    Q: Array
    R: Array
    P: Array
    u_min: Array
    u_max: Array
    y_min: Array
    y_max: Array
    Ts: float
    scenario: Scenario
    continuous: tuple[Array, Array, Array] | None = field(default=None, repr=False, compare=False)

    @property
    def n(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Number of inputs."""
        return int(self.B.shape[1])

    @property
    def p(self) -> int:
        """Number of outputs."""
        return int(self.C.shape[0])

    @property
    def x0(self) -> Array:
        """Initial state of the scenario, shape ``(n,)``."""
        return self.scenario.x0

    def disturbance(self, k: int) -> Array:
        """Input disturbance ``d_k`` of the scenario, shape ``(m,)``."""
        return self.scenario.disturbance(k)

    def dense(self, N: int) -> DenseMPC:
        """The dense MPC problem eq:LQ_merged of horizon ``N`` for this model."""
        return build_dense_mpc(self.A, self.B, self.C, self.Q, self.R, self.P, N,
                               u_min=self.u_min, u_max=self.u_max, y_min=self.y_min, y_max=self.y_max)

    def with_scenario(self, scenario: Scenario | str) -> PlantModel:
        """A copy with another scenario (a :class:`Scenario` or a preset name)."""
        if isinstance(scenario, str):
            scenario = scenario_preset(scenario, self.n, self.m)
        return dataclasses.replace(self, scenario=scenario)


# --------------------------------------------------------------------------- quadruple tank


def quadruple_tank_continuous(**params: float) -> tuple[Array, Array, Array]:
    """Continuous-time linearised quadruple tank eq:Quad_tank_model.

    ``params`` override entries of :data:`QUADRUPLE_TANK_PARAMETERS` (unknown
    names raise :class:`ModelFileError`). Returns ``(A_c (4, 4), B_c (4, 2),
    C_c (2, 4))`` with ``y = k_c [x1, x2]``.
    """
    unknown = sorted(set(params) - set(QUADRUPLE_TANK_PARAMETERS))
    if unknown:
        raise ModelFileError(f"quadruple_tank: unknown parameter(s) {', '.join(unknown)}")
    v = {**QUADRUPLE_TANK_PARAMETERS, **params}
    for key, value in v.items():
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ModelFileError(f"quadruple_tank.{key}: must be a positive finite number, got {value!r}")
    for key in ("gamma1", "gamma2"):
        if not v[key] < 1:
            raise ModelFileError(f"quadruple_tank.{key}: valve ratio must lie in (0, 1), got {v[key]}")
    A1, A2, A3, A4 = v["A1"], v["A2"], v["A3"], v["A4"]
    T1, T2, T3, T4 = v["T1"], v["T2"], v["T3"], v["T4"]
    k1, k2, g1, g2, kc = v["k1"], v["k2"], v["gamma1"], v["gamma2"], v["kc"]
    Ac = np.array([
        [-1 / T1, 0.0, A3 / (A1 * T3), 0.0],
        [0.0, -1 / T2, 0.0, A4 / (A2 * T4)],
        [0.0, 0.0, -1 / T3, 0.0],
        [0.0, 0.0, 0.0, -1 / T4],
    ])
    Bc = np.array([
        [g1 * k1 / A1, 0.0],
        [0.0, g2 * k2 / A2],
        [0.0, (1 - g2) * k2 / A3],
        [(1 - g1) * k1 / A4, 0.0],
    ])
    Cc = np.array([[kc, 0.0, 0.0, 0.0], [0.0, kc, 0.0, 0.0]])
    return Ac, Bc, Cc


def _zoh(Ac: Array, Bc: Array, Cc: Array, Ts: float) -> tuple[Array, Array, Array]:
    """Zero-order-hold discretisation: ``expm([[Ac, Bc], [0, 0]]·Ts) = [[A, B], [0, I]]``, C unchanged.

    The same block exponential ``scipy.signal.cont2discrete(..., method="zoh")`` evaluates (a test
    compares the two); computed with ``scipy.linalg.expm`` here because importing scipy.signal
    costs 0.7 s of every node's start-up.
    """
    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = Ac, Bc
    E = sla.expm(M * Ts)
    return np.asarray(E[:n, :n]), np.asarray(E[:n, n:]), np.asarray(Cc, dtype=np.float64)


def quadruple_tank(*, Ts: float = QUADRUPLE_TANK_TS, scenario: str | Scenario = DEFAULT_SCENARIO,
                   **params: float) -> PlantModel:
    """The quadruple tank of Section 6: eq:Quad_tank_model discretised by ZOH at ``Ts``.

    ``params`` override the physical parameters; cost ``Q = 2I₄, R = I₂, P = 0``,
    bounds ``−1 ≤ u ≤ 1``, ``−2 ≤ y ≤ 2`` (Section 6).
    """
    data: dict[str, Any] = {"quadruple_tank": {**params, "Ts": Ts}}
    if isinstance(scenario, str):
        data["scenario"] = scenario
        return model_from_dict(data, name="quadruple_tank")
    return model_from_dict(data, name="quadruple_tank").with_scenario(scenario)


# --------------------------------------------------------------------------- validation helpers


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ModelFileError(f"{where}: must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ModelFileError(f"{where}: must be finite, got {value!r}")
    return float(value)


def _matrix(value: object, where: str) -> Array:
    if not isinstance(value, list | tuple | np.ndarray) or len(value) == 0:
        raise ModelFileError(f"{where}: must be a non-empty matrix given as a list of rows")
    rows = [r if isinstance(r, list | tuple | np.ndarray) else [r] for r in value]
    lengths = {len(r) for r in rows}
    if len(lengths) != 1 or 0 in lengths:
        raise ModelFileError(f"{where}: rows have different or zero lengths {sorted(lengths)}")
    try:
        out = np.array(rows, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{where}: entries must be numbers ({exc})") from None
    if not np.all(np.isfinite(out)):
        raise ModelFileError(f"{where}: contains non-finite entries (inf or nan)")
    return out


def _vector(value: object, size: int, where: str, *, allow_inf: bool = False) -> Array:
    if isinstance(value, int | float) and not isinstance(value, bool):
        value = [value] * size
    if not isinstance(value, list | tuple | np.ndarray):
        raise ModelFileError(f"{where}: must be a number or a list of {size} numbers, got {value!r}")
    try:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{where}: entries must be numbers ({exc})") from None
    if out.size != size:
        raise ModelFileError(f"{where}: must have {size} entries, got {out.size}")
    if np.isnan(out).any() or (not allow_inf and not np.all(np.isfinite(out))):
        raise ModelFileError(f"{where}: contains non-finite entries")
    return out


def _shape(M: Array, shape: tuple[int, int], where: str) -> None:
    if M.shape != shape:
        raise ModelFileError(f"{where}: must have shape {shape}, got {M.shape}")


def _mapping(value: object, where: str, allowed: set[str]) -> Mapping[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ModelFileError(f"{where}: must be a mapping, got {type(value).__name__}")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise ModelFileError(f"{where}: unknown key(s) {', '.join(map(str, unknown))} "
                             f"(allowed: {', '.join(sorted(allowed))})")
    return value


def _check_cost(M: Array, where: str, *, definite: bool) -> None:
    scale = max(1.0, float(np.abs(M).max()))
    if np.abs(M - M.T).max() > _COST_RTOL * scale:
        raise ModelFileError(f"{where}: must be symmetric")
    lam = float(np.linalg.eigvalsh(0.5 * (M + M.T))[0])
    if definite and lam <= _COST_RTOL * scale:
        raise ModelFileError(f"{where}: must be positive definite (smallest eigenvalue {lam:.3g})")
    if not definite and lam < -_COST_RTOL * scale:
        raise ModelFileError(f"{where}: must be positive semidefinite (smallest eigenvalue {lam:.3g})")


def _scenario(value: object, n: int, m: int) -> Scenario:
    if value is None:
        return scenario_preset(DEFAULT_SCENARIO, n, m)
    if isinstance(value, str):
        return scenario_preset(value, n, m)
    spec = _mapping(value, "scenario", {"name", "x0", "disturbance"})
    name = spec.get("name", "custom")
    if not isinstance(name, str):
        raise ModelFileError(f"scenario.name: must be a string, got {name!r}")
    x0 = _vector(spec.get("x0", 0.0), n, "scenario.x0")
    dist = _mapping(spec.get("disturbance"), "scenario.disturbance", {"start", "amplitude", "decay"})
    start = dist.get("start", 0)
    if isinstance(start, bool) or not isinstance(start, int) or start < 0:
        raise ModelFileError(f"scenario.disturbance.start: must be a non-negative integer, got {start!r}")
    amp = _vector(dist.get("amplitude", 0.0), m, "scenario.disturbance.amplitude")
    decay = _number(dist.get("decay", 1.0), "scenario.disturbance.decay")
    if decay < 0:
        raise ModelFileError(f"scenario.disturbance.decay: must be >= 0, got {decay}")
    return Scenario(name=name, x0=x0, disturbance_start=start, disturbance_amplitude=amp,
                    disturbance_decay=decay)


# --------------------------------------------------------------------------- loading


_TOP_KEYS = {"quadruple_tank", "discrete"}


def model_from_dict(data: object, *, name: str = "model", scenario: str | None = None) -> PlantModel:
    """Build and validate a :class:`PlantModel` from a parsed model file (see module docstring).

    ``scenario`` (a preset name) overrides the file's ``scenario`` entry.
    Raises :class:`ModelFileError` naming the offending field.
    """
    if not isinstance(data, Mapping):
        raise ModelFileError(f"model file must be a mapping at top level, got {type(data).__name__}")
    kinds = [k for k in _TOP_KEYS if k in data]
    if len(kinds) != 1:
        raise ModelFileError("model file must have exactly one of the keys 'quadruple_tank' or 'discrete'"
                             f" (found {sorted(kinds) or 'neither'})")
    continuous = None
    if kinds[0] == "quadruple_tank":
        qt = dict(_mapping(data["quadruple_tank"], "quadruple_tank", {*QUADRUPLE_TANK_PARAMETERS, "Ts"}))
        Ts = _number(qt.pop("Ts", QUADRUPLE_TANK_TS), "quadruple_tank.Ts")
        if Ts <= 0:
            raise ModelFileError(f"quadruple_tank.Ts: sampling period must be positive, got {Ts}")
        params = {k: _number(v, f"quadruple_tank.{k}") for k, v in qt.items()}
        continuous = quadruple_tank_continuous(**params)
        A, B, C = _zoh(*continuous, Ts)
        default_Q = 2.0 * np.eye(4)
    else:
        disc = _mapping(data["discrete"], "discrete", {"A", "B", "C", "Ts"})
        for key in ("A", "B", "C"):
            if key not in disc:
                raise ModelFileError(f"discrete.{key}: missing")
        A, B, C = (_matrix(disc[k], f"discrete.{k}") for k in ("A", "B", "C"))
        Ts = _number(disc.get("Ts", 1.0), "discrete.Ts")
        if Ts <= 0:
            raise ModelFileError(f"discrete.Ts: sampling period must be positive, got {Ts}")
        n = A.shape[0]
        _shape(A, (n, n), "discrete.A")
        if B.shape[0] != n:
            raise ModelFileError(f"discrete.B: must have {n} rows (the size of A), got shape {B.shape}")
        if C.shape[1] != n:
            raise ModelFileError(f"discrete.C: must have {n} columns (the size of A), got shape {C.shape}")
        default_Q = 2.0 * np.eye(n)
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    where = "quadruple_tank" if continuous is not None else "discrete"
    s = np.linalg.svd(A, compute_uv=False)
    if s[-1] <= _SINGULAR_RTOL * max(1.0, s[0]):
        raise ModelFileError(f"{where}.A: is singular (Assumption A_inv needs a nonsingular A; "
                             f"smallest singular value {s[-1]:.3g})")
    if not is_controllable(A, B):
        raise ModelFileError(f"{where}.B: the pair (A, B) is not controllable")
    if not is_observable(A, C):
        raise ModelFileError(f"{where}.C: the pair (A, C) is not observable")

    cost = _mapping(data.get("cost"), "cost", {"Q", "R", "P"})
    Q = _matrix(cost["Q"], "cost.Q") if "Q" in cost else default_Q
    R = _matrix(cost["R"], "cost.R") if "R" in cost else np.eye(m)
    P = _matrix(cost["P"], "cost.P") if "P" in cost else np.zeros((n, n))
    for label, M, shape, definite in (("cost.Q", Q, (n, n), False), ("cost.R", R, (m, m), True),
                                      ("cost.P", P, (n, n), False)):
        _shape(M, shape, label)
        _check_cost(M, label, definite=definite)

    bounds = _mapping(data.get("bounds"), "bounds", {"u_min", "u_max", "y_min", "y_max"})
    default_bounds = {"u_min": -1.0, "u_max": 1.0, "y_min": -2.0, "y_max": 2.0}
    if continuous is None:
        default_bounds = {k: math.copysign(math.inf, v) for k, v in default_bounds.items()}
    vec = {key: _vector(bounds.get(key, default_bounds[key]), m if key[0] == "u" else p,
                        f"bounds.{key}", allow_inf=True) for key in default_bounds}
    for lo, hi in (("u_min", "u_max"), ("y_min", "y_max")):
        bad = np.flatnonzero(~(vec[lo] < vec[hi]))
        if bad.size:
            raise ModelFileError(f"bounds.{lo}/{hi}: need {lo} < {hi}, violated at entries {bad.tolist()}")

    scen = scenario_preset(scenario, n, m) if scenario is not None else _scenario(data.get("scenario"), n, m)
    model_name = data.get("name", name)
    return PlantModel(name=str(model_name), A=A, B=B, C=C, Q=Q, R=R, P=P,
                      u_min=vec["u_min"], u_max=vec["u_max"], y_min=vec["y_min"], y_max=vec["y_max"],
                      Ts=Ts, scenario=scen, continuous=continuous)


def load_model(path: str | Path | None = None, *, scenario: str | None = None) -> PlantModel:
    """Load and validate a YAML model file (``None`` = the built-in quadruple tank).

    ``scenario`` (``"paper"`` or ``"authors"``) overrides the file's scenario.
    Raises :class:`ModelFileError` (file missing, not YAML, or invalid content;
    the message starts with the file name).
    """
    file = DEFAULT_MODEL_FILE if path is None else Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as exc:
        raise ModelFileError(f"{file}: cannot read model file ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ModelFileError(f"{file}: not valid YAML ({exc})") from None
    try:
        return model_from_dict(data, name=file.stem, scenario=scenario)
    except ModelFileError as exc:
        raise ModelFileError(f"{file}: {exc}") from None


def model_to_dict(model: PlantModel) -> dict[str, Any]:
    """The model as a ``discrete:`` model-file mapping (inverse of :func:`model_from_dict`)."""
    def bound(v: Array) -> list[float]:
        return [float(x) for x in v]

    sc = model.scenario
    return {
        "name": model.name,
        "discrete": {"A": model.A.tolist(), "B": model.B.tolist(), "C": model.C.tolist(), "Ts": model.Ts},
        "cost": {"Q": model.Q.tolist(), "R": model.R.tolist(), "P": model.P.tolist()},
        "bounds": {k: bound(getattr(model, k)) for k in ("u_min", "u_max", "y_min", "y_max")},
        "scenario": {"name": sc.name, "x0": sc.x0.tolist(),
                     "disturbance": {"start": sc.disturbance_start,
                                     "amplitude": sc.disturbance_amplitude.tolist(),
                                     "decay": sc.disturbance_decay}},
    }


def dump_model(model: PlantModel, path: str | Path) -> Path:
    """Write ``model`` as a YAML model file (``discrete:`` form, full precision); returns the path."""
    out = Path(path)
    out.write_text(yaml.safe_dump(model_to_dict(model), sort_keys=False), encoding="utf-8")
    return out


# --------------------------------------------------------------------------- random plants


def random_stable_model(n: int, m: int, p: int, *, rng: np.random.Generator,
                        radius: tuple[float, float] = (0.3, 0.95), max_tries: int = 100) -> PlantModel:
    """A random controllable, observable, Schur-stable plant with nonsingular ``A``.

    ``A = V Λ V⁻¹`` with eigenvalue moduli uniform in ``radius`` (complex pairs
    as 2×2 rotation blocks) and ``V`` of condition number ≤ 4; ``B (n, m)``,
    ``C (p, n)`` standard normal. Cost ``Q = I, R = I, P = 0``; bounds
    ``|u| ≤ 1``, ``|y| ≤ 5``; scenario: ``x0`` standard normal, no disturbance.
    """
    if min(n, m, p) < 1:
        raise ValueError(f"n, m, p must be >= 1, got {(n, m, p)}")
    lo, hi = radius
    if not 0 < lo <= hi < 1:
        raise ValueError(f"radius must satisfy 0 < lo <= hi < 1, got {radius}")
    for _ in range(max_tries):
        blocks = []
        k = 0
        while k < n:
            r = rng.uniform(lo, hi)
            if k + 1 < n and rng.random() < 0.5:
                th = rng.uniform(0.1, np.pi - 0.1)
                blocks.append(r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]))
                k += 2
            else:
                blocks.append(np.array([[r * rng.choice([-1.0, 1.0])]]))
                k += 1
        Lam = np.zeros((n, n))
        i = 0
        for b in blocks:
            Lam[i:i + b.shape[0], i:i + b.shape[0]] = b
            i += b.shape[0]
        U1, _ = np.linalg.qr(rng.standard_normal((n, n)))
        U2, _ = np.linalg.qr(rng.standard_normal((n, n)))
        V = U1 @ np.diag(rng.uniform(0.5, 2.0, n)) @ U2
        A = V @ Lam @ np.linalg.inv(V)
        B = rng.standard_normal((n, m))
        C = rng.standard_normal((p, n))
        if is_controllable(A, B, rtol=1e-4) and is_observable(A, C, rtol=1e-4):
            scen = Scenario(name="random", x0=rng.standard_normal(n), disturbance_start=0,
                            disturbance_amplitude=np.zeros(m), disturbance_decay=1.0)
            return PlantModel(name=f"random_n{n}_m{m}_p{p}", A=A, B=B, C=C, Q=np.eye(n), R=np.eye(m),
                              P=np.zeros((n, n)), u_min=-np.ones(m), u_max=np.ones(m),
                              y_min=-5.0 * np.ones(p), y_max=5.0 * np.ones(p), Ts=1.0, scenario=scen)
    raise RuntimeError(f"no controllable and observable random model found in {max_tries} tries")
