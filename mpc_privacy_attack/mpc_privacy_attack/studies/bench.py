"""``mpc-privacy bench``: the performance figures of issue 8, every one measured side by side.

Sections (each a distribution or a ratio of variants timed in the same loop, so machine noise
cancels; absolute numbers on a shared 2-core machine are noisy, ratios much less so):

``cloud``
    Solve time (median, p95) of the plain QP eq:com_form_without_const and of the transformed QP
    eq:gen_trans_param (``affine_permuted``, the paper's keys) on the quadruple tank for each
    horizon ``N``, solved by the cloud's own solve path (:class:`CloudBackend`: the
    :class:`~mpc_privacy_cloud.service.CloudService` the cloud node builds, with its default
    settings) for ``--solver clarabel`` (direct solvers ``qdldl`` and ``faer``) and ``--solver daqp``
    (the cloud's ``DaqpQPSolver``), and by OSQP (ADMM at high accuracy, the optional back-end of
    :mod:`mpc_privacy_cloud.qp`) when installed. Every answer is
    mapped back (``z = Rζ* + r``, eq:zi_star_F) and compared with a certified reference (Clarabel
    at 1e-10 on the plain problem, then the proxy's active-set KKT polish). Ratios: transformed /
    plain per back-end (paired per instance) and Clarabel / DAQP.
``backend_choice``
    Whether DAQP may be the cloud's second back-end: it must solve every transformed instance and
    be no less accurate than Clarabel on them (worst error over all horizons, same reference).
``eavesdropper``
    Time of each incremental attack's live update (Theorem 3 stream on the plain mechanism,
    Theorem 5 stream on ``Fᵀx₀``, Theorem 6 stream and the one-shot exact-spectrum attack on the
    transformed stream) as a fraction of the cloud's Clarabel solve of the same instance.
``proxy``
    Time to build an instance, to map back an answer (with the KKT polish), to rekey, and the
    cloud's time to adopt a new structure; each also as a fraction of the cloud's solve.
``random_n``
    The same cloud / proxy / eavesdropper figures for random plants with ``n = 4 … 32`` at fixed
    ``N`` (the QP size ``Nm × 2N(m+p)`` does not grow with ``n``; the key-side work does).
``session``
    Per-step latency (state published → input applied) of a ROS 2 lockstep session against the
    same loop in-process (:class:`~mpc_privacy_plant.proxy_core.ProxyCore` +
    :class:`~mpc_privacy_cloud.service.CloudService`, same mechanism, seed and solver), run
    in-process → ROS → in-process; messages and bytes per step from the recorded bag; the
    in-process stage breakdown (instance, solve, map back) and the ROS overhead.
``memory``
    Peak resident memory (``VmHWM`` of a fresh child process) of a 500-step ROS session at
    N = 50 with recorder and eavesdropper, against a child that only imports the same modules and
    one that runs the same loop in-process.
``scaling``
    For every figure above, the growth exponent ``b`` of ``median ≈ a·Nᵇ`` (and ``a·nᵇ``) fitted by
    least squares on log-log data.

Optional peers (OSQP, ``requirements/bench.txt``): a missing peer is skipped and reported as such.
No rclpy import at module level (the session section imports it through the session runner).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from mpc_privacy_attack.attacks import AttackRefused, Theorem5Stream
from mpc_privacy_attack.eavesdropper_core import EXACT_SPECTRUM_INSTANCES, EavesdropperCore
from mpc_privacy_cloud.qp import OPTIONAL_QP_BACKENDS, ClarabelQPSolver, QPStatus, available_qp_backends, make_qp_solver
from mpc_privacy_cloud.ros.domains import resolve_domain_id
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.closed_loop import ControlStep, run_closed_loop
from mpc_privacy_plant.mechanisms.dense import DenseMechanism, QPStructure, relative_error
from mpc_privacy_plant.mechanisms.keys import DistributionName
from mpc_privacy_plant.mechanisms.refine import KKTPolisher
from mpc_privacy_plant.models import PlantModel, load_model, random_stable_model
from mpc_privacy_plant.proxy_core import SOURCE_MPC, ProxyCore

Array = NDArray[np.float64]

__all__ = ["BACKENDS", "BenchConfig", "BenchError", "format_table", "main", "peers_available", "run_bench"]

#: Back-ends compared on the cloud's QPs: the cloud's own (``--solver clarabel`` with either LDL
#: back-end, ``--solver daqp``: :class:`CloudBackend`) and the optional OSQP (:class:`PeerBackend`).
BACKENDS = ("clarabel_qdldl", "clarabel_faer", "daqp", "osqp")
#: The cloud's default back-end (CloudService: Clarabel, qdldl, eps 1e-9).
CLOUD_BACKEND = "clarabel_qdldl"
#: Tolerance of the reference solve; the KKT polish then makes it exact up to rounding.
REFERENCE_EPS = 1e-10
#: OSQP "high accuracy": absolute and relative tolerance 1e-9 (the cloud's eps) with solution polishing.
OSQP_EPS = 1e-9
PROBLEMS = ("plain", "transformed")


class BenchError(RuntimeError):
    """The bench cannot run (bad configuration, a child process failed)."""


@dataclass(frozen=True)
class BenchConfig:
    """Sizes of one bench run (:meth:`full` < 10 min on 2 shared cores, :meth:`quick` < 1 min).

    ``samples`` maps a horizon to the number of consecutive closed-loop instances timed there
    (fewer at long horizons, where a solve takes seconds); ``peer_samples`` caps how many of them
    every back-end solves (the rest only the cloud's Clarabel, which the proxy and the
    eavesdroppers need); horizons not listed there use all of them.
    """

    horizons: tuple[int, ...] = (5, 20, 50, 100, 200)
    samples: dict[int, int] = field(default_factory=lambda: {5: 40, 20: 40, 50: 24, 100: 12, 200: 10})
    peer_samples: dict[int, int] = field(default_factory=lambda: {200: 4})
    rekeys: dict[int, int] = field(default_factory=lambda: {5: 5, 20: 5, 50: 4, 100: 3, 200: 2})
    random_n: tuple[int, ...] = (4, 8, 16, 32)
    random_N: int = 20
    random_samples: int = 24
    random_m: int = 2
    random_p: int = 2
    session_horizons: tuple[int, ...] = (20, 50)
    session_steps: int = 150
    memory_horizon: int = 50
    memory_steps: int = 500
    memory_eavesdrop: bool = True
    mechanism: str = "affine_permuted"
    key_distribution: str = "paper"
    seed: int = 2026
    sections: tuple[str, ...] = ("cloud", "random_n", "session", "memory")

    @classmethod
    def full(cls) -> BenchConfig:
        """The configuration of ``mpc-privacy bench``."""
        return cls()

    @classmethod
    def quick(cls) -> BenchConfig:
        """A smoke-test configuration (tiny sizes, every section)."""
        return cls(horizons=(5, 10), samples={5: 6, 10: 6}, rekeys={5: 2, 10: 2}, random_n=(4, 6),
                   random_N=5, random_samples=6, session_horizons=(5,), session_steps=12,
                   memory_horizon=5, memory_steps=20)

    def samples_at(self, N: int) -> int:
        """Instances timed at horizon ``N`` (the entry of the nearest listed horizon at or below)."""
        keys = sorted(k for k in self.samples if k <= N) or sorted(self.samples)
        return int(self.samples[keys[-1]])

    def peer_samples_at(self, N: int) -> int:
        """Instances at horizon ``N`` solved by every back-end (the first ones of the stream)."""
        return min(self.samples_at(N), int(self.peer_samples.get(N, self.samples_at(N))))

    def rekeys_at(self, N: int) -> int:
        """Rekeys timed at horizon ``N``."""
        keys = sorted(k for k in self.rekeys if k <= N) or sorted(self.rekeys)
        return int(self.rekeys[keys[-1]])


# --------------------------------------------------------------------------- statistics


def _dist(seconds: Sequence[float], scale: float = 1e3) -> dict[str, float | int | None]:
    """``{median, p95, n}`` of ``seconds`` in milliseconds (``scale``); ``None`` when empty."""
    arr = np.asarray([s for s in seconds if math.isfinite(s)], dtype=np.float64) * scale
    if not arr.size:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)), "n": int(arr.size)}


def _ratio_dist(num: Sequence[float], den: Sequence[float]) -> dict[str, float | int | None]:
    """Distribution (median, p95) of the paired ratios ``num_i / den_i`` (same instance, same loop)."""
    pairs = [a / b for a, b in zip(num, den) if math.isfinite(a) and math.isfinite(b) and a > 0 and b > 0]
    return _dist(pairs, scale=1.0)


def _error_summary(errors: Sequence[float]) -> dict[str, float | None]:
    """``{median, max}`` of relative solution errors (NaN = no usable answer, excluded)."""
    arr = np.asarray([e for e in errors if math.isfinite(e)], dtype=np.float64)
    if not arr.size:
        return {"median": None, "max": None}
    return {"median": float(np.median(arr)), "max": float(np.max(arr))}


def growth_exponent(sizes: Sequence[float], values: Sequence[float | None]) -> float | None:
    """Least-squares slope ``b`` of ``log v = log a + b log s`` (``v ≈ a·sᵇ``); ``None`` if < 2 points."""
    pts = [(s, v) for s, v in zip(sizes, values) if v is not None and math.isfinite(v) and v > 0 and s > 0]
    if len(pts) < 2 or len({s for s, _ in pts}) < 2:
        return None
    x = np.log([s for s, _ in pts])
    y = np.log([v for _, v in pts])
    return float(np.polyfit(x, y, 1)[0])


# --------------------------------------------------------------------------- QP back-ends


def peers_available() -> dict[str, str | None]:
    """Version of each back-end package besides Clarabel, ``None`` when it is not importable."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in ("daqp", "osqp"):
        if importlib.util.find_spec(name) is None:
            out[name] = None
            continue
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


@dataclass(frozen=True)
class _Answer:
    x: Array
    ok: bool
    seconds: float


#: Bench back-end → (the cloud's ``solver`` parameter, the cloud's ``direct_solve_method``).
_CLOUD_BACKENDS: dict[str, tuple[str, str]] = {
    "clarabel_qdldl": ("clarabel", "qdldl"), "clarabel_faer": ("clarabel", "faer"), "daqp": ("daqp", "qdldl"),
}


class CloudBackend:
    """The cloud's own solve path: a :class:`CloudService` built as the cloud node builds it.

    ``CloudService(backend=…, direct_solve_method=…)`` with every other setting at the cloud's
    default (the cloud node's parameter defaults: eps 1e-9, max_iter 200, no time limit); the
    structure is adopted with :meth:`CloudService.set_structure` (so the service picks and
    configures the solver object, e.g. ``DaqpQPSolver`` for ``--solver daqp``) and each instance
    is answered by :meth:`CloudService.solve`. Time = the back-end's update + solve wall time
    (``CloudAnswer.solve_time``, what the cloud reports on ``/cloud/qp_solution``).
    """

    def __init__(self, name: str, H: Array, G: Array) -> None:
        from mpc_privacy_cloud.service import StructureError

        backend, method = _CLOUD_BACKENDS[name]
        self.name = name
        # the back-end as the cloud runs it, without the cloud's refinement (issue 15): the bench
        # measures the back-ends themselves; the refinement is measured by certificate_study
        self.service = CloudService(backend=backend, direct_solve_method=method, refine=False)
        try:
            self.service.set_structure(0, H, G)
        except StructureError as exc:
            raise BenchError(f"the cloud ({name}) refused the structure: {exc}") from None
        if self.service.active_backend != backend:  # e.g. DAQP refused a singular H: not what was asked
            raise BenchError(f"the cloud fell back from {backend} to {self.service.active_backend}: "
                             f"{self.service.fallback_reason}")
        self._instance = 0

    @property
    def solver(self) -> Any:
        """The solver object the service built for the structure (read for :func:`backend_settings`)."""
        held = getattr(self.service, "_last", None)  # CloudService keeps no public handle on it
        return getattr(held, "solver", None) if held is not None else getattr(self.service, "_solver", None)

    def solve(self, q: Array, b: Array) -> _Answer:
        self._instance += 1
        ans = self.service.solve(self._instance, 0, q, b)
        x = np.asarray(ans.zeta, dtype=np.float64) if ans.ok else np.full(np.size(q), np.nan)
        return _Answer(x, ans.ok, float(ans.solve_time))


class PeerBackend:
    """An optional back-end of :mod:`mpc_privacy_cloud.qp` the cloud does not offer (OSQP), built by
    :func:`~mpc_privacy_cloud.qp.make_qp_solver` at the cloud's tolerance (:data:`OSQP_EPS`) with its
    own iteration limit and a 20 s time limit per solve; time = its update + solve wall time."""

    def __init__(self, name: str, H: Array, G: Array) -> None:
        self.name = name
        self.solver = make_qp_solver(name, H, G, eps=OSQP_EPS, time_limit=20.0)

    def solve(self, q: Array, b: Array) -> _Answer:
        res = self.solver.solve(q, b)
        return _Answer(np.asarray(res.x, dtype=np.float64), res.ok, float(res.solve_time))


def make_backend(name: str, H: Array, G: Array) -> CloudBackend | PeerBackend:
    """A back-end of :data:`BACKENDS` for ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` with fixed ``(H, G)``."""
    if name in _CLOUD_BACKENDS:
        return CloudBackend(name, H, G)
    if name in OPTIONAL_QP_BACKENDS:
        if name not in available_qp_backends():
            raise BenchError(f"back-end {name!r} is not installed (requirements/bench.txt)")
        return PeerBackend(name, H, G)
    raise BenchError(f"unknown back-end {name!r}; known: {BACKENDS}")


def backend_settings(name: str) -> dict[str, Any]:
    """The solver class and settings back-end ``name`` runs with (built on a 1-variable QP)."""
    backend = make_backend(name, np.eye(1), np.ones((1, 1)))
    solver = backend.solver
    return {"class": type(solver).__name__, "settings": _jsonable(solver.settings)}


def _available_backends() -> list[str]:
    available = available_qp_backends()
    return [b for b in BACKENDS if b in _CLOUD_BACKENDS or b in available]


# --------------------------------------------------------------------------- one problem family


class _Reference:
    """Certified plain optimiser ``z_ref`` ``(Nm,)``: Clarabel at :data:`REFERENCE_EPS`, then the
    proxy's active-set KKT polish, which certifies primal feasibility, λ ≥ 0 and stationarity
    (``H ≻ 0``: the certified point is the unique optimiser); counts the certified solves."""

    def __init__(self, H: Array, G: Array) -> None:
        self._solver = ClarabelQPSolver(H, G, eps=REFERENCE_EPS, max_iter=400)
        self._polish = KKTPolisher(H, G)
        self.certified = 0
        self.total = 0

    def solve(self, q: Array, b: Array) -> Array | None:
        res = self._solver.solve(q, b)
        self.total += 1
        if res.status not in (QPStatus.SOLVED, QPStatus.ALMOST_SOLVED):
            return None
        pol = self._polish.polish(res.x, q, b)
        if pol.refined:
            self.certified += 1
            return pol.z
        return res.x


def _structure_view(structure: QPStructure, N: int) -> dict[str, Any]:
    """What ``cloud_view.structure_view`` gives for this structure."""
    empty = np.zeros((0, 0))
    return {"epoch": structure.epoch, "mechanism": structure.mechanism, "horizon": N, "H": structure.H,
            "G": structure.G, "F": empty, "O": empty, "W": np.zeros(0)}


def _plain_structure_view(mech: DenseMechanism, N: int) -> dict[str, Any]:
    empty = np.zeros((0, 0))
    return {"epoch": 0, "mechanism": "plain", "horizon": N, "H": mech.H, "G": mech.G, "F": empty, "O": empty,
            "W": np.zeros(0)}


def _distribution(name: str) -> DistributionName:
    """``name`` as a key distribution name (``paper`` or ``orthogonal``); BenchError otherwise."""
    if name == "paper":
        return "paper"
    if name == "orthogonal":
        return "orthogonal"
    raise BenchError(f"unknown key distribution {name!r}; known: paper, orthogonal")


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def measure_problem(model: PlantModel, N: int, samples: int, rekeys: int, *, backends: Sequence[str],
                    mechanism: str = "affine_permuted", distribution: str = "paper",
                    seed: int = 0, peer_samples: int | None = None) -> dict[str, Any]:
    """Cloud, proxy and eavesdropper figures of one plant at horizon ``N``.

    A closed loop of ``samples`` steps is run on the certified reference input (so consecutive
    instances obey the plant dynamics, as the Theorem 6 stream expects); at each of the first
    ``peer_samples`` steps (default all) every back-end solves the plain and the transformed
    instance, in an order rotated per step (later steps: the cloud's Clarabel only); the
    proxy builds the instance and maps the cloud's (Clarabel) answer back; the eavesdroppers
    update. Returns the raw per-figure distributions (see :func:`run_bench` for the keys).
    """
    mpc = model.dense(N)
    spec = _distribution(distribution)
    mech = DenseMechanism(mechanism, mpc, spec=spec, seed=seed, refine=True)
    mapper = DenseMechanism(mechanism, mpc, spec=spec, seed=seed, refine=False)  # same key, no polish
    structure = mech.structure()
    if not np.array_equal(structure.H, mapper.structure().H):
        raise BenchError("the mapping mechanism did not draw the same key")
    setup: dict[str, dict[str, float]] = {b: {} for b in backends}
    solvers: dict[tuple[str, str], Any] = {}
    for name in backends:
        solvers[(name, "plain")], setup[name]["plain"] = _timed(partial(make_backend, name, mpc.H, mpc.G))
        solvers[(name, "transformed")], setup[name]["transformed"] = _timed(
            partial(make_backend, name, structure.H, structure.G))
    reference = _Reference(mpc.H, mpc.G)
    plain_eve = EavesdropperCore()
    plain_eve.on_structure(_plain_structure_view(mech, N))
    eve = EavesdropperCore()
    eve.on_structure(_structure_view(structure, N))
    t5 = Theorem5Stream(mpc.H, N, mpc.m)

    times: dict[tuple[str, str], list[float]] = {key: [] for key in solvers}
    errors: dict[tuple[str, str], list[float]] = {key: [] for key in solvers}
    solved: dict[tuple[str, str], int] = dict.fromkeys(solvers, 0)
    proxy_t: dict[str, list[float]] = {"instance": [], "recover": [], "polish": []}
    # per attack: (update seconds, cloud solve seconds of the same instance, produced an estimate)
    attacks: dict[str, list[tuple[float, float, bool]]] = {"theorem3": [], "theorem5": [], "theorem6": []}
    exact_spectrum: list[tuple[float, float, bool]] = []
    keys = list(solvers)
    peer_samples = samples if peer_samples is None else peer_samples
    cloud_keys = [key for key in keys if key[0] == CLOUD_BACKEND]
    x = model.x0.copy()
    d = model.scenario.disturbances(samples)
    for k in range(samples):
        q, b = mech.plain_data(x)
        z_ref = reference.solve(q, b)
        inst, t_inst = _timed(partial(mech.instance, k, x))
        proxy_t["instance"].append(t_inst)
        mapper.instance(k, x)
        now = keys if k < peer_samples else cloud_keys
        rot = k % len(now)
        zeta_cloud: Array | None = None
        for key in now[rot:] + now[:rot]:
            problem = key[1]
            qq, bb = (q, b) if problem == "plain" else (inst.f, inst.e)
            ans = solvers[key].solve(qq, bb)
            times[key].append(ans.seconds)
            solved[key] += int(ans.ok)
            if key == (CLOUD_BACKEND, "transformed") and ans.ok:
                zeta_cloud = ans.x
            if z_ref is None or not np.all(np.isfinite(ans.x)):
                errors[key].append(math.nan)
                continue
            z = ans.x if problem == "plain" else mapper.recover(k, ans.x).z_raw
            errors[key].append(relative_error(z, z_ref))
        t_plain = times[(CLOUD_BACKEND, "plain")][-1]
        t_tr = times[(CLOUD_BACKEND, "transformed")][-1]
        if zeta_cloud is not None:
            rec, t_rec = _timed(partial(mech.recover, k, zeta_cloud))
            proxy_t["recover"].append(t_rec)
            proxy_t["polish"].append(rec.refine.seconds if rec.refine is not None else math.nan)
        # eavesdroppers: Theorem 3 on the plain stream, Theorem 5 on Fᵀx₀, exact spectrum and Theorem 6
        # on the transformed stream (what each would see of this instance)
        plain_view = {"instance": k, "epoch": 0, "f": q, "e": b, "x0": np.zeros(0)}
        out3, t3 = _timed(partial(plain_eve.on_instance, plain_view))
        attacks["theorem3"].append((t3, t_plain, bool(out3)))

        def _t5(q: Array = q) -> bool:
            t5.update(q)
            try:
                t5.estimate()
            except (AttackRefused, ValueError, np.linalg.LinAlgError):
                return False
            return True

        ok5, t5_s = _timed(_t5)
        attacks["theorem5"].append((t5_s, t_plain, ok5))
        view = {"instance": k, "epoch": inst.epoch, "f": inst.f, "e": inst.e, "x0": np.zeros(0)}
        out_es, t_es = _timed(partial(eve.on_instance, view))
        if k < EXACT_SPECTRUM_INSTANCES:  # the one-off attack is tried on the first instances of a key
            exact_spectrum.append((t_es, t_tr, any(e.attack == "exact_spectrum" for e in out_es)))
        if zeta_cloud is not None:
            sol = {"instance": k, "epoch": inst.epoch, "zeta": zeta_cloud, "status": 0, "solve_time": t_tr}
            out6, t6 = _timed(partial(eve.on_solution, sol))
            attacks["theorem6"].append((t6, t_tr, bool(out6)))
        u = z_ref[: model.m] if z_ref is not None else np.zeros(model.m)
        x = model.A @ x + model.B @ (u + d[k])

    rekey_t, adopt_t = [], []
    for _ in range(rekeys):
        new, t_rk = _timed(mech.rekey)
        service = CloudService()  # the cloud's defaults
        _, t_ad = _timed(partial(service.set_structure, new.epoch, new.H, new.G))
        rekey_t.append(t_rk)
        adopt_t.append(t_ad)
    return {
        "N": N, "n": model.n, "m": model.m, "p": model.p, "nv": int(mpc.H.shape[0]), "c": int(mpc.G.shape[0]),
        "samples": samples, "peer_samples": peer_samples,
        "reference_certified": reference.certified, "reference_total": reference.total,
        "times": times, "errors": errors, "solved": solved, "setup": setup, "proxy": proxy_t,
        "rekey": rekey_t, "adopt": adopt_t, "attacks": {**attacks, "exact_spectrum": exact_spectrum},
    }


def summarise_problem(raw: dict[str, Any], backends: Sequence[str]) -> dict[str, Any]:
    """The JSON figures of one :func:`measure_problem` result."""
    t, e = raw["times"], raw["errors"]
    cloud_t = {b: {p: _dist(t[(b, p)]) for p in PROBLEMS} for b in backends}
    cloud = {
        "nv": raw["nv"], "c": raw["c"], "samples": raw["samples"], "peer_samples": raw["peer_samples"],
        "reference_certified_fraction": raw["reference_certified"] / max(1, raw["reference_total"]),
        "solve_ms": cloud_t,
        "setup_ms": {b: {p: 1e3 * raw["setup"][b][p] for p in PROBLEMS} for b in backends},
        "error": {b: {p: _error_summary(e[(b, p)]) for p in PROBLEMS} for b in backends},
        "solved_fraction": {b: {p: raw["solved"][(b, p)] / max(1, len(t[(b, p)])) for p in PROBLEMS}
                            for b in backends},
        "ratio_transformed_plain": {b: _ratio_dist(t[(b, "transformed")], t[(b, "plain")]) for b in backends},
        "ratio_faer_qdldl": {p: _ratio_dist(t[("clarabel_faer", p)], t[("clarabel_qdldl", p)]) for p in PROBLEMS}
        if "clarabel_faer" in backends else None,
        "ratio_clarabel_daqp": {p: _ratio_dist(t[(CLOUD_BACKEND, p)], t[("daqp", p)]) for p in PROBLEMS}
        if "daqp" in backends else None,
        "ratio_clarabel_osqp": {p: _ratio_dist(t[(CLOUD_BACKEND, p)], t[("osqp", p)]) for p in PROBLEMS}
        if "osqp" in backends else None,
    }
    solve_tr = t[(CLOUD_BACKEND, "transformed")]
    med_solve = float(np.median(solve_tr)) if solve_tr else math.nan
    proxy = {}
    for name, vals in (("instance", raw["proxy"]["instance"]), ("recover", raw["proxy"]["recover"]),
                       ("polish", raw["proxy"]["polish"]), ("rekey", raw["rekey"]), ("cloud_adopt", raw["adopt"])):
        proxy[name] = {"ms": _dist(vals), "fraction_of_solve": _dist([v / med_solve for v in vals], scale=1.0)}
    attacks = {}
    for name, records in raw["attacks"].items():
        if not records:
            continue
        # the live cost is that of updates that publish an estimate; refusals (too few instances
        # yet) return early and are reported apart
        estimating = [r for r in records if r[2]]
        used = estimating or records
        attacks[name] = {"update_ms": _dist([r[0] for r in used]),
                         "fraction_of_solve": _ratio_dist([r[0] for r in used], [r[1] for r in used]),
                         "refused_update_ms": _dist([r[0] for r in records if not r[2]]),
                         "updates": len(records), "estimates": len(estimating), "estimating": bool(estimating),
                         "one_shot": name == "exact_spectrum"}
    return {"cloud": cloud, "proxy": proxy, "eavesdropper": attacks}


# --------------------------------------------------------------------------- sessions


class InProcessLoop:
    """The session's data path without ROS: proxy request → cloud solve → proxy answer.

    A controller for :func:`run_closed_loop` (``(k, x) -> ControlStep``) built from the same cores
    the nodes wrap (:class:`ProxyCore`, :class:`CloudService` with its defaults); records the
    wall time of each stage per step (seconds).
    """

    def __init__(self, model: PlantModel, N: int, mechanism: str, *, distribution: str, seed: int) -> None:
        self.proxy = ProxyCore(model, N, mechanism, distribution=_distribution(distribution), seed=seed)
        self.cloud = CloudService()
        self.stages: dict[str, list[float]] = {"instance": [], "solve": [], "answer": []}
        self.fallbacks = 0

    def __call__(self, k: int, x: Array) -> ControlStep:
        t0 = time.perf_counter()
        structure: Any  # a dense mechanism's QPStructure / QPInstance (the bench runs dense mechanisms)
        inst: Any
        structure, inst = self.proxy.request(k, x)
        if structure is not None:
            self.cloud.set_structure(structure.epoch, structure.H, structure.G, F=structure.F, W=structure.W,
                                     O=structure.O)
        t1 = time.perf_counter()
        ans = self.cloud.solve(inst.index, inst.epoch, inst.f, inst.e, inst.x0)
        t2 = time.perf_counter()
        dec = self.proxy.answer(k, ans.zeta if ans.ok else None, ok=ans.ok, reason=ans.message,
                                duals=ans.duals)  # issue 15: the proxy certifies (primal, duals)
        t3 = time.perf_counter()
        self.stages["instance"].append(t1 - t0)
        self.stages["solve"].append(t2 - t1)
        self.stages["answer"].append(t3 - t2)
        self.fallbacks += int(dec.source != SOURCE_MPC)
        status = ans.status if isinstance(ans.status, QPStatus) else None
        return ControlStep(u=dec.u, status=status, solve_time=ans.solve_time, fallback=dec.source != SOURCE_MPC)


def bag_traffic(bag: Path) -> dict[str, dict[str, int]]:
    """Messages and serialised (CDR) bytes per topic of a recorded session bag."""
    from rosbags.highlevel import AnyReader

    out: dict[str, dict[str, int]] = {}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages(connections=reader.connections):
            entry = out.setdefault(conn.topic, {"messages": 0, "bytes": 0})
            entry["messages"] += 1
            entry["bytes"] += len(raw)
    return out


def measure_session(model: PlantModel, N: int, steps: int, cfg: BenchConfig, workdir: Path,
                    domain_id: int | None = None) -> dict[str, Any]:
    """ROS lockstep session vs the in-process loop at horizon ``N`` (in-process → ROS → in-process).

    The session runs on DDS domain ``domain_id`` (default: ``ROS_DOMAIN_ID``, else a free one).
    """
    from mpc_privacy_attack.system.session import SessionConfig, run_session
    from mpc_privacy_cloud.ros import topics

    seed = cfg.seed + N
    loops = []
    inproc_steps: list[float] = []

    def inprocess() -> None:
        loop = InProcessLoop(model, N, cfg.mechanism, distribution=cfg.key_distribution, seed=seed)
        res = run_closed_loop(model, N, steps, controller=loop)
        inproc_steps.extend(res.step_time.tolist())
        loops.append(loop)

    inprocess()
    out = workdir / f"session_N{N}"
    t0 = time.perf_counter()
    summary = run_session(SessionConfig(mechanism=cfg.mechanism, horizon=N, steps=steps, seed=seed,
                                        key_distribution=cfg.key_distribution, record=True, eavesdrop=False,
                                        domain_id=domain_id, progress=False), out, model=model)
    session_wall = time.perf_counter() - t0
    inprocess()
    traffic = bag_traffic(out / "bag")
    K = int(summary["steps"])
    total_msgs = sum(v["messages"] for v in traffic.values())
    total_bytes = sum(v["bytes"] for v in traffic.values())
    once = traffic.get(topics.QP_STRUCTURE, {"messages": 0, "bytes": 0})
    ros = summary["step_latency_ms"]
    inproc = _dist(inproc_steps)
    stages = {name: _dist([v for loop in loops for v in loop.stages[name]]) for name in ("instance", "solve", "answer")}
    ratio = {q: (ros[q] / inproc[q]) if ros.get(q) and inproc.get(q) else None for q in ("median", "p95")}
    overhead = ros["median"] - inproc["median"] if ros.get("median") and inproc.get("median") else None
    return {
        "N": N, "steps": K, "ros_latency_ms": ros, "inprocess_latency_ms": inproc, "ratio_ros_inprocess": ratio,
        "ros_overhead_ms": overhead, "inprocess_stages_ms": stages,
        "ros_solve_ms": summary["solve_time_ms"], "fallbacks_ros": summary["fallbacks"],
        "callback_errors": summary.get("callback_errors"),
        "fallbacks_inprocess": sum(loop.fallbacks for loop in loops),
        "messages_per_step": total_msgs / max(1, K), "bytes_per_step": total_bytes / max(1, K),
        "stream_messages_per_step": (total_msgs - once["messages"]) / max(1, K),
        "stream_bytes_per_step": (total_bytes - once["bytes"]) / max(1, K), "structure_bytes": once["bytes"],
        "per_topic": {t: {"messages_per_step": v["messages"] / max(1, K), "bytes_per_step": v["bytes"] / max(1, K),
                          "messages": v["messages"], "bytes": v["bytes"]} for t, v in sorted(traffic.items())},
        "bag_file_bytes_per_step": sum(f.stat().st_size for f in (out / "bag").glob("*.mcap")) / max(1, K),
        "session_wall_s": session_wall,
    }


# --------------------------------------------------------------------------- memory


def _vmhwm_kib() -> int:
    """Peak resident set of this process (``VmHWM``, KiB; reset by ``exec``, unlike ``ru_maxrss``)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _memory_child(mode: str, N: int, steps: int, out: str, domain: int, seed: int, eavesdrop: bool) -> None:
    """Body of a memory child process: do ``mode`` and print its peak memory as JSON on the last line."""
    import rclpy  # noqa: F401  (the baseline imports what a session imports)

    import mpc_privacy_attack.system.session as session

    if mode == "inprocess":
        model = load_model()
        run_closed_loop(model, N, steps, controller=InProcessLoop(model, N, "affine_permuted", distribution="paper",
                                                                   seed=seed))
    elif mode == "session":
        session.run_session(session.SessionConfig(horizon=N, steps=steps, seed=seed, record=True, eavesdrop=eavesdrop,
                                                  domain_id=domain, progress=False), Path(out))
    elif mode != "imports":
        raise BenchError(f"unknown memory mode {mode!r}")
    print(json.dumps({"vmhwm_kib": _vmhwm_kib(),
                      "ru_maxrss_kib": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)}))


def measure_memory(cfg: BenchConfig, workdir: Path, domain_id: int | None = None) -> dict[str, Any]:
    """Peak RSS of three child processes: imports only, the in-process loop, the ROS session.

    The session child runs on DDS domain ``domain_id`` (default: this process's, see
    :func:`~mpc_privacy_cloud.ros.domains.resolve_domain_id`; this process keeps holding its claim).
    """
    domain = resolve_domain_id(domain_id)
    results: dict[str, Any] = {}
    for mode in ("imports", "inprocess", "session"):
        code = ("import sys; from mpc_privacy_attack.studies.bench import _memory_child; "
                f"_memory_child({mode!r}, {cfg.memory_horizon}, {cfg.memory_steps}, "
                f"{str(workdir / ('memory_' + mode))!r}, {domain}, {cfg.seed}, {cfg.memory_eavesdrop})")
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain))
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise BenchError(f"memory child {mode!r} failed (exit {proc.returncode}): {proc.stderr[-800:]}")
        last = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1]
        data = json.loads(last)
        results[mode] = {"peak_rss_mib": data["vmhwm_kib"] / 1024, "ru_maxrss_mib": data["ru_maxrss_kib"] / 1024,
                         "wall_s": wall}
    base = results["imports"]["peak_rss_mib"]
    return {
        "horizon": cfg.memory_horizon, "steps": cfg.memory_steps, "eavesdrop": cfg.memory_eavesdrop,
        "processes": results,
        "ratio_session_imports": results["session"]["peak_rss_mib"] / base,
        "ratio_inprocess_imports": results["inprocess"]["peak_rss_mib"] / base,
        "ratio_session_inprocess": results["session"]["peak_rss_mib"] / results["inprocess"]["peak_rss_mib"],
        "session_minus_imports_mib": results["session"]["peak_rss_mib"] - base,
        # ru_maxrss of a child started by vfork + exec carries the parent's RSS over exec on Linux,
        # so it bounds the parent, not the child; VmHWM above is the child's own peak
        "children_ru_maxrss_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


# --------------------------------------------------------------------------- scaling and choice


def _flat_medians(section: dict[str, Any]) -> dict[str, float | None]:
    """Figure name → median (ms) of one horizon's / one n's summary (for the growth exponents)."""
    out: dict[str, float | None] = {}
    for b, per in section["cloud"]["solve_ms"].items():
        for p, dist in per.items():
            out[f"cloud.{b}.{p}"] = dist["median"]
    for name, fig in section["proxy"].items():
        out[f"proxy.{name}"] = fig["ms"]["median"]
    for name, fig in section["eavesdropper"].items():
        # refusals (no estimate at this size) cost nothing like an estimate: left out of the fit
        out[f"eavesdropper.{name}"] = fig["update_ms"]["median"] if fig["estimating"] else None
    return out


def _exponents(by_size: dict[int, dict[str, float | None]]) -> dict[str, float | None]:
    sizes = sorted(by_size)
    names = sorted({name for figs in by_size.values() for name in figs})
    return {name: growth_exponent(sizes, [by_size[s].get(name) for s in sizes]) for name in names}


def backend_choice(cloud: dict[Any, Any]) -> dict[str, Any]:
    """Decide whether DAQP may serve as the cloud's second back-end (see module docstring)."""
    def worst(backend: str) -> float | None:
        vals = [fig["error"][backend]["transformed"]["max"] for fig in cloud.values() if backend in fig["error"]]
        vals = [v for v in vals if v is not None]
        return max(vals) if vals else None

    def all_solved(backend: str) -> bool:
        return all(fig["solved_fraction"][backend]["transformed"] == 1.0 for fig in cloud.values())

    clar = worst(CLOUD_BACKEND)
    if not cloud or "daqp" not in next(iter(cloud.values()))["error"]:
        return {"default": "clarabel", "daqp_second_backend": None, "reason": "DAQP not installed: not measured",
                "clarabel_transformed_error_max": clar, "daqp_transformed_error_max": None}
    dq = worst("daqp")
    solved = all_solved("daqp")
    ok = bool(solved and dq is not None and clar is not None and dq <= clar)
    reason = ("solves every transformed instance and its worst error is no larger than Clarabel's"
              if ok else ("fails some transformed instances" if not solved else
                          "less accurate than Clarabel on the transformed problems"))
    return {"default": "clarabel", "daqp_second_backend": ok, "reason": reason,
            "clarabel_transformed_error_max": clar, "daqp_transformed_error_max": dq,
            "daqp_solved_all_transformed": solved}


# --------------------------------------------------------------------------- entry points


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _section_cloud(cfg: BenchConfig, model: PlantModel, backends: list[str], say: Callable[[str], None],
                   workdir: Path, domain_id: int | None = None) -> dict[str, Any]:
    cloud, proxy, eaves, medians = {}, {}, {}, {}
    for N in cfg.horizons:
        say(f"bench: cloud N={N} ({cfg.samples_at(N)} instances, back-ends {', '.join(backends)})")
        raw = measure_problem(model, N, cfg.samples_at(N), cfg.rekeys_at(N), backends=backends,
                              mechanism=cfg.mechanism, distribution=cfg.key_distribution, seed=cfg.seed + N,
                              peer_samples=cfg.peer_samples_at(N))
        fig = summarise_problem(raw, backends)
        cloud[N], proxy[N], eaves[N] = fig["cloud"], fig["proxy"], fig["eavesdropper"]
        medians[N] = _flat_medians(fig)
    return {"cloud": cloud, "proxy": proxy, "eavesdropper": eaves, "backend_choice": backend_choice(cloud),
            "scaling": {"vs_N": _exponents(medians)}}


def _section_random_n(cfg: BenchConfig, model: PlantModel, backends: list[str], say: Callable[[str], None],
                      workdir: Path, domain_id: int | None = None) -> dict[str, Any]:
    rng = np.random.default_rng(cfg.seed)
    per_n, medians = {}, {}
    for n in cfg.random_n:
        say(f"bench: random plant n={n} at N={cfg.random_N}")
        plant = random_stable_model(n, cfg.random_m, cfg.random_p, rng=rng)
        raw = measure_problem(plant, cfg.random_N, cfg.random_samples, 2, backends=backends,
                              mechanism=cfg.mechanism, distribution=cfg.key_distribution, seed=cfg.seed + n)
        per_n[n] = summarise_problem(raw, backends)
        medians[n] = _flat_medians(per_n[n])
    return {"random_n": {"N": cfg.random_N, "m": cfg.random_m, "p": cfg.random_p, "n": per_n},
            "scaling": {"vs_n": _exponents(medians)}}


def _section_session(cfg: BenchConfig, model: PlantModel, backends: list[str], say: Callable[[str], None],
                     workdir: Path, domain_id: int | None = None) -> dict[str, Any]:
    sessions = {}
    for N in cfg.session_horizons:
        say(f"bench: session N={N} ({cfg.session_steps} steps, ROS vs in-process)")
        sessions[N] = measure_session(model, N, cfg.session_steps, cfg, workdir, domain_id)
    ns = sorted(sessions)
    exps = {key: growth_exponent(ns, [sessions[N][key]["median"] for N in ns])
            for key in ("ros_latency_ms", "inprocess_latency_ms")}
    return {"session": sessions, "scaling": {"session_vs_N": exps}}


def _section_memory(cfg: BenchConfig, model: PlantModel, backends: list[str], say: Callable[[str], None],
                    workdir: Path, domain_id: int | None = None) -> dict[str, Any]:
    say(f"bench: memory of a {cfg.memory_steps}-step session at N={cfg.memory_horizon} (child processes)")
    return {"memory": measure_memory(cfg, workdir, domain_id)}


_SECTIONS: dict[str, Callable[..., dict[str, Any]]] = {
    "cloud": _section_cloud, "random_n": _section_random_n, "session": _section_session, "memory": _section_memory,
}


def run_bench(out: Path, *, quick: bool = False, config: BenchConfig | None = None,
              log: Callable[[str], None] | None = None, domain_id: int | None = None) -> dict[str, Any]:
    """Run the bench (``config`` or the full / quick preset), write JSON to ``out``, return the results.

    Keys: ``meta``, ``cloud`` (per horizon: ``solve_ms``, ``error``, ``solved_fraction``,
    ``ratio_transformed_plain``, ``ratio_clarabel_daqp`` …), ``backend_choice``, ``proxy`` and
    ``eavesdropper`` (per horizon), ``random_n`` (per n: ``cloud``/``proxy``/``eavesdropper``),
    ``session`` (per horizon), ``memory``, ``scaling`` (``vs_N``, ``vs_n``, ``session_vs_N``:
    figure → exponent), ``errors`` (section → message of a section that failed; the others
    still run). Sections not in ``config.sections`` are absent. ``meta.backend_settings`` holds
    the solver class and settings of every back-end (the cloud's own for Clarabel and DAQP).

    The sessions (sections ``session`` and ``memory``) run on DDS domain ``domain_id``, else
    ``ROS_DOMAIN_ID``, else a free one picked and claimed for this process
    (:func:`~mpc_privacy_cloud.ros.domains.resolve_domain_id`).
    """
    cfg = config or (BenchConfig.quick() if quick else BenchConfig.full())
    unknown = set(cfg.sections) - set(_SECTIONS)
    if unknown:
        raise BenchError(f"unknown bench sections {sorted(unknown)}; known: {list(_SECTIONS)}")
    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out = Path(out)
    backends = _available_backends()
    domain = resolve_domain_id(domain_id) if {"session", "memory"} & set(cfg.sections) else None
    import clarabel

    started = time.perf_counter()
    results: dict[str, Any] = {"meta": {
        "quick": quick, "config": asdict(cfg), "backends": backends, "peers": peers_available(),
        "backend_settings": {b: backend_settings(b) for b in backends}, "domain_id": domain,
        "clarabel": clarabel.__version__, "numpy": np.__version__, "python": platform.python_version(),
        "machine": platform.machine(), "cpus": os.cpu_count(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "section_wall_s": {},
    }, "scaling": {}, "errors": {}}
    model = load_model()
    # BLAS at one thread for every measurement: the machine has 2 cores (shared with other
    # work) and the problems are small (G is 400 × 100 at N = 50, 1600 × 400 at N = 200), so BLAS
    # threads gain nothing and only add contention and timing noise (several-fold at N = 50 in
    # the rekey study).
    with tempfile.TemporaryDirectory(prefix="mpc-privacy-bench-") as tmp, \
            threadpool_limits(limits=1, user_api="blas") as blas:
        results["meta"]["blas_threads_before"] = blas.get_original_num_threads().get("blas")
        for name in cfg.sections:
            t0 = time.perf_counter()
            try:
                part = _SECTIONS[name](cfg, model, backends, say, Path(tmp), domain)
            except Exception as exc:  # one failed section must not lose a ten-minute run
                results["errors"][name] = f"{type(exc).__name__}: {exc}"
                say(f"bench: section {name} failed: {type(exc).__name__}: {exc}")
                continue
            results["scaling"].update(part.pop("scaling", {}))
            results.update(part)
            results["meta"]["section_wall_s"][name] = time.perf_counter() - t0
    results["meta"]["wall_s"] = time.perf_counter() - started
    results = _jsonable(results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    return results


# --------------------------------------------------------------------------- table


def _f(v: Any, fmt: str = ".3g") -> str:
    return "—" if v is None else format(v, fmt)


def _md(d: dict[str, Any] | None, fmt: str = ".3g") -> str:
    if not d:
        return "—"
    return f"{_f(d.get('median'), fmt)}/{_f(d.get('p95'), fmt)}"


def format_table(results: dict[str, Any]) -> str:
    """Human-readable tables of :func:`run_bench` results (medians/p95 in ms unless stated)."""
    lines: list[str] = []
    meta = results.get("meta", {})
    lines.append(f"mpc-privacy bench ({'quick' if meta.get('quick') else 'full'}; back-ends "
                 f"{', '.join(meta.get('backends', []))}; clarabel {meta.get('clarabel')}; "
                 f"wall {_f(meta.get('wall_s'), '.0f')} s)")
    settings = meta.get("backend_settings") or {}
    if settings:
        lines.append("Back-ends: " + "; ".join(
            f"{name} = {info['class']}" + (" (the cloud's, default settings)" if name in _CLOUD_BACKENDS else
                                          " (optional peer)") for name, info in settings.items()))
    cloud = results.get("cloud")
    if cloud:
        lines += ["", "Cloud solve, quadruple tank, affine_permuted with the paper's keys "
                  "(ms median/p95; err = max ‖z−z_ref‖/max(1,‖z_ref‖); tr/pl = paired ratio median)",
                  f"{'N':>4} {'nv×c':>9} {'back-end':<15} {'plain':>15} {'transformed':>15} {'tr/pl':>6} "
                  f"{'err plain':>9} {'err tr':>9} {'solved':>7}"]
        for N, fig in cloud.items():
            for b, per in fig["solve_ms"].items():
                err = fig["error"][b]
                sol = fig["solved_fraction"][b]
                tr_pl = fig["ratio_transformed_plain"][b]["median"]
                lines.append(f"{N:>4} {str(fig['nv']) + '×' + str(fig['c']):>9} {b:<15} {_md(per['plain']):>15} "
                             f"{_md(per['transformed']):>15} {_f(tr_pl, '.2f'):>6} "
                             f"{_f(err['plain']['max'], '.1e'):>9} {_f(err['transformed']['max'], '.1e'):>9} "
                             f"{_f(min(sol.values()), '.2f'):>7}")
        lines.append("Ratios (paired median): " + "; ".join(
            f"N={N}: faer/qdldl pl {_f((fig.get('ratio_faer_qdldl') or {}).get('plain', {}).get('median'), '.2f')} "
            f"tr {_f((fig.get('ratio_faer_qdldl') or {}).get('transformed', {}).get('median'), '.2f')}, "
            f"Clarabel/DAQP pl {_f((fig.get('ratio_clarabel_daqp') or {}).get('plain', {}).get('median'), '.3g')} "
            f"tr {_f((fig.get('ratio_clarabel_daqp') or {}).get('transformed', {}).get('median'), '.3g')}"
            for N, fig in cloud.items()))
    choice = results.get("backend_choice")
    if choice:
        lines.append(f"Second back-end DAQP: {choice['daqp_second_backend']} ({choice['reason']}; worst transformed "
                     f"error DAQP {_f(choice['daqp_transformed_error_max'], '.1e')} vs Clarabel "
                     f"{_f(choice['clarabel_transformed_error_max'], '.1e')})")
    for title, key in (("Eavesdropper live update (ms median/p95; ×solve = paired fraction of the Clarabel solve)",
                        "eavesdropper"), ("Proxy (ms median/p95; ×solve = fraction of the median transformed solve)",
                                          "proxy")):
        sec = results.get(key)
        if not sec:
            continue
        lines += ["", title]
        names = list(next(iter(sec.values())).keys())
        lines.append(f"{'N':>4} " + " ".join(f"{name:>24}" for name in names))
        for N, figs in sec.items():
            cells = []
            for name in names:
                fig = figs.get(name)
                if fig is None:
                    cells.append(f"{'—':>24}")
                    continue
                ms = fig.get("update_ms", fig.get("ms"))
                mark = "" if fig.get("estimating", True) else " ref"  # every update refused
                cells.append(f"{_md(ms) + ' ×' + _f(fig['fraction_of_solve']['median'], '.2g') + mark:>24}")
            lines.append(f"{N:>4} " + " ".join(cells))
    rn = results.get("random_n")
    if rn:
        lines += ["", f"Random plants at N={rn['N']} (m={rn['m']}, p={rn['p']}): ms median"]
        lines.append(f"{'n':>4} {'clar pl':>8} {'clar tr':>8} {'tr/pl':>6} {'daqp tr':>8} {'err clar tr':>11} "
                     f"{'err daqp tr':>11} {'instance':>8} {'recover':>8} {'rekey':>8} {'thm3':>8} {'thm6':>8}")
        for n, fig in rn["n"].items():
            c = fig["cloud"]
            dq = c["solve_ms"].get("daqp")
            lines.append(
                f"{n:>4} {_f(c['solve_ms'][CLOUD_BACKEND]['plain']['median']):>8} "
                f"{_f(c['solve_ms'][CLOUD_BACKEND]['transformed']['median']):>8} "
                f"{_f(c['ratio_transformed_plain'][CLOUD_BACKEND]['median'], '.2f'):>6} "
                f"{_f(dq['transformed']['median'] if dq else None):>8} "
                f"{_f(c['error'][CLOUD_BACKEND]['transformed']['max'], '.1e'):>11} "
                f"{_f(c['error']['daqp']['transformed']['max'] if dq else None, '.1e'):>11} "
                f"{_f(fig['proxy']['instance']['ms']['median']):>8} {_f(fig['proxy']['recover']['ms']['median']):>8} "
                f"{_f(fig['proxy']['rekey']['ms']['median']):>8} "
                f"{_f(fig['eavesdropper']['theorem3']['update_ms']['median']):>8} "
                f"{_f(fig['eavesdropper']['theorem6']['update_ms']['median']):>8}")
    ses = results.get("session")
    if ses:
        lines += ["", "Session, lockstep: state published → input applied (ms median/p95); msgs and bytes per step "
                  "without the one-off structure (+once, bytes); in-process stages and ROS extra: ms median",
                  f"{'N':>4} {'ROS':>13} {'in-process':>13} {'ROS/in-proc':>11} {'msgs/step':>9} {'bytes/step':>10} "
                  f"{'+once':>8} {'instance':>8} {'solve':>8} {'answer':>8} {'ROS extra':>9}"]
        for N, s in ses.items():
            st = s["inprocess_stages_ms"]
            lines.append(f"{N:>4} {_md(s['ros_latency_ms']):>13} {_md(s['inprocess_latency_ms']):>13} "
                         f"{_f(s['ratio_ros_inprocess']['median'], '.2f'):>11} "
                         f"{_f(s['stream_messages_per_step'], '.3g'):>9} "
                         f"{_f(s['stream_bytes_per_step'], '.4g'):>10} {_f(s['structure_bytes'], '.3g'):>8} "
                         f"{_f(st['instance']['median']):>8} "
                         f"{_f(st['solve']['median']):>8} {_f(st['answer']['median']):>8} "
                         f"{_f(s['ros_overhead_ms']):>9}")
    mem = results.get("memory")
    if mem:
        p = mem["processes"]
        lines += ["", f"Memory, {mem['steps']}-step session at N={mem['horizon']} (peak RSS, MiB): session "
                  f"{_f(p['session']['peak_rss_mib'], '.1f')}, in-process loop "
                  f"{_f(p['inprocess']['peak_rss_mib'], '.1f')}, imports only "
                  f"{_f(p['imports']['peak_rss_mib'], '.1f')}; "
                  f"session/imports {_f(mem['ratio_session_imports'], '.2f')}, session/in-process "
                  f"{_f(mem['ratio_session_inprocess'], '.2f')}"]
    sc = results.get("scaling")
    if sc:
        for key, label in (("vs_N", "against N"), ("vs_n", "against n (random plants)"),
                           ("session_vs_N", "session against N")):
            if sc.get(key):
                items = ", ".join(f"{name} {_f(v, '.2f')}" for name, v in sc[key].items())
                lines += ["", f"Growth exponents {label}: {items}"]
    for name, msg in results.get("errors", {}).items():
        lines += ["", f"SECTION FAILED: {name}: {msg}"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mpc_privacy_attack.studies.bench --out FILE [--quick]``: run, print the table, write JSON."""
    ap = argparse.ArgumentParser(prog="mpc-privacy bench", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="JSON file to write")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke test, < 1 minute)")
    ap.add_argument("--sections", default=None,
                    help="comma-separated subset of cloud,random_n,session,memory (default: all)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="DDS domain of the sessions (default: ROS_DOMAIN_ID, else a free one of this host)")
    args = ap.parse_args(argv)
    cfg = BenchConfig.quick() if args.quick else BenchConfig.full()
    if args.sections:
        wanted = tuple(s.strip() for s in args.sections.split(",") if s.strip())
        unknown = set(wanted) - set(_SECTIONS)
        if unknown:
            ap.error(f"unknown sections {sorted(unknown)}; known: {list(_SECTIONS)}")
        from dataclasses import replace

        cfg = replace(cfg, sections=wanted)
    results = run_bench(args.out, quick=args.quick, config=cfg, domain_id=args.domain_id)
    print(format_table(results))
    return 1 if results.get("errors") else 0


if __name__ == "__main__":
    sys.exit(main())
