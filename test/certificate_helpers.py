"""Shared by test_cloud_refine.py and test_certificate.py: one mechanism × horizon with its cloud data.

A :class:`Case` holds a dense mechanism with a paper key (fixed seed), a few states (along the
plain closed loop and random ones in the operating range, where constraints are active), the
transformed instances the cloud receives, the plain data the proxy knows and an independent
reference optimiser (DAQP on the plain problem, checked against Clarabel at eps 1e−12 by
:func:`~mpc_privacy_plant.certificate_study.reference_solution`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from mpc_privacy_cloud.protocol import QPStructure, cloud_qp_data
from mpc_privacy_cloud.qp import make_qp_solver
from mpc_privacy_cloud.qp.refine import CloudRefiner
from mpc_privacy_plant.certificate_study import reference_solution, study_states
from mpc_privacy_plant.mechanisms import DenseKey, DenseMechanism
from mpc_privacy_plant.models import load_model

MODEL = load_model()
MECHANISMS = ("dense", "dense_full", "dense_permuted", "affine", "affine_permuted", "affine_permuted_scaled")
BACKENDS = ("clarabel", "daqp")
#: The cloud's default back-end settings (CloudService).
CLOUD_OPTIONS = {"clarabel": {"eps": 1e-9, "max_iter": 200}, "daqp": {"eps": 1e-9, "max_iter": 1000}}
SEED = 1


@dataclass
class Case:
    """One mechanism at one horizon: plain data, key, cloud data and reference (lists per state)."""

    name: str
    N: int
    H: np.ndarray
    G: np.ndarray
    structure: QPStructure
    key: DenseKey
    states: list[np.ndarray]
    plain: list[tuple[np.ndarray, np.ndarray]]  # (q, e) per state
    cloud: list[tuple[np.ndarray, np.ndarray]]  # (f̃, ẽ) per state
    z_ref: list[np.ndarray]
    active: list[int]  # active rows of the reference optimum per state


@lru_cache(maxsize=64)
def case(name: str, N: int, trajectory: int = 4, random: int = 4) -> Case:
    """The :class:`Case` of mechanism ``name`` at horizon ``N`` (cached)."""
    mpc = MODEL.dense(N)
    mech = DenseMechanism(name, mpc, spec="paper", seed=SEED, refine=False)
    structure = mech.structure()
    key = mech._epochs.current.key  # test access to the proxy's key (DenseMechanism has no accessor)
    xs = study_states(MODEL, N, trajectory, random, seed=SEED)
    plain = [(mpc.linear_term(x), mpc.rhs(x)) for x in xs]
    cloud = []
    for k, x in enumerate(xs):
        _, f_t, _, e_t = cloud_qp_data(structure, mech.instance(k, x))
        cloud.append((f_t, e_t))
    z_ref, _ = reference_solution(mpc.H, mpc.G, plain)
    active = [int(np.sum(mpc.G @ z - e >= -1e-9)) for z, (_, e) in zip(z_ref, plain, strict=True)]
    return Case(name, N, mpc.H, mpc.G, structure, key, xs, plain, cloud, z_ref, active)


@lru_cache(maxsize=128)
def cloud_answers(name: str, N: int, backend: str) -> list[tuple[object, object]]:
    """``(back-end QPResult, RefinedAnswer)`` per state of :func:`case` (the cloud's path)."""
    c = case(name, N)
    solver = make_qp_solver(backend, c.structure.H, c.structure.G, **CLOUD_OPTIONS[backend])
    refiner = CloudRefiner(c.structure.H, c.structure.G)
    out = []
    for f_t, e_t in c.cloud:
        res = solver.solve(f_t, e_t)
        out.append((res, refiner.refine(res.x, res.y, f_t, e_t)))
    return out


def relative(z: np.ndarray, z_ref: np.ndarray) -> float:
    """``‖z − z_ref‖₂ / max(1, ‖z_ref‖₂)`` (the issue's measure)."""
    return float(np.linalg.norm(z - z_ref)) / max(1.0, float(np.linalg.norm(z_ref)))


def floor_indicator(c: Case) -> float:
    """``2.2e−16·κ(R)²·κ(H)``: the conditioning of the mapped-back primal (module refine.py)."""
    return 2.2e-16 * float(np.linalg.cond(c.key.R)) ** 2 * float(np.linalg.cond(c.H))
