"""Measurement of issue 15: what the cloud delivers, how often the proxy certifies it, and what it costs.

:func:`measure_certificates` runs, for every dense mechanism × cloud back-end × horizon, the
cloud's path (back-end on the transformed QP, then :class:`~mpc_privacy_cloud.qp.refine.CloudRefiner`)
and the proxy's path (:class:`~mpc_privacy_plant.certificate.KKTCertifier`), on states along a
closed-loop trajectory of the plant (plus random states in the operating range, where more
constraints are active), and compares the mapped-back primal with an independent reference: the
plain dense QP solved by DAQP and by Clarabel at tight settings, which must agree.

Command (the table of the note)::

    python -c "from mpc_privacy_plant.certificate_study import main; main()"

No rclpy. The keys stay inside the mechanisms; only errors, fractions and timings come out.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.protocol import cloud_qp_data
from mpc_privacy_cloud.qp import DEFAULT_EPS, make_qp_solver
from mpc_privacy_cloud.qp.refine import CloudRefiner
from mpc_privacy_plant.certificate import KKTCertifier
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.errors import ReferenceSolveError
from mpc_privacy_plant.mechanisms.dense import DenseMechanism, relative_error
from mpc_privacy_plant.mechanisms.keys import DenseKey
from mpc_privacy_plant.models import PlantModel, load_model

Array = NDArray[np.float64]

__all__ = [
    "DENSE_MECHANISMS",
    "REFERENCE_AGREEMENT",
    "CertificateRow",
    "ReferenceError",
    "main",
    "measure_certificates",
    "reference_solution",
    "study_states",
]

#: The dense mechanisms of the study (the rekeyed variants share their keys' distribution).
DENSE_MECHANISMS = ("dense", "dense_full", "dense_permuted", "affine", "affine_permuted", "affine_permuted_scaled")
#: Largest relative disagreement allowed between the two reference solves of the plain problem.
#: The plain H has cond 1.4 … 68 at N = 5 … 100; Clarabel at eps 1e−12 is accurate to ≈ 1e−10 there
#: (its stopping rule is relative to the data, ‖q‖ ≈ 1), DAQP is exact on its active set (≈ 1e−15).
#: 1e−8 leaves two orders for Clarabel and still proves that both found the same optimum.
REFERENCE_AGREEMENT = 1e-8
_CLOUD_OPTIONS: dict[str, dict[str, float | int]] = {  # CloudService's defaults
    "clarabel": {"eps": DEFAULT_EPS, "max_iter": 200},
    "daqp": {"eps": DEFAULT_EPS, "max_iter": 1000},
}


#: The historical name of :class:`~mpc_privacy_plant.errors.ReferenceSolveError` (the two reference
#: solves of the plain problem disagree, or one failed); it shadows a built-in, so new code uses the other.
ReferenceError = ReferenceSolveError


@dataclass(frozen=True)
class CertificateRow:
    """One mechanism × back-end × horizon of :func:`measure_certificates` (errors are relative:
    ``‖z − z_ref‖₂ / max(1, ‖z_ref‖₂)``, maxima over the states; times in ms, median and p95).

    ``cloud_error``: the refined cloud answer mapped back (``Rζ + r``), before anything the proxy
    does; ``cloud_error_raw``: the back-end's own answer mapped back (no refinement);
    ``certified_fraction``: refined answers the proxy certified; ``raw_certified_fraction``: raw
    back-end answers (with the back-end's duals) the proxy certified; ``cloud_certified_fraction``:
    answers the cloud's refinement certified; ``floor``: ``2.2e−16·κ(R)²·κ(H)``, the conditioning
    indicator of the accuracy the transformed data allow (the rounding of ``H̃ = RᵀHR`` seen in the
    plain problem; see :mod:`mpc_privacy_cloud.qp.refine`); ``error_bound``: the largest
    a-posteriori bound of a certificate (absolute, ``‖z − z*‖₂``).
    """

    mechanism: str
    backend: str
    N: int
    states: int
    cond_H: float
    cond_R: float
    cond_H_tilde: float
    floor: float
    reference_disagreement: float
    cloud_error_raw: float
    cloud_error: float
    cloud_error_median: float
    cloud_certified_fraction: float
    certified_fraction: float
    raw_certified_fraction: float
    error_bound: float
    backend_ms: tuple[float, float]
    refine_ms: tuple[float, float]
    check_ms: tuple[float, float]
    local_solve_ms: tuple[float, float]


def study_states(model: PlantModel, N: int, trajectory: int = 63, random: int = 0, seed: int = 0) -> list[Array]:
    """``trajectory`` states of the plain closed loop from the model's ``x0`` and ``random`` states
    uniform in ``[−3, 3]ⁿ`` (the operating range of the quadruple tank; more constraints active)."""
    states: list[Array] = []
    if trajectory > 0:
        states.extend(np.array(x) for x in run_closed_loop(model, N, trajectory).x[:trajectory])
    rng = np.random.default_rng(seed)
    states.extend(rng.uniform(-3.0, 3.0, model.n) for _ in range(random))
    return states


def reference_solution(H: Array, G: Array, pairs: Iterable[tuple[Array, Array]]) -> tuple[list[Array], float]:
    """Independent optimisers of ``min ½zᵀHz + qᵀz s.t. Gz ≤ e`` for every ``(q, e)``: DAQP, checked
    against Clarabel at eps 1e−12 (:data:`REFERENCE_AGREEMENT`). Returns DAQP's solutions and the
    largest disagreement; raises :class:`ReferenceError` when they disagree."""
    daqp = make_qp_solver("daqp", H, G, eps=1e-12, max_iter=5000)
    clar = make_qp_solver("clarabel", H, G, eps=1e-12, max_iter=1000)
    out: list[Array] = []
    worst = 0.0
    for q, e in pairs:
        a, b = daqp.solve(q, e), clar.solve(q, e)
        if not (a.ok and b.ok):
            raise ReferenceError(f"reference solve failed: daqp {a.status.value}, clarabel {b.status.value}")
        dis = relative_error(b.x, a.x)
        if dis > REFERENCE_AGREEMENT:
            raise ReferenceError(f"DAQP and Clarabel disagree on the plain problem by {dis:.2e}")
        worst = max(worst, dis)
        out.append(a.x)
    return out, worst


def _current_key(mech: DenseMechanism) -> DenseKey:
    """The key of the mechanism's current epoch (proxy-internal; never leaves this module).

    DenseMechanism exposes no key accessor yet (integration plan: ``certifier_of(instance)``).
    """
    return mech._epochs.current.key


def _ms(values: Sequence[float]) -> tuple[float, float]:
    arr = 1e3 * np.asarray(values, dtype=np.float64)
    return (float(np.median(arr)), float(np.percentile(arr, 95))) if arr.size else (math.nan, math.nan)


def measure_certificates(*, model: PlantModel | None = None, mechanisms: Sequence[str] = DENSE_MECHANISMS,
                         backends: Sequence[str] = ("clarabel", "daqp"), horizons: Sequence[int] = (5, 20, 50, 100),
                         trajectory: int = 63, random: int = 20, seed: int = 1) -> list[CertificateRow]:
    """Rows mechanism × back-end × N of issue 15 (see :class:`CertificateRow`).

    ``seed`` fixes the mechanisms' keys (paper distribution) and the random states; ``trajectory``
    and ``random`` give the states (:func:`study_states`). The back-ends run with the cloud's
    default settings (``CloudService``); the local solve is DAQP on the plain problem, one
    workspace reused over the states (warm-started, as a local controller would run it).
    """
    model = load_model() if model is None else model
    rows: list[CertificateRow] = []
    for N in horizons:
        mpc = model.dense(N)
        xs = study_states(model, N, trajectory, random, seed)
        pairs = [(mpc.linear_term(x), mpc.rhs(x)) for x in xs]
        z_ref, disagreement = reference_solution(mpc.H, mpc.G, pairs)
        local = make_qp_solver("daqp", mpc.H, mpc.G, eps=DEFAULT_EPS)
        local_times = []
        for q, e in pairs:
            t0 = time.perf_counter()
            local.solve(q, e)
            local_times.append(time.perf_counter() - t0)
        cond_H = float(np.linalg.cond(mpc.H))
        for name in mechanisms:
            for backend in backends:
                mech = DenseMechanism(name, mpc, spec="paper", seed=seed, refine=False)
                structure = mech.structure()
                key = _current_key(mech)  # the variants studied here never rekey
                solver = make_qp_solver(backend, structure.H, structure.G, **_CLOUD_OPTIONS[backend])
                refiner = CloudRefiner(structure.H, structure.G)
                certifier = KKTCertifier(mpc.H, mpc.G, key)
                err_raw, err, bounds = [], [], []
                n_cloud = n_cert = n_raw = 0
                t_back, t_ref, t_chk = [], [], []
                for k, (x, (q, e)) in enumerate(zip(xs, pairs, strict=True)):
                    inst = mech.instance(k, x)
                    _, f_t, _, e_t = cloud_qp_data(structure, inst)
                    res = solver.solve(f_t, e_t)
                    t_back.append(res.solve_time)
                    t0 = time.perf_counter()
                    ans = refiner.refine(res.x, res.y, f_t, e_t)
                    t_ref.append(time.perf_counter() - t0)
                    n_cloud += ans.certified
                    t0 = time.perf_counter()
                    cert = certifier.check(ans.zeta, ans.duals, q, e)
                    t_chk.append(time.perf_counter() - t0)
                    n_cert += cert.certified
                    if cert.certified:
                        bounds.append(cert.error_bound)
                    n_raw += certifier.check(res.x, res.y, q, e).certified
                    err.append(relative_error(key.R @ ans.zeta + key.r, z_ref[k]))
                    err_raw.append(relative_error(key.R @ res.x + key.r, z_ref[k]))
                cond_R = certifier.key_conditioning
                count = len(xs)
                rows.append(CertificateRow(
                    mechanism=name, backend=backend, N=N, states=count, cond_H=cond_H, cond_R=cond_R,
                    cond_H_tilde=float(np.linalg.cond(structure.H)), floor=2.2e-16 * cond_R**2 * cond_H,
                    reference_disagreement=disagreement, cloud_error_raw=float(max(err_raw)),
                    cloud_error=float(max(err)), cloud_error_median=float(np.median(err)),
                    cloud_certified_fraction=n_cloud / count, certified_fraction=n_cert / count,
                    raw_certified_fraction=n_raw / count,
                    error_bound=float(max(bounds)) if bounds else math.nan,
                    backend_ms=_ms(t_back), refine_ms=_ms(t_ref), check_ms=_ms(t_chk),
                    local_solve_ms=_ms(local_times)))
    return rows


def format_rows(rows: Sequence[CertificateRow]) -> str:
    """A plain-text (Markdown) table of ``rows``."""
    head = ("| mechanism | back-end | N | κ(R) | κ(H̃) | floor | cloud_error raw | cloud_error | cert. (cloud) "
            "| certified | raw certified | back-end ms | refine ms | check ms | local DAQP ms |")
    lines = [head, "|" + "---|" * 15]
    for r in rows:
        lines.append(
            f"| {r.mechanism} | {r.backend} | {r.N} | {r.cond_R:.1e} | {r.cond_H_tilde:.1e} | {r.floor:.1e} "
            f"| {r.cloud_error_raw:.1e} | {r.cloud_error:.1e} | {r.cloud_certified_fraction:.2f} "
            f"| {r.certified_fraction:.2f} | {r.raw_certified_fraction:.2f} "
            f"| {r.backend_ms[0]:.2f} | {r.refine_ms[0]:.2f} / {r.refine_ms[1]:.2f} "
            f"| {r.check_ms[0]:.3f} / {r.check_ms[1]:.3f} | {r.local_solve_ms[0]:.3f} / {r.local_solve_ms[1]:.3f} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Print the table of :func:`measure_certificates` (``argv``: horizons, default 5 20 50 100)."""
    args = list(sys.argv[1:] if argv is None else argv)
    horizons = tuple(int(a) for a in args) or (5, 20, 50, 100)
    rows = measure_certificates(horizons=horizons)
    print(format_rows(rows))
    print(json.dumps([asdict(r) for r in rows]))


if __name__ == "__main__":
    main()
