"""The cloud's work, without ROS: keep the structures it was sent by key identifier, solve each instance.

The cloud is honest-but-curious (Definition 1): it solves whatever QP it is given and never sees
the key. :class:`CloudService` holds one solver per structure (built once per key epoch and
updated in place per instance, eq:comp_trans) and answers every instance with a
:class:`CloudAnswer` that carries a status instead of raising: malformed or non-convex data,
instances of a key it does not hold and solver failures all come back as a status and a reason.

Structures are kept by their public key identifier (``key_id``, drawn by the proxy from OS
entropy), the last :data:`KEEP_KEYS` used ones: an instance is solved with the structure of its
own key, so two proxies on one DDS domain (two plants sharing one cloud, or two sessions whose
clouds both hear both proxies) never take over each other's structure. Every answer echoes the
instance's key identifier, so a proxy can tell its own answers from another proxy's.

Certified answers (issue 15). With ``refine=True`` (the default) every dense-form answer of any
back-end is refined on the transformed QP the cloud holds by
:class:`~mpc_privacy_cloud.qp.refine.CloudRefiner` (active-set KKT solves with extended-precision
iterative refinement) and comes back with its multipliers ``duals`` (of ``G̃ζ ≤ ẽ``), the flag
``certified`` (the pair satisfies the KKT conditions of the transformed QP to
:data:`~mpc_privacy_cloud.qp.refine.DEFAULT_TOL`) and the absolute residuals of the returned pair.
The separate form's own MPC is refined the same way when its Hessian is positive definite
(:class:`~mpc_privacy_cloud.mpc.separate.SeparateCloudMPC`). The proxy does not trust the flag: it
maps the pair back and checks the certificate itself.
"""

from __future__ import annotations

import time
from collections import Counter, OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import (
    HessianError,
    MPCError,
    MpcPrivacyError,
    QPInputError,
    StructureError,
    UnknownBackendError,
)
from mpc_privacy_cloud.mpc.separate import SeparateCloudMPC
from mpc_privacy_cloud.protocol import (
    AnswerStatus,
    CloudAnswer,
    QPInstance,
    QPStructure,
    SeparateHandshake,
    SeparateInstance,
)
from mpc_privacy_cloud.qp import DEFAULT_EPS, QP_BACKENDS, CheckedHessian, QPSolver, QPStatus, make_qp_solver
from mpc_privacy_cloud.qp import check_hessian as qp_check_hessian
from mpc_privacy_cloud.qp.refine import CloudRefineError, CloudRefiner

Array = NDArray[np.float64]

#: How many keys' structures a cloud keeps, least recently used out first: enough for a few
#: proxies on one domain, each with a rekey in flight (a rekeyed proxy adds one per instance; an
#: instance refreshes its key, so a key in use is never the oldest).
KEEP_KEYS = 8

#: Instances held at most while their structure is awaited (:meth:`CloudService.hold`); more are
#: answered at once (NO_STRUCTURE), so a flood of instances of unknown keys cannot grow the cloud.
MAX_EARLY = 100

#: The status of an answer to an instance of a key whose structure the cloud does not hold.
NO_STRUCTURE = AnswerStatus.NO_STRUCTURE


def check_hessian(H: ArrayLike | CheckedHessian) -> CheckedHessian:
    """The QP layer's one Hessian check (:func:`mpc_privacy_cloud.qp.base.check_hessian`) for a structure.

    Returns
    -------
    CheckedHessian
        The symmetrised ``H̃`` and its extreme eigenvalues (handed to the back-end, which does not
        check again).

    Raises
    ------
    StructureError
        ``H`` is not square, not finite, asymmetric or indefinite (the message of the check).
    """
    try:
        return qp_check_hessian(H)
    except HessianError as exc:
        raise StructureError(str(exc)) from None


@dataclass
class _Held:
    """One structure the cloud holds: its solver (dense form) or its own MPC (separate form)."""

    key_id: int
    key_epoch: int
    n_vars: int
    n_constraints: int
    backend: str
    fallback_reason: str = ""
    solver: QPSolver | None = None
    F: Array | None = None
    W: Array | None = None
    O: Array | None = None
    separate: SeparateCloudMPC | None = None
    refiner: CloudRefiner | None = None
    H: Array | None = None  # H̃, G̃ as adopted (for the residuals of refined answers)
    G: Array | None = None
    refine_reason: str = ""  # why the structure has no refiner ("" when it has one or refine is off)


def _absolute_residuals(H: Array, G: Array, zeta: Array, duals: Array, f: Array, e: Array) -> tuple[float, float]:
    """``(max(0, G̃ζ − ẽ)∞, ‖H̃ζ + f̃ + G̃ᵀλ̃‖∞)`` of a returned pair (what ``QPSolution`` documents)."""
    grad = H @ zeta + f + (G.T @ duals if duals.size == G.shape[0] and G.shape[0] else 0.0)
    with np.errstate(invalid="ignore"):
        primal = float(np.max(np.maximum(G @ zeta - e, 0.0), initial=0.0)) if G.shape[0] else 0.0
    return primal, float(np.abs(grad).max(initial=0.0))


class CloudService:
    """Solve each instance with the structure of its key (min ½ζᵀH̃ζ + f̃ᵀζ s.t. G̃ζ ≤ ẽ, eq:comp_trans).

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
        (:class:`~mpc_privacy_cloud.mpc.separate.SeparateCloudMPC`).
    keep_keys:
        How many keys' structures are kept (:data:`KEEP_KEYS`; least recently used out first).
    refine:
        Refine every answer on the transformed QP and return it with its duals (module docstring;
        a structure whose ``H̃`` is not positive definite gets no refiner: the back-end's answer and
        duals are returned uncertified).

    The attributes ``key_epoch``, ``key_id``, ``n_vars``, ``n_constraints``, ``active_backend``,
    ``fallback_reason`` and ``separate`` describe the structure adopted last. Key identifier 0
    ("none given", e.g. a publisher older than the identifiers) is one key like any other.
    """

    def __init__(
        self,
        *,
        eps: float = DEFAULT_EPS,
        max_iter: int = 200,
        time_limit: float | None = None,
        direct_solve_method: str = "qdldl",
        backend: str = "clarabel",
        keep_keys: int = KEEP_KEYS,
        refine: bool = True,
    ) -> None:
        if backend not in QP_BACKENDS:
            raise UnknownBackendError(f"unknown QP back-end {backend!r}; known: {', '.join(QP_BACKENDS)}")
        if keep_keys < 1:
            raise ValueError(f"keep_keys must be >= 1, got {keep_keys}")
        self.backend = backend
        self.keep_keys = keep_keys
        self.refine = bool(refine)
        self._eps = float(eps)
        self._options: dict[str, object] = {
            "eps": eps, "max_iter": max_iter, "time_limit": time_limit,
            "direct_solve_method": direct_solve_method,
        }
        self._held: OrderedDict[int, _Held] = OrderedDict()  # key id -> structure, least recently used first
        self._last: _Held | None = None
        self.structures_received = 0
        #: Structures dropped to keep at most ``keep_keys`` (a later instance of theirs gets NO_STRUCTURE).
        self.evicted = 0
        #: Exceptions of the refinement by type (the back-end's answer was returned uncertified).
        self.refine_errors: Counter[str] = Counter()
        #: Instances that arrived before their structure, oldest first (see :meth:`hold`).
        self._early: list[tuple[float, QPInstance | SeparateInstance]] = []  # (arrival time, instance)
        #: Instances answered NO_STRUCTURE after waiting in vain for their structure.
        self.early_expired = 0

    # -- what is held -----------------------------------------------------------------
    @property
    def key_epoch(self) -> int | None:
        """Key epoch of the structure adopted last (``None`` before the first)."""
        return None if self._last is None else self._last.key_epoch

    @property
    def key_id(self) -> int | None:
        """Key identifier of the structure adopted last (``None`` before the first)."""
        return None if self._last is None else self._last.key_id

    @property
    def n_vars(self) -> int:
        """Decision variables of the structure adopted last (0 before the first)."""
        return 0 if self._last is None else self._last.n_vars

    @property
    def n_constraints(self) -> int:
        """Constraint rows of the structure adopted last."""
        return 0 if self._last is None else self._last.n_constraints

    @property
    def active_backend(self) -> str:
        """The back-end solving the structure adopted last (``backend``, or ``"clarabel"`` after a fallback)."""
        return self.backend if self._last is None else self._last.backend

    @property
    def fallback_reason(self) -> str:
        """Why the structure adopted last fell back to Clarabel ("" when it did not)."""
        return "" if self._last is None else self._last.fallback_reason

    @property
    def separate(self) -> bool:
        """True when the structure adopted last is a separate-form handshake."""
        return self._last is not None and self._last.separate is not None

    @property
    def ready(self) -> bool:
        """True once a structure has been adopted."""
        return self._last is not None

    @property
    def held_keys(self) -> list[int]:
        """Key identifiers of the structures held, least recently used first."""
        return list(self._held)

    def holds(self, key_id: int, key_epoch: int | None = None) -> bool:
        """True when the structure of ``key_id`` (and of ``key_epoch``, when given) is held."""
        held = self._held.get(int(key_id))
        return held is not None and (key_epoch is None or held.key_epoch == int(key_epoch))

    def is_separate(self, key_id: int) -> bool:
        """True when the held structure of ``key_id`` is a separate-form handshake."""
        held = self._held.get(int(key_id))
        return held is not None and held.separate is not None

    def _adopt(self, held: _Held) -> None:
        """Keep ``held`` (replacing an earlier structure of the same key), evicting beyond ``keep_keys``."""
        self._held.pop(held.key_id, None)
        self._held[held.key_id] = held
        while len(self._held) > self.keep_keys:
            self._held.popitem(last=False)
            self.evicted += 1
        self._last = held
        self.structures_received += 1

    def _lookup(self, instance: int, key_epoch: int, key_id: int) -> _Held | CloudAnswer:
        """The held structure of an instance (refreshed as most recently used), or its NO_STRUCTURE answer."""
        held = self._held.get(key_id)
        if held is None or held.key_epoch != key_epoch:
            have = "another epoch" if held is not None else f"{len(self._held)} other keys"
            return CloudAnswer(instance, key_epoch, NO_STRUCTURE, key_id=key_id,
                               message=f"no structure for key {key_id:016x}, epoch {key_epoch} (holding {have})",
                               solver=self.active_backend if held is None else held.backend)
        self._held.move_to_end(key_id)
        return held

    # -- structures -------------------------------------------------------------------
    def adopt(self, structure: QPStructure | SeparateHandshake) -> None:
        """Adopt a received structure (dense form) or handshake (separate form) of its own key.

        Raises
        ------
        StructureError
            The structure cannot be used (see :meth:`set_structure`, :meth:`set_handshake`).
        """
        if isinstance(structure, SeparateHandshake):
            self.set_handshake(structure)
        else:
            self.set_structure(structure.epoch, structure.H, structure.G, F=structure.F, W=structure.W,
                               O=structure.O, key_id=structure.key_id)

    def answer(self, instance: QPInstance | SeparateInstance) -> CloudAnswer:
        """The answer to a received instance, solved with the structure of its own key (which decides
        the form: a separate-form key reads ``x̃_k`` from ``x0``); never raises, see :meth:`solve`."""
        if isinstance(instance, SeparateInstance):
            return self.solve_separate(instance.index, instance.epoch, instance.x_tilde, key_id=instance.key_id)
        return self.solve(instance.index, instance.epoch, instance.f, instance.e, instance.x0, key_id=instance.key_id)

    def set_handshake(self, handshake: SeparateHandshake, horizon: int | None = None) -> None:
        """Adopt a separate-form handshake (key ``handshake.key_id``): build the cloud's own MPC from it
        (Section 3).

        Raises StructureError when the handshake cannot be turned into a convex dense QP.
        """
        horizon = handshake.horizon if horizon is None else int(horizon)
        try:  # SeparateCloudMPC checks its Hessian once (qp.check_hessian) when it builds its solver
            cloud_mpc = SeparateCloudMPC(handshake, horizon, eps=self._eps, refine=self.refine)
        except (MPCError, QPInputError, np.linalg.LinAlgError) as exc:  # LinAlgError: lstsq on the data
            raise StructureError(str(exc)) from None
        # SeparateCloudMPC solves with Clarabel
        self._adopt(_Held(key_id=int(handshake.key_id), key_epoch=int(handshake.epoch),
                          n_vars=horizon * handshake.m, n_constraints=cloud_mpc.dense.n_constraints,
                          backend="clarabel", separate=cloud_mpc))

    def set_structure(
        self,
        key_epoch: int,
        H: Array,
        G: Array,
        *,
        F: Array | None = None,
        W: Array | None = None,
        O: Array | None = None,
        key_id: int = 0,
    ) -> None:
        """Adopt the structure of key ``key_id``, epoch ``key_epoch`` (builds the solver once).
        Raises StructureError (and keeps what it held).

        ``F`` ``(n, nv)``, ``W`` ``(c,)`` and ``O`` ``(c, n)`` are given only by mechanisms that
        send the dense matrices themselves; instances then carry ``x0`` and the cloud forms
        ``f = Fᵀx0`` and ``e = W + O x0`` (eq:LQ_merged).
        """
        checked = check_hessian(H)  # the one check of this structure: the back-ends do not repeat it
        Hs = checked.dense()
        nv = checked.size
        if np.size(G) % nv:
            raise StructureError(f"G must have {nv} columns (the size of H), got {np.size(G)} entries")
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
        refiner, refine_reason = None, ""
        if self.refine:
            try:
                with np.errstate(all="ignore"):  # extreme (but finite) data: the refiner checks its own
                    refiner = CloudRefiner(Hs, G_)
            except CloudRefineError as exc:
                refine_reason = str(exc)  # e.g. a singular H̃: answers go out uncertified
        try:
            if self.backend == "daqp":
                daqp_opts = {k: v for k, v in self._options.items() if k != "direct_solve_method"}
                try:
                    solver = make_qp_solver("daqp", checked, G_, **daqp_opts)
                except QPInputError as exc:  # e.g. a singular H: Clarabel handles any convex QP
                    active, reason = "clarabel", str(exc)
                    solver = make_qp_solver("clarabel", checked, G_, **self._options)
            else:
                solver = make_qp_solver("clarabel", checked, G_, **self._options)
        except QPInputError as exc:  # the project's refusal only: a numpy ValueError here is a bug
            raise StructureError(str(exc)) from None
        self._adopt(_Held(key_id=int(key_id), key_epoch=int(key_epoch), n_vars=nv, n_constraints=G_.shape[0],
                          backend=active, fallback_reason=reason, solver=solver, F=F_, W=W_, O=O_,
                          refiner=refiner, refine_reason=refine_reason, H=Hs, G=G_))

    # -- instances --------------------------------------------------------------------
    def solve_separate(self, instance: int, key_epoch: int, x_tilde: Array, *, key_id: int = 0) -> CloudAnswer:
        """Solve the cloud's MPC of key ``key_id`` for the transformed state ``x̃_k``; never raises."""
        held = self._lookup(instance, key_epoch, key_id)
        if isinstance(held, CloudAnswer):
            return held
        return self._solve_separate(held, instance, x_tilde)

    def _solve_separate(self, held: _Held, instance: int, x_tilde: Array) -> CloudAnswer:
        key_id, key_epoch = held.key_id, held.key_epoch
        if held.separate is None:
            return CloudAnswer(instance, key_epoch, AnswerStatus.INVALID_INPUT, key_id=key_id, solver=held.backend,
                               message="a transformed state for a dense-form structure (f is missing)")
        try:
            sol = held.separate.solve(SeparateInstance(index=instance, epoch=key_epoch, key_id=key_id,
                                                       x_tilde=np.asarray(x_tilde, dtype=np.float64)))
        except MpcPrivacyError as exc:  # a refused instance (SeparateMPCError, ProtocolError …), not a bug
            return CloudAnswer(instance, key_epoch, AnswerStatus.INVALID_INPUT, message=str(exc), solver="clarabel",
                               key_id=key_id)
        ok = sol.status.ok
        return CloudAnswer(instance=instance, key_epoch=key_epoch, status=AnswerStatus.of(sol.status), key_id=key_id,
                           zeta=sol.u_tilde.reshape(-1) if ok else np.zeros(0),
                           states=sol.x_tilde.reshape(-1) if ok else np.zeros(0),
                           message="" if sol.status is QPStatus.SOLVED else sol.status.value,
                           solve_time=float(sol.solve_time), solver="clarabel",
                           duals=sol.duals if ok else np.zeros(0), certified=bool(sol.certified),
                           refine_time=float(sol.refine_time))

    @staticmethod
    def _instance_data(held: _Held, f: Array | None, e: Array | None, x0: Array | None) -> tuple[Array, Array] | str:
        """``(f, e)`` of an instance: as sent, or formed from ``x0`` with the sent ``F, W, O``."""
        x = None if x0 is None or not np.size(x0) else np.asarray(x0, dtype=np.float64).reshape(-1)
        if (f is None or not np.size(f)) and held.F is not None:
            if x is None or x.size != held.F.shape[0] or not np.isfinite(x).all():
                return f"x0 must be a finite vector of size {held.F.shape[0]}"
            f = held.F.T @ x
        if (e is None or not np.size(e)) and held.W is not None and held.O is not None:
            if x is None or x.size != held.O.shape[1] or not np.isfinite(x).all():
                return f"x0 must be a finite vector of size {held.O.shape[1]}"
            e = held.W + held.O @ x
        f_ = np.zeros(0) if f is None else np.asarray(f, dtype=np.float64).reshape(-1)
        e_ = np.zeros(0) if e is None else np.asarray(e, dtype=np.float64).reshape(-1)
        return f_, e_

    def solve(
        self, instance: int, key_epoch: int, f: Array | None, e: Array | None, x0: Array | None = None,
        *, key_id: int = 0,
    ) -> CloudAnswer:
        """Solve one instance with the structure of its key; never raises for bad data — problems come
        back as a status and a message, and every answer carries ``key_id``.

        A separate-form key takes its transformed state ``x̃_k`` in ``x0`` (and no ``f``).

        Raises
        ------
        Exception
            Only on a bug: an exception that is not one of the project's
            (:class:`~mpc_privacy_cloud.errors.MpcPrivacyError`), e.g. a numpy ``ValueError`` of a
            shape slip in a back-end, is not turned into an answer (the node's guard counts it).
        """
        held = self._lookup(instance, key_epoch, key_id)
        if isinstance(held, CloudAnswer):
            return held
        if held.separate is not None:
            if f is not None and np.size(f):
                return CloudAnswer(instance, key_epoch, AnswerStatus.INVALID_INPUT, key_id=key_id, solver=held.backend,
                                   message="a dense-form instance (f) for a separate-form handshake")
            return self._solve_separate(held, instance, np.zeros(0) if x0 is None else x0)
        assert held.solver is not None
        data = self._instance_data(held, f, e, x0)
        if isinstance(data, str):
            return CloudAnswer(instance, key_epoch, AnswerStatus.INVALID_INPUT, message=data, solver=held.backend,
                               key_id=key_id)
        f_, e_ = data
        problem = None
        if f_.size != held.n_vars:
            problem = f"f has {f_.size} entries, expected {held.n_vars}"
        elif e_.size != held.n_constraints:
            problem = f"e has {e_.size} entries, expected {held.n_constraints}"
        elif not np.isfinite(f_).all():
            problem = "f contains NaN or Inf"
        elif np.isnan(e_).any() or np.isneginf(e_).any():
            problem = "e contains NaN or -Inf"
        if problem is not None:
            return CloudAnswer(instance, key_epoch, AnswerStatus.INVALID_INPUT, message=problem, solver=held.backend,
                               key_id=key_id)
        start = time.perf_counter()
        try:
            res = held.solver.solve(f_, e_)
        except QPInputError as exc:  # the back-end's refusal; any other exception is a bug and propagates
            return CloudAnswer(instance, key_epoch, AnswerStatus.INVALID_INPUT, message=str(exc), solver=held.backend,
                               key_id=key_id)
        wall = time.perf_counter() - start
        status, zeta, duals = res.status, res.x, np.asarray(res.y, dtype=np.float64).reshape(-1)
        objective, primal, dual = float(res.objective), float(res.primal_residual), float(res.dual_residual)
        certified, refine_time, iterations = False, 0.0, int(res.iterations)
        usable = res.x.size == held.n_vars and bool(np.isfinite(res.x).all())
        if held.refiner is not None and held.H is not None and held.G is not None and usable:
            # the back-end's answer is the start of the refinement, whatever its status (a refined,
            # certified pair is the optimum of the QP the cloud holds: H̃ ≻ 0)
            try:
                with np.errstate(all="ignore"):
                    ans = held.refiner.refine(res.x, duals if duals.size == held.n_constraints else None, f_, e_)
            except (CloudRefineError, np.linalg.LinAlgError) as exc:  # a numpy ValueError is a bug: propagates
                self.refine_errors[type(exc).__name__] += 1  # counted; the back-end's answer goes out
                ans = None
            if ans is not None:
                refine_time = ans.seconds
                iterations += ans.iterations
            if ans is not None and ans.certified:
                certified, status, zeta, duals = True, QPStatus.SOLVED, ans.zeta, ans.duals
                H_t, G_t = held.H, held.G
                objective = float(0.5 * zeta @ (H_t @ zeta) + f_ @ zeta)
                primal, dual = _absolute_residuals(H_t, G_t, zeta, duals, f_, e_)
        ok = status.ok
        base = float(res.solve_time) if res.solve_time > 0 else wall
        return CloudAnswer(
            instance=instance, key_epoch=key_epoch, status=AnswerStatus.of(status), key_id=key_id,
            zeta=zeta if ok else np.zeros(0),
            message="" if status is QPStatus.SOLVED else status.value,
            objective=objective, iterations=iterations,
            solve_time=base + refine_time,
            primal_residual=primal, dual_residual=dual,
            solver=held.backend, duals=duals if ok and duals.size == held.n_constraints else np.zeros(0),
            certified=certified, refine_time=refine_time,
        )

    # -- instances that arrive before their structure ------------------------------------
    def hold(self, instance: QPInstance | SeparateInstance, *, now: float) -> bool:
        """Hold an instance whose structure has not arrived yet (the structure and instance topics
        are not ordered with respect to each other); True when held, False when it is to be answered
        now (:meth:`answer`: its structure is held, or :data:`MAX_EARLY` instances already wait).

        A held instance is answered by :meth:`release` once its structure is adopted, or with
        NO_STRUCTURE once it waited longer than the caller's ``wait`` (the proxy then sends the
        structure again). ``now``: seconds of the caller's monotonic clock.
        """
        if self.holds(instance.key_id, instance.epoch) or len(self._early) >= MAX_EARLY:
            return False
        self._early.append((float(now), instance))
        return True

    @property
    def early(self) -> int:
        """How many instances are held waiting for their structure."""
        return len(self._early)

    def release(self, now: float, wait: float) -> list[CloudAnswer]:
        """Answer the held instances whose structure is held now, or that waited more than ``wait``
        seconds at time ``now`` (NO_STRUCTURE, counted in :attr:`early_expired`), in arrival order;
        the others keep waiting."""
        early, self._early = self._early, []
        out: list[CloudAnswer] = []
        for since, instance in early:
            if self.holds(instance.key_id, instance.epoch) or now - since > wait:
                answer = self.answer(instance)
                self.early_expired += int(answer.status == NO_STRUCTURE)
                out.append(answer)
            else:
                self._early.append((since, instance))
        return out

    def next_expiry(self, wait: float) -> float | None:
        """The time the oldest held instance stops waiting (``None`` when none is held)."""
        return self._early[0][0] + wait if self._early else None
