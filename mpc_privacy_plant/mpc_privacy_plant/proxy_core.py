"""The privacy proxy, without ROS: the only holder of the key.

For each plant state the proxy issues the transformed QP instance (and, when the key epoch
changes, the structure), maps the cloud's answer back (eq:zi_star_F, eq:T_input), checks it
against the plain problem it knows (finite, inside the input bounds, consistent with the plain
constraints G z ≤ W + O x), and decides the input: the first block of the recovered plan, or a
fallback — the next block of the last valid plan, projected into the input box — when the answer
is missing, failed or fails a check. Every decision is counted.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.qp import QPStatus
from mpc_privacy_cloud.separate_mpc import SeparateHandshake, SeparateInstance, SeparateSolution
from mpc_privacy_plant.mechanisms import (
    MECHANISMS,
    SEPARATE_VARIANTS,
    DenseMechanismError,
    MechanismError,
    SeparateMechanismError,
    make_mechanism,
)
from mpc_privacy_plant.mechanisms.dense import QPInstance, QPStructure
from mpc_privacy_plant.models import PlantModel

Array = NDArray[np.float64]

#: Absolute slack of the plain-constraint check G z ≤ W + O x (constraint units). The recovered
#: and polished plan satisfies the plain constraints to ~1e-12; an interior-point answer that is
#: not polished may be ~1e-8 outside. Anything beyond this is a wrong answer.
CONSTRAINT_SLACK = 1e-6

SOURCE_MPC = "mpc"
SOURCE_FALLBACK = "fallback"


@dataclass(frozen=True)
class Decision:
    """The input for plant step ``step`` and why (``source`` is ``"mpc"`` or ``"fallback"``)."""

    step: int
    u: Array
    source: str
    reason: str = ""
    z: Array | None = None
    solution_error: float = float("nan")


@dataclass
class ProxyCounters:
    """What happened to every step (reported in the session summary)."""

    decisions: Counter = field(default_factory=Counter)
    rejections: Counter = field(default_factory=Counter)
    rekeys: int = 0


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
    distribution, seed, rekey_every, refine:
        Key distribution (``"paper"`` or a better-conditioned one), seed (``None`` = OS entropy),
        key renewal period in instances, KKT polish of the answer on the plain problem.
    """

    def __init__(
        self,
        model: PlantModel,
        N: int,
        mechanism: str = "affine_permuted",
        *,
        distribution: str = "paper",
        seed: int | None = None,
        rekey_every: int | None = None,
        refine: bool = True,
    ) -> None:
        if mechanism not in MECHANISMS:
            raise MechanismError(f"unknown mechanism {mechanism!r}; known: {sorted(MECHANISMS)}")
        self.model = model
        self.N = N
        self.mpc = model.dense(N)  # the plain problem: the reference for every check
        self.separate = mechanism in SEPARATE_VARIANTS
        self.mechanism = make_mechanism(mechanism, model, N, distribution=distribution, seed=seed,
                                        rekey_every=rekey_every, refine=refine)
        self.counters = ProxyCounters()
        self._published_epoch: int | None = None
        self._plan: tuple[int, Array] | None = None  # (step the plan was made for, z)
        self._pending: dict[int, Array] = {}  # step -> state, for the plain checks

    # -- towards the cloud ----------------------------------------------------------
    def request(self, k: int, x_k: Array) -> tuple[QPStructure | SeparateHandshake | None,
                                                    QPInstance | SeparateInstance]:
        """The instance for step ``k`` (and the structure, or the separate-form handshake, if its
        epoch was not published yet)."""
        instance = self.mechanism.instance(k, x_k)
        self._pending[int(k)] = np.asarray(x_k, dtype=np.float64).copy()
        for old in [s for s in self._pending if s < k - 64]:
            del self._pending[old]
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
        return self.mechanism.handshake() if self.separate else self.mechanism.structure()

    def answer_size(self, k: int) -> int:
        """Entries of a valid answer to instance ``k``: ``Nm`` (dense ζ*) or ``N m̃`` (the separate
        form's ũ sequence, m̃ of the epoch the instance belongs to)."""
        if self.separate:
            return self.N * self.mechanism.handshake_of(k).m
        return int(self.mpc.H.shape[0])

    # -- from the cloud -------------------------------------------------------------
    def answer(self, k: int, zeta: Array | None, *, ok: bool = True, reason: str = "",
               states: Array | None = None) -> Decision:
        """Decide the input of step ``k`` from the cloud's ``ζ*`` (``ok=False``: the cloud failed).

        Separate form: ``zeta`` is the ũ sequence and ``states`` the predicted x̃ sequence.
        """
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
            rec = self.mechanism.recover(k, self._separate_solution(k, zeta_, states) if self.separate else zeta_)
        except (DenseMechanismError, SeparateMechanismError, KeyError, ValueError) as exc:
            return self._reject(k, str(exc))
        z = rec.z
        if not np.isfinite(z).all():
            return self._reject(k, "recovered plan is not finite")
        G, rhs = self.mpc.G, self.mpc.rhs(x)
        if G.shape[0] and float(np.max(G @ z - rhs)) > CONSTRAINT_SLACK:
            return self._reject(k, "recovered plan violates the plain constraints")
        u0 = np.clip(z[: self.model.m], self.model.u_min, self.model.u_max)
        self._plan = (int(k), z.copy())
        self._pending.pop(int(k), None)
        self.counters.decisions[SOURCE_MPC] += 1
        return Decision(step=int(k), u=u0, source=SOURCE_MPC, z=z)

    def _separate_solution(self, k: int, u_tilde: Array, states: Array | None) -> SeparateSolution | Array:
        hs = self.mechanism.handshake_of(k)
        u = u_tilde.reshape(self.N, hs.m)
        if states is None or np.asarray(states).size != (self.N + 1) * hs.n:
            return u  # mapped back by the recursion along the plain model
        x = np.asarray(states, dtype=np.float64).reshape(self.N + 1, hs.n)
        if not np.isfinite(x).all():
            return u
        return SeparateSolution(index=int(k), epoch=hs.epoch, u_tilde=u, x_tilde=x, status=QPStatus.SOLVED,
                                solve_time=0.0)

    def fallback(self, k: int, reason: str = "no answer by the deadline") -> Decision:
        """The fallback input of step ``k``: the next block of the last valid plan, in the box."""
        return self._reject(k, reason)

    def _reject(self, k: int, reason: str) -> Decision:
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
        return Decision(step=int(k), u=u, source=SOURCE_FALLBACK, reason=reason)
