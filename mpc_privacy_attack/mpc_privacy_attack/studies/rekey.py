"""Rekey study (issue 9, "The defence"): time-varying keys against the curious cloud, and their price.

The remark "Time-varying transformation" of the paper renews the key ``(R_i, r_i, P_i)`` of
eq:gen_trans_param every ``k`` instances and calls per-instance keys "computationally
inefficient". This module measures both sides in one run, without ROS:

* **what the cloud recovers** — the live :class:`~mpc_privacy_attack.eavesdropper_core.EavesdropperCore` is fed
  exactly what the cloud sees (structure, instances, its own answers; the protocol objects of
  :mod:`mpc_privacy_cloud.protocol`) and runs, per key epoch, the exact-spectrum attack
  (:mod:`~mpc_privacy_attack.attacks.exact_spectrum`, after ``EXACT_SPECTRUM_INSTANCES`` = 3
  instances) and the Theorem 6 stream (thrm:iden_R_r_P_with_F, needs ``I ≥ n + 3`` instances of one
  key). An epoch counts as *broken* when an exact-spectrum estimate has the plant's ``n``
  eigenvalues with relative error below :data:`BROKEN_TOL` (up to the global sign, handled by
  :func:`~mpc_privacy_attack.eavesdropper_core.evaluate`). As a probe beyond the live core, the attack function
  itself is also run offline on the first ``min(2, k)`` instances of every epoch (it needs bound
  variation, hence two instances; the core waits for three);
* **what the proxy pays** — per step, with :func:`time.perf_counter`: the proxy's instance build
  (including the rekey when the epoch is used up: ``H̃ = RᵀHR``, ``G̃ = PGR``, the offsets) plus the
  map-back ``z = Rζ* + r`` with the KKT polish on the plain problem (eq:zi_star_F); the cloud's
  adoption of a new structure (a new Clarabel solver per epoch, :class:`CloudService`) plus its
  solve; the rekey time alone; and the accuracy ``‖z − z_plain‖ / max(1, ‖z_plain‖)`` against a
  certified plain solve (Clarabel at 1e-10 on ``model.dense(N)``, then the KKT polish).

Rows: ``affine_permuted`` for every period ``k``, the same mechanism with a fixed key (period
``∞``) and the ``plain`` mechanism (no transformation), all driven through the same states and
timed interleaved (the variants of one step run back to back, in an order rotated per step), so
machine noise hits every row alike and the cost of rekeying is a ratio measured in the same run.

All variants see the same trajectory ``x⁺ = A x + B(u + d_k)`` (``model.disturbance(k)``), with
``u`` the first block of the certified plain optimum. Every variant's own polished plan agrees
with it to ~1e-12 (the accuracy column), so this is, to that precision, each variant's own closed
loop, and the Theorem 6 relation ``u = first block of Rζ* + r`` holds to far below its error.

BLAS runs single-threaded while the study runs (``threadpoolctl.threadpool_limits``): on a shared
2-core machine, multi-threaded OpenBLAS on 100 × 100 matrices is oversubscribed and inflates the
N = 50 timings several times; the QP solver (Clarabel, qdldl) is single-threaded anyway.

Usage: ``python -m mpc_privacy_attack.studies.rekey --out FILE.json`` prints the markdown table.
No rclpy import.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from mpc_privacy_attack.attacks import AttackRefused
from mpc_privacy_attack.attacks.exact_spectrum import ExactSpectrumError, exact_spectrum_attack
from mpc_privacy_attack.attacks.metrics import eig_error
from mpc_privacy_attack.eavesdropper_core import Estimate, evaluate
from mpc_privacy_attack.errors import AttackError
from mpc_privacy_attack.studies import results as results_md
from mpc_privacy_attack.system.pipeline import INSTANCE, CloudTraffic, EavesdropperTap, Pipeline
from mpc_privacy_cloud.protocol import CloudAnswer, QPInstance, QPStructure
from mpc_privacy_cloud.qp import DEFAULT_EPS
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.closed_loop import DenseMPCController
from mpc_privacy_plant.mechanisms.dense import DenseMechanism, relative_error
from mpc_privacy_plant.mechanisms.refine import KKTPolisher
from mpc_privacy_plant.models import PlantModel, load_model
from mpc_privacy_plant.proxy_core import SOURCE_MPC, ProxyCore

Array = NDArray[np.float64]

__all__ = [
    "BROKEN_TOL",
    "QUICK_HORIZONS",
    "QUICK_STEPS",
    "RekeyStudyError",
    "format_markdown",
    "format_table",
    "main",
    "rekey_study",
    "run_rekey_study",
]

#: An exact-spectrum estimate "breaks" an epoch when its relative eigenvalue error is below this.
#: The attack is exact up to rounding (observed ~1e-14 on the quadruple tank, whose spectrum is
#: well separated); 1e-8 leaves six orders of margin and is far below Theorem 6's per-cent errors.
BROKEN_TOL = 1e-8
#: The mechanism under study (the paper's strongest dense mechanism, eq:gen_trans_param).
MECHANISM = "affine_permuted"
#: Cloud tolerance (the CloudService default) and the tighter one of the certified plain reference.
CLOUD_EPS = DEFAULT_EPS
REFERENCE_EPS = 1e-10
#: Sizes of ``quick=True`` (a smoke test: N = 10 still satisfies Ho–Kalman's N ≥ 2n + 1 for n = 4).
QUICK_HORIZONS = (10,)
QUICK_STEPS = 40
#: Row labels of the two baselines.
FIXED_KEY = "inf"
PLAIN = "plain"


class RekeyStudyError(AttackError, ValueError):
    """Bad study parameters (periods, horizons, steps)."""


# -- BLAS threads -------------------------------------------------------------------------------


def _single_threaded_blas() -> threadpool_limits:
    """``threadpoolctl`` limit of every loaded BLAS (numpy's and scipy's OpenBLAS) to one thread.

    Use as a context manager; ``get_original_num_threads()["blas"]`` is ``None`` when no BLAS was
    loaded. The QP sizes here (``Nm ≤ 100``) gain nothing from BLAS threads, and on a loaded
    2-core machine they lose a lot.
    """
    return threadpool_limits(limits=1, user_api="blas")


# -- one variant (a mechanism with its own cloud and eavesdropper) ---------------------------


@dataclass
class _EpochRecord:
    instances: int = 0
    exact_errors: list[float] = field(default_factory=list)
    theorem6_errors: list[float] = field(default_factory=list)
    probe: str | float | None = None  # offline exact spectrum on min(2, k) instances: error or refusal
    probe_es: list[Array] = field(default_factory=list)


@dataclass
class _Variant:
    """One row: a proxy, the cloud that solves for it and the eavesdropper that watches it, joined
    by the in-process :class:`~mpc_privacy_attack.system.pipeline.Pipeline`."""

    label: str
    period: int | None
    pipe: Pipeline
    N: int
    attacked: bool
    eve: EavesdropperTap = field(default_factory=EavesdropperTap)
    proxy_s: dict[int, float] = field(default_factory=dict)  # step -> seconds (answered steps only)
    cloud_s: dict[int, float] = field(default_factory=dict)
    solve_s: dict[int, float] = field(default_factory=dict)
    adopt_s: list[float] = field(default_factory=list)
    eve_s: list[float] = field(default_factory=list)
    accuracy: list[float] = field(default_factory=list)
    accuracy_raw: list[float] = field(default_factory=list)
    failures: Counter = field(default_factory=Counter)
    epochs: dict[int, _EpochRecord] = field(default_factory=dict)
    structure: QPStructure | None = None

    def __post_init__(self) -> None:
        if self.attacked:  # the curious cloud: exactly what it sees, after the proxy's decision
            self.pipe.taps.append(self._watch)

    @property
    def mech(self) -> DenseMechanism:
        """The proxy's mechanism (the study's mechanisms are all dense)."""
        return _dense(self.pipe.proxy.mechanism)

    @property
    def total_s(self) -> dict[int, float]:
        """Proxy + cloud seconds per answered step."""
        return {k: p + self.cloud_s[k] for k, p in self.proxy_s.items()}

    def _watch(self, traffic: CloudTraffic) -> None:
        """The pipeline's tap: per key epoch, the instances seen and the estimates published."""
        msg = traffic.message
        if isinstance(msg, QPStructure):
            self.structure = msg
            self.epochs.setdefault(msg.epoch, _EpochRecord())
            epoch = msg.epoch
        elif isinstance(msg, QPInstance):
            self.epochs[msg.epoch].instances += 1
            epoch = msg.epoch
        else:
            assert isinstance(msg, CloudAnswer)
            epoch = msg.key_epoch
        _record_estimates(self, epoch, self.eve(traffic), self.pipe.proxy.model)


def _record_estimates(v: _Variant, epoch: int, estimates: Sequence[Estimate], model: PlantModel) -> None:
    rec = v.epochs[epoch]
    for est in estimates:
        err = evaluate(est, model.A)["eig_rel_error"]
        if err is None or est.eigenvalues.size != model.n:
            err = math.inf  # a wrong order is not a recovery, whatever the matched part says
        if est.attack == "exact_spectrum":
            rec.exact_errors.append(float(err))
        elif est.attack == "theorem6":
            rec.theorem6_errors.append(float(err))


def _probe(v: _Variant, rec: _EpochRecord, model: PlantModel) -> None:
    """Offline: the exact-spectrum attack function on this epoch's first instances (see module doc)."""
    assert v.structure is not None
    try:
        res = exact_spectrum_attack(v.structure.G, rec.probe_es, N=v.N)
    except AttackRefused as exc:
        rec.probe = exc.condition
    except (ExactSpectrumError, np.linalg.LinAlgError) as exc:  # refused data; a numpy ValueError is a bug
        rec.probe = type(exc).__name__
    else:
        eig = np.asarray(res.estimates["eigenvalues"])
        lam = np.linalg.eigvals(model.A)
        rec.probe = (min(eig_error(lam, eig), eig_error(lam, -eig)) if eig.size == model.n else math.inf)
    rec.probe_es = []


def _step(v: _Variant, k: int, x: Array, z_ref: Array | None, model: PlantModel) -> None:
    """One MPC step of variant ``v`` at state ``x`` through its pipeline: the proxy's and the
    cloud's times, the accuracy against ``z_ref``, the eavesdropper (a tap) and the offline probe."""
    rec = v.pipe.step(k, x)  # the proxy rekeys first when the epoch is used up
    ans, dec = rec.answer, rec.decision
    if rec.structure_sent:
        v.adopt_s.append(rec.adopt_s)
    if not ans.ok:
        v.failures[f"cloud: {ans.status.value}"] += 1
    else:
        v.proxy_s[k] = rec.proxy_s
        v.cloud_s[k] = rec.cloud_s
        v.solve_s[k] = rec.solve_s
        if dec.local_fallback:
            v.failures["polish fell back"] += 1
        if dec.source != SOURCE_MPC:
            v.failures[f"proxy: {dec.reason.split(':')[0]}"] += 1
        if z_ref is not None and dec.z is not None and dec.z_raw is not None:
            v.accuracy.append(relative_error(dec.z, z_ref))
            v.accuracy_raw.append(relative_error(dec.z_raw, z_ref))
    if not v.attacked:
        return
    v.eve_s.append(rec.taps_s)
    inst = next(t.message for t in rec.traffic if t.kind == INSTANCE)
    assert isinstance(inst, QPInstance)
    er = v.epochs[inst.epoch]
    if er.probe is None:  # offline, outside the timed eavesdropper
        assert inst.e is not None
        er.probe_es.append(inst.e)
        if len(er.probe_es) == min(2, v.period or 2):
            _probe(v, er, model)


# -- summaries -------------------------------------------------------------------------------


def _dist_ms(values: Sequence[float]) -> dict[str, float | None]:
    """Median, p95, mean and max in milliseconds (``None`` for an empty sample)."""
    if not values:
        return {"median": None, "p95": None, "mean": None, "max": None, "count": 0}
    a = 1e3 * np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean()),
            "max": float(a.max()), "count": int(a.size)}


def _paired_ratio(num: dict[int, float], den: dict[int, float]) -> dict[str, float | None]:
    """Per-step ratios ``num_k / den_k`` over the steps both answered (same step, interleaved):
    their median, and the ratio of the means (the amortised cost ratio)."""
    steps = sorted(num.keys() & den.keys())
    if not steps:
        return {"median": None, "of_means": None}
    a, b = np.array([num[k] for k in steps]), np.array([den[k] for k in steps])
    return {"median": float(np.median(a / b)), "of_means": float(a.mean() / b.mean())}


def _finite_or_none(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _summarise(v: _Variant, fixed: _Variant, plain: _Variant, model: PlantModel) -> dict[str, Any]:
    epochs = list(v.epochs.values())
    eligible = [e for e in epochs if e.instances >= 3]
    broken = [e for e in epochs if any(err < BROKEN_TOL for err in e.exact_errors)]
    exact_best = [min(e.exact_errors) for e in epochs if e.exact_errors]
    t6 = [err for e in epochs for err in e.theorem6_errors]
    probes = [e.probe for e in epochs if e.probe is not None]
    probe_broken = [p for p in probes if isinstance(p, float) and p < BROKEN_TOL]
    probe_refused = Counter(p for p in probes if isinstance(p, str))
    rekeys = v.mech.rekey_seconds[1:]  # the first key is set up before the loop, as for every row
    out: dict[str, Any] = {
        "label": v.label,
        "mechanism": v.mech.name,
        "period": v.period,
        "epochs": len(v.mech.rekey_seconds),
        "steps_ok": len(v.proxy_s),
        "failures": dict(v.failures),
        "proxy_ms": _dist_ms(list(v.proxy_s.values())),
        "rekey_ms": _dist_ms(rekeys),
        "cloud_ms": _dist_ms(list(v.cloud_s.values())),
        "cloud_solve_ms": _dist_ms(list(v.solve_s.values())),
        "cloud_adopt_ms": _dist_ms(v.adopt_s),
        "total_ms": _dist_ms(list(v.total_s.values())),
        "total_vs_fixed_key": _paired_ratio(v.total_s, fixed.total_s),
        "total_vs_plain": _paired_ratio(v.total_s, plain.total_s),
        "proxy_vs_fixed_key": _paired_ratio(v.proxy_s, fixed.proxy_s),
        "cloud_vs_fixed_key": _paired_ratio(v.cloud_s, fixed.cloud_s),
        "accuracy_max": _finite_or_none(max(v.accuracy, default=None)),
        "accuracy_raw_max": _finite_or_none(max(v.accuracy_raw, default=None)),
        "accuracy_steps": len(v.accuracy),
    }
    if v.attacked:
        out["attack"] = {
            "epochs_with_3_instances": len(eligible),
            "exact_spectrum_broken": len(broken),
            # epochs with exact-spectrum answers none of which reached BROKEN_TOL (a wrong answer)
            "exact_spectrum_wrong": sum(1 for e in epochs if e.exact_errors and e not in broken),
            "exact_spectrum_runs": sum(len(e.exact_errors) for e in epochs),
            "exact_spectrum_best_error": _finite_or_none(min(exact_best, default=None)),
            "exact_spectrum_worst_error_broken": _finite_or_none(
                max((min(e.exact_errors) for e in broken), default=None)),
            "probe_instances": min(2, v.period or 2),
            "probe_broken": len(probe_broken),
            "probe_epochs": len(probes),
            "probe_refused": dict(probe_refused),
            "theorem6_estimates": len(t6),
            "theorem6_epochs": sum(1 for e in epochs if e.theorem6_errors),
            "theorem6_best_error": _finite_or_none(min(t6, default=None)),
            "refusals": sorted(v.eve.core.refusals),
            "eavesdropper_ms": _dist_ms(v.eve_s),
        }
    return out


# -- the study -------------------------------------------------------------------------------


def _seed_of(seed: int, N: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, N, index]).generate_state(1)[0])


def _warm_up(mpc: Any, N: int) -> None:
    """One untimed structure adoption and solve, so no row pays the process's first-call costs."""
    cloud = CloudService(eps=CLOUD_EPS)
    cloud.set_structure(0, mpc.H, mpc.G)
    cloud.solve(0, 0, mpc.linear_term(np.zeros(mpc.n)), mpc.rhs(np.zeros(mpc.n)))


def _dense(mech: object) -> DenseMechanism:
    """``mech`` as the dense mechanism the study compares (the study's mechanisms are all dense)."""
    if not isinstance(mech, DenseMechanism):
        raise TypeError(f"the rekey study needs a dense mechanism, got {type(mech).__name__}")
    return mech


def _pipeline(model: PlantModel, N: int, mechanism: str, period: int | None, seed: int) -> Pipeline:
    """One row's pipeline: a proxy with the paper's keys renewed every ``period`` instances, mapping
    answers back with the KKT polish on the plain problem (``local_polish``), and its own cloud."""
    proxy = ProxyCore(model, N, mechanism, seed=seed, rekey_every=period, local_polish=True)
    _dense(proxy.mechanism)
    return Pipeline(proxy, CloudService(eps=CLOUD_EPS))


def _run_horizon(model: PlantModel, N: int, periods: Sequence[int], steps: int, seed: int) -> dict[str, Any]:
    """All rows at horizon ``N``: the interleaved closed loop, then the summaries."""
    variants = [
        _Variant(f"k={k}", int(k), _pipeline(model, N, MECHANISM, int(k), _seed_of(seed, N, i)), N, attacked=True)
        for i, k in enumerate(periods)
    ]
    fixed = _Variant(FIXED_KEY, None, _pipeline(model, N, MECHANISM, None, _seed_of(seed, N, len(periods))), N,
                     attacked=True)
    plain = _Variant(PLAIN, None, _pipeline(model, N, PLAIN, None, _seed_of(seed, N, len(periods) + 1)), N,
                     attacked=False)
    rows = [*variants, fixed, plain]
    mpc = model.dense(N)
    reference = DenseMPCController(model, N, eps=REFERENCE_EPS)
    polisher = KKTPolisher(mpc.H, mpc.G)
    _warm_up(mpc, N)
    reference_failures = 0
    x = np.asarray(model.x0, dtype=np.float64).copy()
    t_start = time.perf_counter()
    for k in range(steps):
        ctrl = reference(k, x)
        res = reference.last_result
        z_ref: Array | None = None
        if res is not None and res.ok and not ctrl.fallback:
            pol = polisher.polish(res.x, mpc.linear_term(x), mpc.rhs(x))
            z_ref = pol.z if pol.refined else None
        if z_ref is None:
            reference_failures += 1
            u = np.asarray(ctrl.u, dtype=np.float64)
        else:
            u = np.clip(z_ref[: model.m], model.u_min, model.u_max)
        rot = k % len(rows)
        for v in rows[rot:] + rows[:rot]:
            _step(v, k, x, z_ref, model)
        x = model.A @ x + model.B @ (u + model.disturbance(k))
    elapsed = time.perf_counter() - t_start
    return {
        "N": N, "nv": int(mpc.H.shape[0]), "c": int(mpc.G.shape[0]), "steps": steps,
        "reference_failures": reference_failures, "seconds": elapsed,
        "rows": [_summarise(v, fixed, plain, model) for v in rows],
    }


def _excited_trajectory(model: Any, steps: int, rng: np.random.Generator) -> Array:
    """States ``x_0 … x_{steps−1}`` of ``x⁺ = A x + B u`` from ``model.x0`` with ``u`` uniform in the bounds."""
    lo = np.where(np.isfinite(model.u_min), model.u_min, -1.0)
    hi = np.where(np.isfinite(model.u_max), model.u_max, 1.0)
    X = np.empty((steps, model.n))
    x = np.asarray(model.x0, dtype=np.float64)
    for k in range(steps):
        X[k] = x
        x = model.A @ x + model.B @ rng.uniform(lo, hi)
    return X


# -- the attack alone per key epoch (moved from attacks/exact_spectrum.py, issue 13) -----------


def _collect_bounds(epochs: dict[int, tuple[Array, list[Array]]], traffic: CloudTraffic) -> None:
    """A pipeline tap: per key epoch, the structure's ``G̃`` and every instance's ``ẽ``."""
    msg = traffic.message
    if isinstance(msg, QPStructure):
        epochs.setdefault(msg.epoch, (msg.G, []))
    elif isinstance(msg, QPInstance) and msg.e is not None:
        epochs[msg.epoch][1].append(msg.e)


def rekey_study(model: Any, N: int, periods: Sequence[int] = (1, 2, 5, 10, 50), *, steps: int = 100,
                seed: int | None = None, states: object = None,
                distribution: Literal["paper", "orthogonal"] = "paper") -> list[dict[str, Any]]:
    """Experiment of the remark "Time-varying transformation": the attack per key epoch.

    For each rekey period ``K`` the proxy (``affine_permuted``, a fresh ``(R, r, P)`` every ``K``
    instances; the in-process :class:`~mpc_privacy_attack.system.pipeline.Pipeline` with the
    cloud) is fed ``states`` (``(steps, n)``; default: the
    model excited by inputs uniform in its bounds from ``model.x0``); the attack runs on
    every epoch's ``(G̃, ẽ_i)`` without the state dimension (the eavesdropper lacks it). Returns one
    summary per period: ``period``, ``epochs``, ``broken`` (epochs whose spectrum was recovered:
    eigenvalue error below :data:`BROKEN_TOL`, up to the global sign), ``wrong`` (answered with a
    larger error, a wrong number of eigenvalues counting as infinite), ``max_eig_rel_error`` over
    the broken ones and ``eig_rel_errors`` per epoch (``None``: refused, or infinite; ground truth
    from ``model.A``, an evaluation quantity outside the cloud's view) and ``refusals`` (failed
    condition → count). ``seed`` makes keys and excitation
    reproducible; ``None`` draws them from OS entropy.
    """
    rng = np.random.default_rng(seed)
    X = _excited_trajectory(model, steps, rng) if states is None else np.asarray(states, dtype=np.float64)
    lam = np.linalg.eigvals(model.A)
    out: list[dict[str, Any]] = []
    for K in periods:
        proxy = ProxyCore(model, N, "affine_permuted", distribution=distribution,
                          seed=None if seed is None else int(rng.integers(2**31)), rekey_every=int(K))
        epochs: dict[int, tuple[Array, list[Array]]] = {}  # epoch -> (G̃, [ẽ_i]): what the cloud saw
        pipe = Pipeline(proxy, taps=[partial(_collect_bounds, epochs)])
        for k, x in enumerate(X):
            pipe.step(k, x)  # the states are the excitation's, not the loop's: the inputs are not applied
        broken, wrong, worst = 0, 0, 0.0
        errors: list[float | None] = []  # per epoch: its error, None when refused or infinite
        refusals: Counter[str] = Counter()
        for G_t, es in epochs.values():
            try:
                # no n: the eavesdropper does not know the state dimension (issue 16)
                res = exact_spectrum_attack(G_t, es, N=N)
            except AttackRefused as exc:
                refusals[exc.condition] += 1
                errors.append(None)
                continue
            eig = res.estimates["eigenvalues"]
            err = min(eig_error(lam, eig), eig_error(lam, -eig))  # inf for a wrong number of eigenvalues
            errors.append(_finite_or_none(err))
            if err < BROKEN_TOL:  # scored by its error, not by "not refused"
                broken += 1
                worst = max(worst, err)
            else:
                wrong += 1
        out.append({"period": int(K), "epochs": len(epochs), "broken": broken, "wrong": wrong,
                    "max_eig_rel_error": worst if broken else None, "eig_rel_errors": errors,
                    "refusals": dict(refusals)})
    return out


def run_rekey_study(*, periods: Sequence[int] = (1, 2, 5, 10, 50), horizons: Sequence[int] = (20, 50),
                    steps: int = 200, seed: int = 0, quick: bool = False) -> dict[str, Any]:
    """Measure, per horizon ``N`` and rekey period ``k``, what the cloud recovers and what the proxy pays.

    ``periods``: rekey periods (instances per key) of ``affine_permuted`` (Remark "Time-varying
    transformation"); rows for a fixed key (``period = None``, label ``"inf"``) and for the
    ``plain`` mechanism are always added. ``horizons``: MPC horizons ``N`` (the QP has ``Nm``
    variables and ``2N(m+p)`` rows). ``steps``: closed-loop steps (instances) per horizon.
    ``seed``: keys are drawn reproducibly from it. ``quick``: smoke-test sizes, horizons
    :data:`QUICK_HORIZONS` and at most :data:`QUICK_STEPS` steps (the periods are kept).

    Returns a JSON-serialisable dict: ``config``, ``environment`` (BLAS limited, load average,
    ``machine``: :func:`mpc_privacy_attack.studies.results.environment`) and ``horizons`` — per
    ``N`` a list of ``rows`` (see :func:`_summarise`: epochs, attack
    outcome, proxy / rekey / cloud milliseconds as median, p95, mean, max; paired per-step cost
    ratios against the fixed key and the plain mechanism; the solution accuracy).
    """
    periods = tuple(int(k) for k in periods)
    if not periods or any(k < 1 for k in periods) or len(set(periods)) != len(periods):
        raise RekeyStudyError(f"periods must be distinct integers >= 1, got {periods}")
    if quick:
        horizons, steps = QUICK_HORIZONS, min(int(steps), QUICK_STEPS)
    horizons = tuple(int(N) for N in horizons)
    if not horizons or any(N < 1 for N in horizons):
        raise RekeyStudyError(f"horizons must be integers >= 1, got {horizons}")
    if int(steps) < 3:
        raise RekeyStudyError(f"steps must be >= 3 (the exact-spectrum attack waits for 3), got {steps}")
    model = load_model()
    machine = results_md.environment()  # date, CPU, cores, git commit of this run (for the markdown)
    t0 = time.perf_counter()
    load_before = os.getloadavg()
    with _single_threaded_blas() as blas:
        limited = blas.get_original_num_threads().get("blas") is not None
        results = [_run_horizon(model, N, periods, int(steps), seed) for N in horizons]
    return {
        "config": {"periods": list(periods), "horizons": list(horizons), "steps": int(steps), "seed": seed,
                   "quick": quick, "mechanism": MECHANISM, "model": model.name, "scenario": model.scenario.name,
                   "n": model.n, "m": model.m, "p": model.p, "broken_tol": BROKEN_TOL,
                   "cloud_eps": CLOUD_EPS, "reference_eps": REFERENCE_EPS},
        "environment": {"blas_single_threaded": limited, "loadavg_before": list(load_before),
                        "loadavg_after": list(os.getloadavg()), "cpu_count": os.cpu_count(),
                        "seconds": time.perf_counter() - t0, "machine": machine},
        "horizons": results,
    }


# -- output ----------------------------------------------------------------------------------


def _f(value: float | None, fmt: str = ".2f") -> str:
    return "—" if value is None else format(value, fmt)


def _e(value: float | None) -> str:
    return "—" if value is None else f"{value:.1e}"


def format_table(result: dict[str, Any]) -> str:
    """The study as a markdown table: mechanism × rekey period → what the cloud recovers and the cost.

    Times are milliseconds per step (median, p95 in parentheses); "× fixed key" and "× plain" are
    ratios of mean total cost (proxy + cloud) per step, so the rekeys are amortised in them.
    """
    cfg = result["config"]
    head = ("| N | mechanism | rekey every | epochs | exact spectrum: epochs broken (live, ≥ 3 inst.) "
            "| same attack on 2 inst./key (offline) | Theorem 6 best eig. error "
            "| proxy ms/step | rekey ms | cloud ms/step | of which adopt ms | total ms/step (mean) "
            "| × fixed key | × plain | max rel. error z (polished / raw) |")
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for hz in result["horizons"]:
        for row in hz["rows"]:
            att = row.get("attack")
            if att is None:
                broken = probe = t6 = "n/a (no key)"
            else:
                broken = f"{att['exact_spectrum_broken']}/{row['epochs']}"
                if att["exact_spectrum_broken"]:
                    broken += f" (err ≤ {_e(att['exact_spectrum_worst_error_broken'])})"
                probe = f"{att['probe_broken']}/{att['probe_epochs']}"
                if att["probe_refused"]:
                    probe += " (refused: " + ", ".join(sorted(att["probe_refused"])) + ")"
                if not att["theorem6_estimates"]:
                    t6 = "none (I < n+3)"
                elif att["theorem6_best_error"] is None:
                    t6 = "wrong order only"
                else:
                    t6 = _e(att["theorem6_best_error"])
            period = "∞" if row["period"] is None else str(row["period"])
            if row["label"] == PLAIN:
                period = "—"
            p, c, r, a, t = (row[k] for k in ("proxy_ms", "cloud_ms", "rekey_ms", "cloud_adopt_ms", "total_ms"))
            lines.append(
                f"| {hz['N']} | {row['mechanism']} | {period} | {row['epochs']} | {broken} | {probe} | {t6} "
                f"| {_f(p['median'])} ({_f(p['p95'])}) | {_f(r['median'])} "
                f"| {_f(c['median'])} ({_f(c['p95'])}) | {_f(a['median'])} | {_f(t['mean'])} "
                f"| {_f(row['total_vs_fixed_key']['of_means'])} | {_f(row['total_vs_plain']['of_means'])} "
                f"| {_e(row['accuracy_max'])} / {_e(row['accuracy_raw_max'])} |")
    env = result["environment"]
    lines.append("")
    lines.append(f"{cfg['model']} ({cfg['scenario']} scenario), {cfg['steps']} steps per horizon, seed {cfg['seed']}; "
                 f"broken = eigenvalue error < {cfg['broken_tol']:g} (up to the global sign); "
                 f"BLAS single-threaded: {env['blas_single_threaded']}; load average "
                 f"{env['loadavg_before'][0]:.2f} → {env['loadavg_after'][0]:.2f}; {env['seconds']:.0f} s.")
    return "\n".join(lines)


def format_markdown(result: dict[str, Any]) -> str:
    """The result file of ``make rekey-study`` (``doc/results/rekey-study.md``): a header with the
    date, machine and git commit of the run, then :func:`format_table`."""
    cfg = result["config"]
    lines = results_md.header("Rekey study: what time-varying keys defend, and what they cost",
                              result.get("environment", {}).get("machine"), "make rekey-study")
    lines += [f"Periods {cfg['periods']}, horizons {cfg['horizons']}, {cfg['steps']} steps, seed {cfg['seed']}"
              f"{' (quick)' if cfg.get('quick') else ''}; mechanism `{cfg['mechanism']}`; every row runs through "
              "the in-process pipeline (proxy core → cloud service → eavesdropper tap).", "", format_table(result)]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mpc_privacy_attack.studies.rekey [--out FILE.json] [--quick] …``: run, print, write."""
    ap = argparse.ArgumentParser(prog="python -m mpc_privacy_attack.studies.rekey",
                                 description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="write the full result as JSON here")
    ap.add_argument("--periods", type=int, nargs="+", default=[1, 2, 5, 10, 50], help="rekey periods k")
    ap.add_argument("--horizons", type=int, nargs="+", default=[20, 50], help="MPC horizons N")
    ap.add_argument("--steps", type=int, default=200, help="closed-loop steps per horizon")
    ap.add_argument("--seed", type=int, default=0, help="seed of the keys")
    ap.add_argument("--quick", action="store_true", help=f"smoke test: N = {QUICK_HORIZONS}, ≤ {QUICK_STEPS} steps")
    ap.add_argument("--markdown", type=Path, default=None,
                    help="also write the result file (date, machine, commit, table) here")
    args = ap.parse_args(argv)
    try:
        result = run_rekey_study(periods=args.periods, horizons=args.horizons, steps=args.steps, seed=args.seed,
                                 quick=args.quick)
    except RekeyStudyError as exc:
        ap.error(str(exc))
    print(format_table(result))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results_md.jsonable(result), indent=2, allow_nan=False) + "\n", encoding="utf-8")
        print(f"\nwritten {args.out}")
    if args.markdown is not None:
        results_md.write(args.markdown, format_markdown(results_md.jsonable(result)))
        print(f"written {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
