"""The QP back-ends the bench compares, all taken from the registry of :mod:`mpc_privacy_cloud.qp`.

Bench back-end names: the cloud's own back-ends (``backend_info(name).cloud``), Clarabel once per
LDL method (``clarabel_qdldl``, ``clarabel_faer``), each run as the cloud runs it
(:class:`CloudBackend`: a :class:`~mpc_privacy_cloud.service.CloudService` with the cloud node's
defaults); and every other registered back-end installed here (OSQP: :class:`PeerBackend`), built
by :func:`~mpc_privacy_cloud.qp.make_qp_solver` at the cloud's tolerance. No rclpy import.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import metadata
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_attack.studies.bench.config import REFERENCE_EPS, BenchError
from mpc_privacy_attack.studies.bench.stats import jsonable
from mpc_privacy_cloud.qp import DEFAULT_EPS, QPStatus, available, backend_info, backends, make_qp_solver
from mpc_privacy_cloud.service import CloudService, StructureError
from mpc_privacy_plant.mechanisms.refine import KKTPolisher

Array = NDArray[np.float64]

__all__ = ["CloudBackend", "PeerBackend", "Reference", "available_backends", "backend_settings",
           "bench_backends", "make_backend", "peers_available"]

#: Clarabel's LDL methods, each a bench back-end of its own (the cloud's ``direct_solve_method``).
CLARABEL_METHODS = ("qdldl", "faer")
#: Seconds an optional peer may take per solve (OSQP at 1e-9 can take long at N = 200).
PEER_TIME_LIMIT = 20.0


def _cloud_variants() -> dict[str, tuple[str, str]]:
    """Bench back-end → (the cloud's ``solver`` parameter, its ``direct_solve_method``)."""
    out: dict[str, tuple[str, str]] = {}
    for name in backends():
        if not backend_info(name).cloud:
            continue
        if name == "clarabel":
            out.update({f"clarabel_{m}": ("clarabel", m) for m in CLARABEL_METHODS})
        else:
            out[name] = (name, "qdldl")
    return out


def bench_backends() -> tuple[str, ...]:
    """Every bench back-end name the registry defines (installed or not), cloud's first."""
    return (*_cloud_variants(), *(n for n in backends() if not backend_info(n).cloud))


def available_backends() -> list[str]:
    """The bench back-ends that can run here (the cloud's whose package is installed, installed peers)."""
    here = set(available())
    return [b for b, (solver, _) in _cloud_variants().items() if solver in here] + [
        n for n in backends() if not backend_info(n).cloud and n in here]


def peers_available() -> dict[str, str | None]:
    """Version of each registered back-end's package besides the default one, ``None`` when absent."""
    out: dict[str, str | None] = {}
    for name in backends()[1:]:
        info = backend_info(name)
        if not info.available:
            out[name] = None
            continue
        try:
            out[name] = metadata.version(info.module)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


@dataclass(frozen=True)
class Answer:
    """One solve: ``x`` (NaN when unusable), whether it is usable, and its seconds."""

    x: Array
    ok: bool
    seconds: float


class CloudBackend:
    """The cloud's own solve path: a :class:`CloudService` built as the cloud node builds it.

    ``CloudService(backend=…, direct_solve_method=…)`` with every other setting at the cloud's
    default (eps 1e-9, max_iter 200, no time limit); the structure is adopted with
    :meth:`CloudService.set_structure` (so the service picks and configures the solver object, e.g.
    ``DaqpQPSolver`` for ``--solver daqp``) and each instance is answered by
    :meth:`CloudService.solve`. Time = the back-end's update + solve wall time
    (``CloudAnswer.solve_time``, what the cloud reports on ``/cloud/qp_solution``).

    Raises BenchError when the cloud refuses the structure or falls back to another back-end.
    """

    def __init__(self, name: str, H: Array, G: Array) -> None:
        backend, method = _cloud_variants()[name]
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

    def solve(self, q: Array, b: Array) -> Answer:
        """The cloud's answer to ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b``."""
        self._instance += 1
        ans = self.service.solve(self._instance, 0, q, b)
        x = np.asarray(ans.zeta, dtype=np.float64) if ans.ok else np.full(np.size(q), np.nan)
        return Answer(x, ans.ok, float(ans.solve_time))


class PeerBackend:
    """A registered back-end the cloud does not offer (OSQP), built by
    :func:`~mpc_privacy_cloud.qp.make_qp_solver` at the cloud's tolerance
    (:data:`~mpc_privacy_cloud.qp.DEFAULT_EPS`) with its own iteration limit and
    :data:`PEER_TIME_LIMIT` per solve; time = its update + solve wall time."""

    def __init__(self, name: str, H: Array, G: Array) -> None:
        self.name = name
        self.solver = make_qp_solver(name, H, G, eps=DEFAULT_EPS, time_limit=PEER_TIME_LIMIT)

    def solve(self, q: Array, b: Array) -> Answer:
        """The peer's answer to ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b``."""
        res = self.solver.solve(q, b)
        return Answer(np.asarray(res.x, dtype=np.float64), res.ok, float(res.solve_time))


def make_backend(name: str, H: Array, G: Array) -> CloudBackend | PeerBackend:
    """A bench back-end (:func:`bench_backends`) for ``min ½ζᵀHζ + qᵀζ s.t. Gζ ≤ b`` with fixed ``(H, G)``.

    Raises BenchError for an unknown or uninstalled back-end.
    """
    if name in _cloud_variants():
        return CloudBackend(name, H, G)
    if name in backends():
        if name not in available():
            raise BenchError(f"back-end {name!r} is not installed ({backend_info(name).module}; "
                             "requirements/bench.txt)")
        return PeerBackend(name, H, G)
    raise BenchError(f"unknown back-end {name!r}; known: {bench_backends()}")


def backend_settings(name: str) -> dict[str, Any]:
    """The solver class and settings back-end ``name`` runs with (built on a 1-variable QP)."""
    backend = make_backend(name, np.eye(1), np.ones((1, 1)))
    solver = backend.solver
    return {"class": type(solver).__name__, "settings": jsonable(solver.settings)}


class Reference:
    """Certified plain optimiser ``z_ref`` ``(Nm,)``: Clarabel at :data:`REFERENCE_EPS`, then the
    proxy's active-set KKT polish, which certifies primal feasibility, λ ≥ 0 and stationarity
    (``H ≻ 0``: the certified point is the unique optimiser); counts the certified solves."""

    def __init__(self, H: Array, G: Array) -> None:
        self._solver = make_qp_solver("clarabel", H, G, eps=REFERENCE_EPS, max_iter=400)
        self._polish = KKTPolisher(H, G)
        self.certified = 0
        self.total = 0

    def solve(self, q: Array, b: Array) -> Array | None:
        """The certified optimiser for ``(q, b)`` (the unpolished one if the polish fails; ``None``
        when Clarabel fails)."""
        res = self._solver.solve(q, b)
        self.total += 1
        if res.status not in (QPStatus.SOLVED, QPStatus.ALMOST_SOLVED):
            return None
        pol = self._polish.polish(res.x, q, b)
        if pol.refined:
            self.certified += 1
            return pol.z
        return res.x
