"""The cloud's work, without ROS: keep the structure of the current key epoch, solve each instance.

The cloud is honest-but-curious (Definition 1): it solves whatever QP it is given and never sees
the key. :class:`CloudService` holds one solver per structure (built once per key epoch and
updated in place per instance, eq:comp_trans) and answers every instance with a
:class:`CloudAnswer` that carries a status instead of raising: malformed or non-convex data,
instances of an unknown epoch and solver failures all come back as a status and a reason.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.qp import QP_BACKENDS, ClarabelQPSolver, DaqpQPSolver, QPInputError, QPStatus, make_qp_solver

Array = NDArray[np.float64]

#: Relative asymmetry of H̃ tolerated before the structure is refused. H̃ = RᵀHR is formed in
#: floating point from a symmetric H; its asymmetry is rounding, ~1e-16·‖R‖²‖H‖, far below this.
SYMMETRY_TOLERANCE = 1e-9
#: Smallest eigenvalue of H̃ relative to its largest that still counts as PSD (rounding of a
#: matrix with condition number up to ~1e12 stays above this).
PSD_TOLERANCE = -1e-10


class StructureError(ValueError):
    """A QP structure cannot be used (non-square, asymmetric, indefinite, non-finite …)."""


@dataclass(frozen=True)
class CloudAnswer:
    """The cloud's answer to one instance (what ``QPSolution`` carries)."""

    instance: int
    key_epoch: int
    status: QPStatus | str
    zeta: Array = field(default_factory=lambda: np.zeros(0))
    message: str = ""
    objective: float = float("nan")
    iterations: int = 0
    solve_time: float = 0.0
    primal_residual: float = float("nan")
    dual_residual: float = float("nan")
    solver: str = "clarabel"
    states: Array = field(default_factory=lambda: np.zeros(0))  # separate form: x̃_0 … x̃_N, row-major

    @property
    def ok(self) -> bool:
        """True when ``zeta`` is a usable optimum."""
        return isinstance(self.status, QPStatus) and self.status.ok


NO_STRUCTURE = "no_structure"


def check_hessian(H: Array) -> Array:
    """Validate a QP Hessian: square, finite, symmetric and PSD up to rounding; return it symmetrised."""
    if H.ndim != 2 or H.shape[0] != H.shape[1]:
        raise StructureError(f"H must be square, got shape {H.shape}")
    if not np.isfinite(H).all():
        raise StructureError("H contains NaN or Inf")
    scale = float(np.abs(H).max(initial=0.0))
    if scale == 0.0:
        return H.copy()
    Hn = H / scale  # the checks are scale-free; dividing first avoids overflow near 1e308
    if float(np.abs(Hn - Hn.T).max()) > SYMMETRY_TOLERANCE:
        raise StructureError("H is not symmetric")
    try:
        eig = np.linalg.eigvalsh(0.5 * (Hn + Hn.T))
    except np.linalg.LinAlgError:
        raise StructureError("H: eigenvalues did not converge") from None
    top = float(np.max(np.abs(eig)))  # > 0: H ≠ 0 here
    if eig[0] < PSD_TOLERANCE * top:
        raise StructureError(f"H is not positive semidefinite (λ_min/|λ|_max = {eig[0] / top:.3g})")
    return 0.5 * H + 0.5 * H.T


class CloudService:
    """Solve the instances of the current dense-form structure (min ½ζᵀH̃ζ + f̃ᵀζ s.t. G̃ζ ≤ ẽ).

    Parameters
    ----------
    eps, max_iter, time_limit, direct_solve_method:
        Passed to the back-end (time_limit in seconds is the solver's time budget per instance;
        exceeding it gives status ``MAX_TIME``). ``direct_solve_method`` is Clarabel's only; for
        DAQP ``eps`` is the primal feasibility tolerance and ``max_iter`` the working-set changes.
    backend:
        ``"clarabel"`` (interior point, any convex H) or ``"daqp"`` (dual active set: exact on
        its active set and 100–1000× faster on the transformed dense QPs, but it needs H ≻ 0).
        A structure DAQP refuses (a singular H) falls back to Clarabel for that epoch
        (:attr:`active_backend`, :attr:`fallback_reason`); the separate form always uses Clarabel
        (:class:`~mpc_privacy_cloud.separate_mpc.SeparateCloudMPC`).
    """

    def __init__(
        self,
        *,
        eps: float = 1e-9,
        max_iter: int = 200,
        time_limit: float | None = None,
        direct_solve_method: str = "qdldl",
        backend: str = "clarabel",
    ) -> None:
        if backend not in QP_BACKENDS:
            raise ValueError(f"unknown QP back-end {backend!r}; known: {', '.join(QP_BACKENDS)}")
        self.backend = backend
        #: The back-end solving the current epoch (``backend``, or ``"clarabel"`` after a fallback).
        self.active_backend = backend
        #: Why the current epoch fell back to Clarabel ("" when it did not).
        self.fallback_reason = ""
        self._options = {
            "eps": eps, "max_iter": max_iter, "time_limit": time_limit,
            "direct_solve_method": direct_solve_method,
        }
        self._solver: ClarabelQPSolver | DaqpQPSolver | None = None
        self.key_epoch: int | None = None
        self.n_vars = 0
        self.n_constraints = 0
        self.structures_received = 0
        self._F: Array | None = None
        self._W: Array | None = None
        self._O: Array | None = None
        self._separate = None  # SeparateCloudMPC of the current handshake (separate form)

    def set_handshake(self, handshake, horizon: int) -> None:
        """Adopt a separate-form handshake: build the cloud's own MPC from it (Section 3).

        Raises StructureError when the handshake cannot be turned into a convex dense QP.
        """
        from mpc_privacy_cloud.separate_mpc import SeparateCloudMPC, SeparateMPCError

        try:
            cloud_mpc = SeparateCloudMPC(handshake, horizon, eps=self._options["eps"])
            check_hessian(cloud_mpc.dense.H)
        except (SeparateMPCError, QPInputError, ValueError, np.linalg.LinAlgError) as exc:
            raise StructureError(str(exc)) from None
        self._separate = cloud_mpc
        self._solver = None
        self.active_backend, self.fallback_reason = "clarabel", ""  # SeparateCloudMPC solves with Clarabel
        self.key_epoch = int(handshake.epoch)
        self.n_vars = horizon * handshake.m
        self.n_constraints = cloud_mpc.dense.n_constraints
        self.structures_received += 1

    @property
    def separate(self) -> bool:
        """True when the current epoch is a separate-form handshake."""
        return self._separate is not None

    def solve_separate(self, instance: int, key_epoch: int, x_tilde: Array) -> CloudAnswer:
        """Solve the cloud's MPC for the transformed state ``x̃_k``; never raises."""
        from mpc_privacy_cloud.separate_mpc import SeparateInstance, SeparateMPCError

        if self._separate is None or key_epoch != self.key_epoch:
            have = "none" if self.key_epoch is None else str(self.key_epoch)
            return CloudAnswer(instance, key_epoch, NO_STRUCTURE,
                               message=f"no handshake for key epoch {key_epoch} (have {have})", solver="clarabel")
        try:
            sol = self._separate.solve(SeparateInstance(index=instance, epoch=key_epoch,
                                                        x_tilde=np.asarray(x_tilde, dtype=np.float64)))
        except (SeparateMPCError, QPInputError, ValueError) as exc:
            return CloudAnswer(instance, key_epoch, QPStatus.INVALID_INPUT, message=str(exc), solver="clarabel")
        ok = sol.status.ok
        return CloudAnswer(instance=instance, key_epoch=key_epoch, status=sol.status,
                           zeta=sol.u_tilde.reshape(-1) if ok else np.zeros(0),
                           states=sol.x_tilde.reshape(-1) if ok else np.zeros(0),
                           message="" if sol.status is QPStatus.SOLVED else sol.status.value,
                           solve_time=float(sol.solve_time), solver="clarabel")

    def set_structure(
        self,
        key_epoch: int,
        H: Array,
        G: Array,
        *,
        F: Array | None = None,
        W: Array | None = None,
        O: Array | None = None,
    ) -> None:
        """Adopt the structure of ``key_epoch`` (builds the solver once). Raises StructureError.

        ``F`` ``(n, nv)``, ``W`` ``(c,)`` and ``O`` ``(c, n)`` are given only by mechanisms that
        send the dense matrices themselves; instances then carry ``x0`` and the cloud forms
        ``f = Fᵀx0`` and ``e = W + O x0`` (eq:LQ_merged).
        """
        Hs = check_hessian(np.asarray(H, dtype=np.float64))
        nv = Hs.shape[0]
        if nv == 0:
            raise StructureError("H has no variables")
        G_ = np.asarray(G, dtype=np.float64).reshape(-1, nv) if np.size(G) else np.zeros((0, nv))
        if not np.isfinite(G_).all():
            raise StructureError("G contains NaN or Inf")
        extras = {"F": F, "W": W, "O": O}
        for name, value in extras.items():
            if value is not None and not np.isfinite(np.asarray(value, dtype=np.float64)).all():
                raise StructureError(f"{name} contains NaN or Inf")
        F_ = None if F is None or not np.size(F) else np.asarray(F, dtype=np.float64)
        if F_ is not None and (F_.ndim != 2 or F_.shape[1] != nv):
            raise StructureError(f"F must have {nv} columns, got shape {F_.shape}")
        W_ = None if W is None or not np.size(W) else np.asarray(W, dtype=np.float64).reshape(-1)
        O_ = None if O is None or not np.size(O) else np.asarray(O, dtype=np.float64)
        if (W_ is None) != (O_ is None):
            raise StructureError("W and O must be sent together")
        if W_ is not None and O_ is not None and (W_.size != G_.shape[0] or O_.shape[0] != G_.shape[0]):
            raise StructureError(f"W and O must have {G_.shape[0]} rows (the rows of G)")
        active, reason = self.backend, ""
        try:
            if self.backend == "daqp":
                daqp_opts = {k: v for k, v in self._options.items() if k != "direct_solve_method"}
                try:
                    solver = make_qp_solver("daqp", Hs, G_, **daqp_opts)
                except QPInputError as exc:  # e.g. a singular H: Clarabel handles any convex QP
                    active, reason = "clarabel", str(exc)
                    solver = make_qp_solver("clarabel", Hs, G_, **self._options)
            else:
                solver = make_qp_solver("clarabel", Hs, G_, **self._options)
        except (QPInputError, ValueError, np.linalg.LinAlgError) as exc:
            raise StructureError(str(exc)) from None
        self._solver = solver
        self.active_backend, self.fallback_reason = active, reason
        self._separate = None
        self._F, self._W, self._O = F_, W_, O_
        self.key_epoch = int(key_epoch)
        self.n_vars, self.n_constraints = Hs.shape[0], G_.shape[0]
        self.structures_received += 1

    @property
    def ready(self) -> bool:
        """True once a structure has been adopted."""
        return self._solver is not None

    def _instance_data(self, f: Array | None, e: Array | None, x0: Array | None) -> tuple[Array, Array] | str:
        """``(f, e)`` of an instance: as sent, or formed from ``x0`` with the sent ``F, W, O``."""
        x = None if x0 is None or not np.size(x0) else np.asarray(x0, dtype=np.float64).reshape(-1)
        if (f is None or not np.size(f)) and self._F is not None:
            if x is None or x.size != self._F.shape[0] or not np.isfinite(x).all():
                return f"x0 must be a finite vector of size {self._F.shape[0]}"
            f = self._F.T @ x
        if (e is None or not np.size(e)) and self._W is not None and self._O is not None:
            if x is None or x.size != self._O.shape[1] or not np.isfinite(x).all():
                return f"x0 must be a finite vector of size {self._O.shape[1]}"
            e = self._W + self._O @ x
        f_ = np.zeros(0) if f is None else np.asarray(f, dtype=np.float64).reshape(-1)
        e_ = np.zeros(0) if e is None else np.asarray(e, dtype=np.float64).reshape(-1)
        return f_, e_

    def solve(
        self, instance: int, key_epoch: int, f: Array | None, e: Array | None, x0: Array | None = None
    ) -> CloudAnswer:
        """Solve one instance; never raises — problems come back as a status and a message."""
        if self._solver is None or key_epoch != self.key_epoch:
            have = "none" if self.key_epoch is None else str(self.key_epoch)
            return CloudAnswer(instance, key_epoch, NO_STRUCTURE,
                               message=f"no structure for key epoch {key_epoch} (have {have})",
                               solver=self.active_backend)
        data = self._instance_data(f, e, x0)
        if isinstance(data, str):
            return CloudAnswer(instance, key_epoch, QPStatus.INVALID_INPUT, message=data, solver=self.active_backend)
        f_, e_ = data
        problem = None
        if f_.size != self.n_vars:
            problem = f"f has {f_.size} entries, expected {self.n_vars}"
        elif e_.size != self.n_constraints:
            problem = f"e has {e_.size} entries, expected {self.n_constraints}"
        elif not np.isfinite(f_).all():
            problem = "f contains NaN or Inf"
        elif np.isnan(e_).any() or np.isneginf(e_).any():
            problem = "e contains NaN or -Inf"
        if problem is not None:
            return CloudAnswer(instance, key_epoch, QPStatus.INVALID_INPUT, message=problem,
                               solver=self.active_backend)
        start = time.perf_counter()
        try:
            res = self._solver.solve(f_, e_)
        except (QPInputError, ValueError) as exc:
            return CloudAnswer(instance, key_epoch, QPStatus.INVALID_INPUT, message=str(exc),
                               solver=self.active_backend)
        wall = time.perf_counter() - start
        return CloudAnswer(
            instance=instance, key_epoch=key_epoch, status=res.status,
            zeta=res.x if res.ok else np.zeros(0),
            message="" if res.status is QPStatus.SOLVED else res.status.value,
            objective=float(res.objective), iterations=int(res.iterations),
            solve_time=float(res.solve_time) if res.solve_time > 0 else wall,
            primal_residual=float(res.primal_residual), dual_residual=float(res.dual_residual),
            solver=self.active_backend,
        )
