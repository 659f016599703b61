"""The privacy proxy, without ROS: the only holder of the key.

For each plant state the proxy issues the transformed QP instance (and, when the key epoch
changes, the structure), maps the cloud's answer back (eq:zi_star_F, eq:T_input), and decides the
input: the first block of the recovered plan, or a fallback — the next block of the last valid
plan, projected into the input box — when the answer is missing, failed or fails a check. Every
decision is counted.

The proxy verifies, it does not solve (issue 15). By default it maps the cloud's primal *and*
dual back through the key and checks the KKT certificate of the plain problem
(:meth:`DenseMechanism.certify`; the separate forms: the cloud's own transformed QP,
:meth:`SeparateMechanism.certify`). Certified: the plan is applied. Not certified, or no duals:
fallback, counted as ``uncertified_<reason>``. The old local polish (an active-set solve of the
plain problem) stays as the option ``local_polish``; its time is then recorded as local
computation (:attr:`ProxyCore.local_seconds`). The lifted separate variants cannot be certified
(their cloud QP has a singular Hessian) and always use the local polish
(:data:`~mpc_privacy_plant.mechanisms.separate.UNCERTIFIABLE`).

Before any of that, :meth:`ProxyCore.screen` looks at the label of an answer: an answer whose key
identifier this proxy did not issue (another proxy on the same DDS domain: its instance numbers
are steps too, so they collide with ours) is ignored and counted, never applied and never a
fallback by itself; an answer that says the cloud lacks, or holds a wrong, structure of our key
(NO_STRUCTURE, or INVALID_INPUT for an instance we built) makes the proxy publish its structure
and the instance again, once per instance.

The deadline of an answer is the core's too (no ROS timer logic in the node): an instance
requested with ``now`` is awaited from then on (:meth:`ProxyCore.awaiting`), its answer ends the
wait, and :meth:`ProxyCore.overdue` turns every instance awaited longer than the timeout at time
``now`` into its fallback decision. Times are seconds of any monotonic clock the caller chooses.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.errors import MpcPrivacyError
from mpc_privacy_cloud.protocol import QPInstance, QPStructure, SeparateHandshake, SeparateInstance, SeparateSolution
from mpc_privacy_cloud.qp import QPStatus
from mpc_privacy_plant.mechanisms import (
    MECHANISMS,
    SEPARATE_VARIANTS,
    MechanismError,
    SeparateMechanism,
    UnknownInstanceError,
    make_mechanism,
)
from mpc_privacy_plant.mechanisms.keys import DistributionName
from mpc_privacy_plant.mechanisms.separate import UNCERTIFIABLE
from mpc_privacy_plant.models import PlantModel

Array = NDArray[np.float64]

#: Absolute slack of the plain-constraint check G z ≤ W + O x (constraint units), kept as a last
#: guard after the certificate (whose primal tolerance is far tighter) and for the local polish.
#: A certified or polished plan satisfies the plain constraints to ~1e-9 or better.
CONSTRAINT_SLACK = 1e-6
#: Prefix of the rejection counters of answers that failed the certificate (``uncertified_<reason>``).
UNCERTIFIED = "uncertified_"

SOURCE_MPC = "mpc"
SOURCE_FALLBACK = "fallback"

#: :meth:`ProxyCore.screen` verdicts.
SCREEN_IGNORE = "ignore"  # not for us, or not (any longer) awaited: counted, never applied, no decision
SCREEN_DECIDE = "decide"  # map it back and decide (:meth:`ProxyCore.answer`)
SCREEN_RESEND = "resend"  # publish ``structure`` and ``instance`` again and keep waiting

#: Rejection counters of answers that are ignored (``ProxyCounters.rejections``).
FOREIGN_KEY = "foreign key"  # a key identifier this proxy never issued (another proxy's answer)
STALE_KEY = "stale key"  # one of our keys, but the instance is no longer known
KEY_MISMATCH = "key mismatch"  # one of our keys, but not the one the instance was issued under
UNEXPECTED = "unexpected solution"  # our key, but the instance is not awaited (answered or timed out)


@dataclass(frozen=True)
class Decision:
    """The input for plant step ``step`` and why (``source`` is ``"mpc"`` or ``"fallback"``)."""

    step: int
    u: Array
    source: str
    reason: str = ""
    z: Array | None = None
    solution_error: float = float("nan")
    z_raw: Array | None = None  # the cloud's answer mapped back, before anything the proxy does
    certified: bool = False  # the applied plan passed the KKT certificate
    local_fallback: bool = False  # local polish only: it did not refine, z is the mapped-back answer


@dataclass
class ProxyCounters:
    """What happened to every step (reported in the session summary)."""

    decisions: Counter = field(default_factory=Counter)
    rejections: Counter = field(default_factory=Counter)
    rekeys: int = 0
    republished: int = 0  # structures published again after a mismatch the cloud reported


@dataclass(frozen=True)
class Screening:
    """What :meth:`ProxyCore.screen` makes of an answer's label (``action`` is a ``SCREEN_*``).

    For :data:`SCREEN_RESEND`, ``structure`` (of the instance's key) and ``instance`` are what to
    publish again; ``reason`` names an ignored answer's counter.
    """

    action: str
    reason: str = ""
    structure: QPStructure | SeparateHandshake | None = None
    instance: QPInstance | SeparateInstance | None = None


class ProxyCore:
    """The proxy for one plant model, horizon and dense mechanism.

    Parameters
    ----------
    model:
        The plant model (the proxy knows it: it is the plant owner's side).
    N:
        Prediction horizon.
    mechanism:
        A mechanism name of :data:`mpc_privacy_plant.mechanisms.MECHANISMS` (dense or separate form).
    distribution, seed, rekey_every:
        Key distribution (``"paper"`` or a better-conditioned one), seed (``None`` = OS entropy),
        key renewal period in instances.
    local_polish:
        Re-solve locally: the active-set polish of the mapped-back answer on the plain problem
        instead of the certificate (off by default; always on for the lifted separate variants).
    refine:
        Deprecated alias of ``local_polish`` (``None``: not given).
    """

    def __init__(
        self,
        model: PlantModel,
        N: int,
        mechanism: str = "affine_permuted",
        *,
        distribution: DistributionName = "paper",
        seed: int | None = None,
        rekey_every: int | None = None,
        local_polish: bool = False,
        refine: bool | None = None,
    ) -> None:
        if mechanism not in MECHANISMS:
            raise MechanismError(f"unknown mechanism {mechanism!r}; known: {sorted(MECHANISMS)}")
        if refine is not None:
            local_polish = bool(refine)
        #: True when answers are polished locally instead of certified (always for UNCERTIFIABLE).
        self.local_polish = bool(local_polish) or mechanism in UNCERTIFIABLE
        self.model = model
        self.N = N
        self.mpc = model.dense(N)  # the plain problem: the reference for every check
        self.separate = mechanism in SEPARATE_VARIANTS
        self.mechanism = make_mechanism(mechanism, model, N, distribution=distribution, seed=seed,
                                        rekey_every=rekey_every, refine=self.local_polish)
        self.counters = ProxyCounters()
        #: Per answered instance: seconds of :meth:`answer` (map back + certificate or polish + checks).
        self.proxy_seconds: list[float] = []
        #: Per answered instance with the local polish: seconds of the polish (local computation).
        self.local_seconds: list[float] = []
        self.certified = 0  # answers that passed the certificate
        self.verified = 0  # answers that reached the certificate (or the polish)
        self._published_epoch: int | None = None
        self._plan: tuple[int, Array] | None = None  # (step the plan was made for, z)
        self._pending: dict[int, Array] = {}  # step -> state, for the plain checks
        self._instances: dict[int, QPInstance | SeparateInstance] = {}  # step -> instance, to send again
        self._resent: set[int] = set()  # steps whose instance was sent again after a mismatch
        self._waiting: dict[int, float] = {}  # step -> time its instance was sent (deadline bookkeeping)

    @property
    def key_id(self) -> int:
        """The public identifier of the current key (OS entropy, never 0; see :mod:`.mechanisms.epochs`)."""
        return self.mechanism.key_id

    def owns(self, key_id: int) -> bool:
        """True when ``key_id`` is one of the key identifiers this proxy issued."""
        return self.mechanism.owns(int(key_id))

    # -- towards the cloud ----------------------------------------------------------
    def request(self, k: int, x_k: Array, *, now: float | None = None) -> tuple[
            QPStructure | SeparateHandshake | None, QPInstance | SeparateInstance]:
        """The instance for step ``k`` (and the structure, or the separate-form handshake, if its
        epoch was not published yet).

        ``now``: the time the instance is sent; it is then awaited until answered or
        :meth:`overdue` (``None``: no deadline is kept, e.g. in-process, where the answer comes
        back in the same call chain).
        """
        instance = self.mechanism.instance(k, x_k)
        if now is not None:
            self._waiting[int(k)] = float(now)
        self._pending[int(k)] = np.asarray(x_k, dtype=np.float64).copy()
        self._instances[int(k)] = instance
        for old in [s for s in self._pending if s < k - 64]:
            del self._pending[old]
            self._instances.pop(old, None)
            self._resent.discard(old)
        structure = None
        if instance.epoch != self._published_epoch:
            structure = self.current_structure()
            if self._published_epoch is not None:
                self.counters.rekeys += 1
            self._published_epoch = instance.epoch
        return structure, instance

    def publish_initial_structure(self) -> QPStructure | SeparateHandshake:
        """The structure of the current epoch, to publish before the first instance (marks it sent)."""
        self._published_epoch = self.mechanism.epoch
        return self.current_structure()

    def current_structure(self) -> QPStructure | SeparateHandshake:
        """The structure (or handshake) of the current key epoch, e.g. to publish again for a
        restarted cloud."""
        mech = self.mechanism
        return mech.handshake() if isinstance(mech, SeparateMechanism) else mech.structure()

    def answer_size(self, k: int) -> int:
        """Entries of a valid answer to instance ``k``: ``Nm`` (dense ζ*) or ``N m̃`` (the separate
        form's ũ sequence, m̃ of the epoch the instance belongs to)."""
        if isinstance(self.mechanism, SeparateMechanism):
            return self.N * self.mechanism.handshake_of(k).m
        return int(self.mpc.H.shape[0])

    # -- deadlines --------------------------------------------------------------------
    def awaiting(self, k: int) -> bool:
        """True while instance ``k`` was sent with a deadline and neither answered nor overdue."""
        return int(k) in self._waiting

    @property
    def waiting(self) -> int:
        """How many instances are awaited."""
        return len(self._waiting)

    def overdue(self, now: float, timeout: float) -> list[Decision]:
        """The fallback decisions of the instances awaited for more than ``timeout`` seconds at
        time ``now`` (same clock as :meth:`request`), oldest first; they are no longer awaited,
        so a late answer to them is ignored and counted (:data:`UNEXPECTED`).

        Raises ValueError for a negative or non-finite ``timeout``.
        """
        if not np.isfinite(timeout) or timeout < 0:
            raise ValueError(f"timeout must be a finite number >= 0, got {timeout!r}")
        late = sorted((since, k) for k, since in self._waiting.items() if now - since > timeout)
        out = []
        for _, k in late:
            del self._waiting[k]
            out.append(self.fallback(k))
        return out

    def forget_waiting(self) -> None:
        """Stop awaiting every instance (e.g. when the node is deactivated); no decision is made."""
        self._waiting.clear()

    # -- from the cloud -------------------------------------------------------------
    def screen(self, k: int, key_id: int, *, awaited: bool = True, mismatch: bool = False,
               size: int | None = None) -> Screening:
        """Classify an answer to instance ``k`` labelled ``key_id`` before its numbers are looked at.

        ``awaited``: the caller still waits for instance ``k`` (no decision made yet).
        ``mismatch``: the cloud answered NO_STRUCTURE, or INVALID_INPUT, i.e. it lacks or holds a
        wrong structure for data this proxy built; ``size``: the entries of a solved answer's
        ``ζ*``, a mismatch too when it is not :meth:`answer_size`. The key check comes first:
        another proxy's instance ``k`` is a step too, so an instance number alone says nothing.
        Ignored answers are counted in ``counters.rejections`` under ``reason`` and never reach a
        decision.
        """
        if not self.owns(key_id):
            return self._ignore(FOREIGN_KEY)
        try:
            issued_under = self.mechanism.key_id_of(k)
        except UnknownInstanceError:
            return self._ignore(STALE_KEY)
        if issued_under != int(key_id):
            return self._ignore(KEY_MISMATCH)
        if not awaited:
            return self._ignore(UNEXPECTED)
        try:
            if size is not None and size != self.answer_size(k):
                mismatch = True
        except UnknownInstanceError:  # the instance's epoch is gone: answer() refuses it, counted
            return Screening(SCREEN_DECIDE)
        if mismatch and int(k) not in self._resent and int(k) in self._instances:
            self._resent.add(int(k))
            self.counters.republished += 1
            mech = self.mechanism
            structure = mech.handshake_of(k) if isinstance(mech, SeparateMechanism) else mech.structure_of(k)
            return Screening(SCREEN_RESEND, structure=structure, instance=self._instances[int(k)])
        return Screening(SCREEN_DECIDE)

    def _ignore(self, reason: str) -> Screening:
        self.counters.rejections[reason] += 1
        return Screening(SCREEN_IGNORE, reason=reason)

    def answer(self, k: int, zeta: Array | None, *, ok: bool = True, reason: str = "",
               states: Array | None = None, duals: Array | None = None) -> Decision:
        """Decide the input of step ``k`` from the cloud's ``ζ*`` and multipliers ``duals``
        (``ok=False``: the cloud failed; ``duals=None`` or empty: none were sent).

        Separate form: ``zeta`` is the ũ sequence and ``states`` the predicted x̃ sequence.
        The time of this call is appended to :attr:`proxy_seconds`; instance ``k`` is no longer
        awaited afterwards, whatever the decision.
        """
        t0 = time.perf_counter()
        self._waiting.pop(int(k), None)
        try:
            return self._answer(k, zeta, ok=ok, reason=reason, states=states, duals=duals)
        finally:
            self.proxy_seconds.append(time.perf_counter() - t0)

    def _answer(self, k: int, zeta: Array | None, *, ok: bool, reason: str, states: Array | None,
                duals: Array | None) -> Decision:
        x = self._pending.get(int(k))
        if x is None:
            return self._reject(k, "answer for an unknown or stale instance")
        if not ok or zeta is None:
            return self._reject(k, reason or "cloud reported failure")
        zeta_ = np.asarray(zeta, dtype=np.float64).reshape(-1)
        try:
            size = self.answer_size(k)
            if zeta_.size != size:
                return self._reject(k, f"solution has {zeta_.size} entries, expected {size}")
            if not np.isfinite(zeta_).all():
                return self._reject(k, "solution contains NaN or Inf")
            mech = self.mechanism
            lam = None if duals is None or not np.size(duals) else np.asarray(duals, dtype=np.float64).reshape(-1)
            certified = local_fallback = False
            z_raw: Array | None
            if isinstance(mech, SeparateMechanism):
                rec = mech.recover(k, self._separate_solution(mech, k, zeta_, states))
                z_raw = rec.z_raw
                self.verified += 1
                if self.local_polish:
                    z, local_fallback = rec.z, bool(rec.fallback)
                    if rec.refine is not None:
                        self.local_seconds.append(rec.refine.seconds)
                else:
                    inst = self._instances.get(int(k))
                    x_t = getattr(inst, "x_tilde", None)
                    if x_t is None:
                        return self._reject(k, "answer for an unknown or stale instance")
                    scert = mech.certify(k, zeta_, states, lam, x_t)
                    if not scert.certified or scert.z is None:
                        return self._reject(k, UNCERTIFIED + scert.reason, z_raw=z_raw)
                    z, certified = scert.z, True
            elif self.local_polish:
                rec = mech.recover(k, zeta_)
                z, z_raw, local_fallback = rec.z, rec.z_raw, bool(rec.fallback)
                self.verified += 1
                if rec.refine is not None:
                    self.local_seconds.append(rec.refine.seconds)
            else:
                cert = mech.certify(k, zeta_, lam)
                z_raw = cert.z if cert.z.size else None
                self.verified += 1
                if not cert.certified:
                    return self._reject(k, UNCERTIFIED + cert.reason, z_raw=z_raw)
                z, certified = cert.z, True
        except MpcPrivacyError as exc:  # the project's refusals (mechanism, certificate, protocol) only:
            return self._reject(k, str(exc))  # a numpy ValueError of a shape slip is a bug and propagates
        if not np.isfinite(z).all():
            return self._reject(k, "recovered plan is not finite", z_raw=z_raw)
        G, rhs = self.mpc.G, self.mpc.rhs(x)
        if G.shape[0] and float(np.max(G @ z - rhs)) > CONSTRAINT_SLACK:
            return self._reject(k, "recovered plan violates the plain constraints", z_raw=z_raw)
        u0 = np.clip(z[: self.model.m], self.model.u_min, self.model.u_max)
        self._plan = (int(k), z.copy())
        self._pending.pop(int(k), None)
        self._instances.pop(int(k), None)
        self.counters.decisions[SOURCE_MPC] += 1
        self.certified += int(certified)
        return Decision(step=int(k), u=u0, source=SOURCE_MPC, z=z, z_raw=z_raw, certified=certified,
                        local_fallback=local_fallback)

    def _separate_solution(self, mech: SeparateMechanism, k: int, u_tilde: Array,
                           states: Array | None) -> SeparateSolution | Array:
        """The cloud's separate-form answer of instance ``k``: ``ũ`` ``(N, m̃)`` with its predicted
        ``x̃`` ``(N+1, ñ)`` when they are usable, else ``ũ`` alone (mapped back along the plain model)."""
        hs = mech.handshake_of(k)
        u = u_tilde.reshape(self.N, hs.m)
        if states is None or np.asarray(states).size != (self.N + 1) * hs.n:
            return u  # mapped back by the recursion along the plain model
        x = np.asarray(states, dtype=np.float64).reshape(self.N + 1, hs.n)
        if not np.isfinite(x).all():
            return u
        return SeparateSolution(index=int(k), epoch=hs.epoch, u_tilde=u, x_tilde=x, status=QPStatus.SOLVED,
                                solve_time=0.0, key_id=hs.key_id)

    def fallback(self, k: int, reason: str = "no answer by the deadline") -> Decision:
        """The fallback input of step ``k``: the next block of the last valid plan, in the box."""
        return self._reject(k, reason)

    def _reject(self, k: int, reason: str, *, z_raw: Array | None = None) -> Decision:
        self.counters.rejections[reason.split(":")[0]] += 1
        self.counters.decisions[SOURCE_FALLBACK] += 1
        m = self.model.m
        u = np.zeros(m)
        if self._plan is not None:
            j, z = self._plan
            offset = int(k) - j
            if 0 <= offset < self.N:
                u = z[offset * m:(offset + 1) * m]
            else:
                u = z[(self.N - 1) * m:]
        u = np.clip(u, self.model.u_min, self.model.u_max)
        return Decision(step=int(k), u=u, source=SOURCE_FALLBACK, reason=reason, z_raw=z_raw)
