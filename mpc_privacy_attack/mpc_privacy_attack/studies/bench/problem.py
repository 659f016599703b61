"""One problem family measured side by side: cloud back-ends, proxy and eavesdroppers at one horizon.

Shared by the sections ``cloud`` (quadruple tank, every horizon) and ``random_n`` (random plants at
one horizon). No rclpy import.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_attack.attacks import AttackRefused, Theorem5Stream
from mpc_privacy_attack.eavesdropper_core import EXACT_SPECTRUM_INSTANCES
from mpc_privacy_attack.studies.bench.backends import Reference, make_backend
from mpc_privacy_attack.studies.bench.config import CLOUD_BACKEND, PROBLEMS, BenchError
from mpc_privacy_attack.studies.bench.stats import dist, error_summary, ratio_dist
from mpc_privacy_attack.system.pipeline import ANSWER, INSTANCE, STRUCTURE, CloudTraffic, EavesdropperTap
from mpc_privacy_cloud.protocol import AnswerStatus, CloudAnswer, QPInstance, QPStructure
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.mechanisms.dense import DenseMechanism, relative_error
from mpc_privacy_plant.mechanisms.keys import DistributionName
from mpc_privacy_plant.models import PlantModel

Array = NDArray[np.float64]

__all__ = ["backend_choice", "distribution", "flat_medians", "measure_problem", "summarise_problem"]


def distribution(name: str) -> DistributionName:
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
                    mechanism: str = "affine_permuted", distribution_name: str = "paper",
                    seed: int = 0, peer_samples: int | None = None) -> dict[str, Any]:
    """Cloud, proxy and eavesdropper figures of one plant at horizon ``N``.

    A closed loop of ``samples`` steps is run on the certified reference input (so consecutive
    instances obey the plant dynamics, as the Theorem 6 stream expects); at each of the first
    ``peer_samples`` steps (default all) every back-end solves the plain and the transformed
    instance, in an order rotated per step (later steps: the cloud's Clarabel only); the
    proxy builds the instance and maps the cloud's (Clarabel) answer back; the eavesdroppers
    (:class:`~mpc_privacy_attack.system.pipeline.EavesdropperTap`, fed what the cloud would see)
    update. Returns the raw per-figure distributions (see
    :func:`~mpc_privacy_attack.studies.bench.runner.run_bench` for the keys).
    """
    mpc = model.dense(N)
    spec = distribution(distribution_name)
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
    reference = Reference(mpc.H, mpc.G)
    plain_eve = EavesdropperTap()  # Theorem 3 on the plain mechanism's stream
    plain_eve(CloudTraffic(-1, STRUCTURE, N, QPStructure(mechanism="plain", epoch=0, horizon=N, H=mpc.H, G=mpc.G)))
    eve = EavesdropperTap()  # exact spectrum and Theorem 6 on the transformed stream
    eve(CloudTraffic(-1, STRUCTURE, N, structure))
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
        plain_seen = CloudTraffic(k, INSTANCE, N, QPInstance(k, 0, f=q, e=b))
        out3, t3 = _timed(partial(plain_eve, plain_seen))
        attacks["theorem3"].append((t3, t_plain, bool(out3)))

        def _t5(q: Array = q) -> bool:
            t5.update(q)
            try:
                t5.estimate()
            except (AttackRefused, np.linalg.LinAlgError):  # a refusal; a ValueError here is a bug
                return False
            return True

        ok5, t5_s = _timed(_t5)
        attacks["theorem5"].append((t5_s, t_plain, ok5))
        out_es, t_es = _timed(partial(eve, CloudTraffic(k, INSTANCE, N, inst)))
        if k < EXACT_SPECTRUM_INSTANCES:  # the one-off attack is tried on the first instances of a key
            exact_spectrum.append((t_es, t_tr, any(e.attack == "exact_spectrum" for e in out_es)))
        if zeta_cloud is not None:
            answer = CloudAnswer(k, inst.epoch, AnswerStatus.SOLVED, zeta=zeta_cloud, solve_time=t_tr,
                                 key_id=inst.key_id)
            out6, t6 = _timed(partial(eve, CloudTraffic(k, ANSWER, N, answer)))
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
    """The JSON figures (``cloud``, ``proxy``, ``eavesdropper``) of one :func:`measure_problem` result."""
    t, e = raw["times"], raw["errors"]
    cloud_t = {b: {p: dist(t[(b, p)]) for p in PROBLEMS} for b in backends}
    cloud = {
        "nv": raw["nv"], "c": raw["c"], "samples": raw["samples"], "peer_samples": raw["peer_samples"],
        "reference_certified_fraction": raw["reference_certified"] / max(1, raw["reference_total"]),
        "solve_ms": cloud_t,
        "setup_ms": {b: {p: 1e3 * raw["setup"][b][p] for p in PROBLEMS} for b in backends},
        "error": {b: {p: error_summary(e[(b, p)]) for p in PROBLEMS} for b in backends},
        "solved_fraction": {b: {p: raw["solved"][(b, p)] / max(1, len(t[(b, p)])) for p in PROBLEMS}
                            for b in backends},
        "ratio_transformed_plain": {b: ratio_dist(t[(b, "transformed")], t[(b, "plain")]) for b in backends},
        "ratio_faer_qdldl": {p: ratio_dist(t[("clarabel_faer", p)], t[("clarabel_qdldl", p)]) for p in PROBLEMS}
        if "clarabel_faer" in backends else None,
        "ratio_clarabel_daqp": {p: ratio_dist(t[(CLOUD_BACKEND, p)], t[("daqp", p)]) for p in PROBLEMS}
        if "daqp" in backends else None,
        "ratio_clarabel_osqp": {p: ratio_dist(t[(CLOUD_BACKEND, p)], t[("osqp", p)]) for p in PROBLEMS}
        if "osqp" in backends else None,
    }
    solve_tr = t[(CLOUD_BACKEND, "transformed")]
    med_solve = float(np.median(solve_tr)) if solve_tr else math.nan
    proxy = {}
    for name, vals in (("instance", raw["proxy"]["instance"]), ("recover", raw["proxy"]["recover"]),
                       ("polish", raw["proxy"]["polish"]), ("rekey", raw["rekey"]), ("cloud_adopt", raw["adopt"])):
        proxy[name] = {"ms": dist(vals), "fraction_of_solve": dist([v / med_solve for v in vals], scale=1.0)}
    attacks = {}
    for name, records in raw["attacks"].items():
        if not records:
            continue
        # the live cost is that of updates that publish an estimate; refusals (too few instances
        # yet) return early and are reported apart
        estimating = [r for r in records if r[2]]
        used = estimating or records
        attacks[name] = {"update_ms": dist([r[0] for r in used]),
                         "fraction_of_solve": ratio_dist([r[0] for r in used], [r[1] for r in used]),
                         "refused_update_ms": dist([r[0] for r in records if not r[2]]),
                         "updates": len(records), "estimates": len(estimating), "estimating": bool(estimating),
                         "one_shot": name == "exact_spectrum"}
    return {"cloud": cloud, "proxy": proxy, "eavesdropper": attacks}


def flat_medians(section: dict[str, Any]) -> dict[str, float | None]:
    """Figure name → median (ms) of one horizon's / one n's summary (for the growth exponents)."""
    out: dict[str, float | None] = {}
    for b, per in section["cloud"]["solve_ms"].items():
        for p, d in per.items():
            out[f"cloud.{b}.{p}"] = d["median"]
    for name, fig in section["proxy"].items():
        out[f"proxy.{name}"] = fig["ms"]["median"]
    for name, fig in section["eavesdropper"].items():
        # refusals (no estimate at this size) cost nothing like an estimate: left out of the fit
        out[f"eavesdropper.{name}"] = fig["update_ms"]["median"] if fig["estimating"] else None
    return out


def backend_choice(cloud: dict[Any, Any]) -> dict[str, Any]:
    """Whether DAQP may be the cloud's second back-end: it must solve every transformed instance and
    be no less accurate than Clarabel on them (worst error over all horizons, same reference)."""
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
