"""The curious cloud's bookkeeping, without ROS: feed it what the cloud sees, get estimates.

:class:`EavesdropperCore` is used by the live ``eavesdropper`` node and by ``mpc-privacy analyze``
alike, so the offline analysis of a bag reproduces the live estimates exactly (the same messages
in the same order give the same numbers). Its inputs are the protocol's dataclasses
(:mod:`mpc_privacy_cloud.protocol`: ``QPStructure``, ``QPInstance``, ``SeparateHandshake``,
``CloudAnswer``), converted from the messages by ``msg_convert``. It knows the scheme (Kerckhoffs, Standing Assumption):
the mechanism name and horizon come with the structure; m and p follow from the dimensions.

Which attack runs for which mechanism (design.md table; the strongest that applies):

=============================  =====================================================================
``dense_full``                 Theorem 2 on (H, F, G, W, O), once per structure (n = rows of F)
``plain`` / ``dense``          Theorem 3 stream on (H, G, x₀ᵀF, W + Ox₀)
``permuted``/``dense_permuted`` exact spectrum (issue 9: permutation hides nothing; Theorem 5 is
                               in the attack library, not run live)
``affine``                     exact spectrum on (G̃, ẽ)
``affine_permuted*``           exact spectrum on (G̃, ẽ) (row-scaled variant for ``*_scaled*``)
                               + Theorem 6 stream, per key
``separate[_rekeyed]``         Theorem 1 on the handshake (Ã, B̃, M̃)
``separate_affine``            Corollary 1
``separate_lifted*``, noise    Corollary 2 (the nonzero spectrum of A)
``polynomial``                 the polynomial remark
=============================  =====================================================================

Traffic is grouped by key identity: the ``key_id`` of the messages when it is nonzero (a random
64-bit identifier the proxy draws per key), else the key epoch (older bags, in-process views), so
two keys that share an epoch number (proxy cleanup → configure restarts the count) are never mixed.
An attempt that gives no estimate is kept as a :class:`Refusal` (``take_refusals``): the live node
publishes it with a status, the offline analysis lists it.

An exact-spectrum answer is not the end of its key (issue 16): every later instance of the key is
checked against it (the rows it read as inputs must keep their bounds, :meth:`EavesdropperCore._check_exact`).
The first agreement republishes the answer with ``instances_confirmed = 1`` and
``instance_check_residual`` (≤ 1) among its residuals, next to ``verification_residual`` (the
a-posteriori check of the attack itself); a contradiction withdraws the answer and runs the
attack again on more instances (the revised answer carries ``revised_after_contradiction``), or
records the refusal "contradicted".

No rclpy import.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_attack.attacks import (
    AttackRefused,
    AttackResult,
    Theorem3Stream,
    Theorem6Stream,
    corollary1_affine,
    corollary2_lifted,
    polynomial_input_remark,
    theorem1_separate,
    theorem2_full,
)
from mpc_privacy_attack.attacks.exact_spectrum import ExactSpectrumError, exact_spectrum_attack
from mpc_privacy_attack.attacks.exact_spectrum_scaled import scaled_exact_spectrum_attack
from mpc_privacy_attack.attacks.metrics import eig_error, unmatched_count
from mpc_privacy_attack.attacks.row_pairing import bound_rounding
from mpc_privacy_cloud.mpc.separate import monomials
from mpc_privacy_cloud.protocol import CloudAnswer, CloudView, QPInstance, QPStructure, SeparateHandshake

Array = NDArray[np.float64]

EXACT_SPECTRUM_INSTANCES = 2  # tried from instance 1 of an epoch; retried here if refused (two states)
#: Theorem 6 instances after which its (approximate) spectrum fixes the exact attack's global sign:
#: its eigenvalue error is a few per cent, far below the distance 2|λ| between λ and −λ.
SIGN_REFERENCE_INSTANCES = 20
#: Complete (instance, answer) pairs waited for beyond a missing one before Theorem 6 restarts.
GAP_PATIENCE = 5
MAX_ORPHANS = 1000
KEEP_INSTANCES = 256  # recent instances kept per key
KEEP_KEYS = 3  # keys whose traffic is kept (the current one and the two before it)
RETIRED_KEYS = 1024  # forgotten keys remembered, so that their late traffic is dropped, not orphaned
#: Refusals kept for :meth:`EavesdropperCore.take_refusals` (the node takes them after every
#: message; a caller that never does, e.g. the offline replay, keeps only the newest ones).
PENDING_REFUSALS = 1000
#: Refusals that more data of the same key may lift ("not enough data yet": STATUS_COLLECTING).
COLLECTING_CONDITIONS = frozenset({"I >= n+3", "I > n", "I >= n+1"})
#: Refusals of an attack that is tried again on more instances of the key which those may lift
#: (the exact spectrum on one instance: no bound variation yet to separate the rows).
RETRY_CONDITIONS = frozenset({"rows_separable"})

#: A key's identity: ("id", key_id) when the messages carry a nonzero key_id, else ("epoch", epoch).
KeyIdentity = tuple[str, int]


def key_identity(item: CloudView) -> KeyIdentity:
    """The key a structure, instance, handshake or answer belongs to: its nonzero ``key_id``, else
    its key epoch (see the module text)."""
    epoch = item.key_epoch if isinstance(item, CloudAnswer) else item.epoch
    return ("id", int(item.key_id)) if item.key_id else ("epoch", int(epoch))


def _vector(value: Array | None) -> Array:
    """A vector field of an instance, empty where it was not sent (``None``)."""
    return np.zeros(0) if value is None else value


@dataclass(frozen=True)
class Estimate:
    """One published estimate (what ``AttackEstimate`` carries, before ground truth)."""

    attack: str
    mechanism: str
    instances_used: int
    last_instance: int
    eigenvalues: NDArray[np.complex128]
    A_hat: Array | None = None
    B_hat: Array | None = None
    residuals: dict[str, float] = field(default_factory=dict)
    claims_A: bool = False  # True when the attack claims A itself (not up to similarity)
    sign_ambiguous: bool = False  # spectrum known up to a global sign (exact spectrum attack)
    key_id: int = 0  # key identifier of the data the estimate rests on (0: the messages carry none)
    verified: bool = False  # the attack checked its answer against the data it saw
    verification_residual: float = float("nan")  # residual of that check (NaN when not verified)


@dataclass(frozen=True)
class Refusal:
    """One attack attempt without an estimate (``AttackEstimate`` with status REFUSED or COLLECTING).

    ``condition`` is the failed precondition (:class:`AttackRefused`'s ``condition``, or the
    exception type for malformed data); ``collecting`` is True when more data of the same key
    may lift the refusal ("not enough data yet").
    """

    attack: str
    mechanism: str
    condition: str
    reason: str
    key_id: int = 0
    instances_used: int = 0
    last_instance: int = -1
    collecting: bool = False


def _float_items(diag: dict[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in diag.items()
            if isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool)}


@dataclass
class _Epoch:
    """Everything the eavesdropper keeps about one key (one structure)."""

    mechanism: str
    structure: QPStructure | None = None  # None for a separate-form handshake
    key_id: int = 0
    instances: dict[int, QPInstance] = field(default_factory=dict)
    order: list[int] = field(default_factory=list)
    exact_done: bool = False  # no further first attempt of the exact attack (answered, or refused at 2)
    exact_used: int = 0  # instances the published exact-spectrum answer used
    exact_used_idx: list[int] = field(default_factory=list)  # their indices
    exact_result: AttackResult | None = None  # the published exact answer (None: none, or contradicted)
    exact_confirmed: int = 0  # later instances of the key that agreed with it (issue 16)
    sign_resolved: bool = False
    theorem6: Theorem6Stream | None = None
    theorem3: Theorem3Stream | None = None
    last_paired: int | None = None
    solutions: dict[int, CloudAnswer] = field(default_factory=dict)  # answers not yet paired
    gaps: int = 0  # gaps in the paired (instance, answer) sequence (each breaks Theorem 6's chain)


class EavesdropperCore:
    """Turns the stream structure → instances → solutions into estimates (see the module table).

    Parameters
    ----------
    n:
        State dimension if the cloud knows it (side-knowledge); otherwise chosen from gaps.
    theorem6_reg:
        Relative Tikhonov weight of the Theorem 6 relaxation (see attacks.theorem6).
    """

    def __init__(self, *, n: int | None = None, theorem6_reg: float = 1e-6) -> None:
        self.n = n
        self.theorem6_reg = theorem6_reg
        self._epochs: dict[KeyIdentity, _Epoch] = {}
        self._retired: deque[KeyIdentity] = deque(maxlen=RETIRED_KEYS)
        self.latest: dict[str, Estimate] = {}
        self.refusals: dict[str, str] = {}
        self._new_refusals: deque[Refusal] = deque(maxlen=PENDING_REFUSALS)
        self.instances_seen = 0
        self._handshakes: set[KeyIdentity] = set()
        # Traffic of a key whose structure has not arrived yet (a transient_local structure can
        # be delivered after the first instances): replayed in arrival order once it arrives.
        self._orphans: list[QPInstance | CloudAnswer] = []

    def take_refusals(self) -> list[Refusal]:
        """The refusals recorded since the last call (oldest first), and forget them."""
        out = list(self._new_refusals)
        self._new_refusals.clear()
        return out

    # -- dimensions from the public structure -----------------------------------------
    @staticmethod
    def dimensions(structure: QPStructure) -> tuple[int, int, int]:
        """``(N, m, p)`` from the structure: ``nv = Nm``, ``c = 2N(m + p)``."""
        N = structure.horizon
        nv = structure.n_variables
        c = structure.n_constraints
        m = nv // N
        p = c // (2 * N) - m if c else 0
        return N, m, p

    def on_structure(self, structure: QPStructure) -> list[Estimate]:
        """A (new) key's structure; returns estimates that need only the structure."""
        key = key_identity(structure)
        epoch = structure.epoch
        if key in self._epochs or key in self._retired:
            return []
        N, nv = structure.horizon, structure.n_variables
        if N < 1 or nv == 0 or nv % N or structure.H.shape != (nv, nv) or structure.G.shape[1] != nv:
            self._refuse("structure", structure.mechanism, "consistent structure",
                         f"inconsistent structure of epoch {epoch} (N = {N}, H {structure.H.shape})",
                         key_id=key[1] if key[0] == "id" else 0)
            return []
        ep = _Epoch(structure.mechanism, structure, key_id=key[1] if key[0] == "id" else 0)
        self._epochs[key] = ep
        while len(self._epochs) > KEEP_KEYS:  # forget the oldest key (insertion order)
            old = next(iter(self._epochs))
            del self._epochs[old]
            self._retired.append(old)
        mech = structure.mechanism
        N, m, p = self.dimensions(structure)
        out: list[Estimate] = []
        F, W, O = structure.F, structure.W, structure.O
        if mech == "dense_full" and F is not None and W is not None and O is not None:
            # Theorem 2 needs no side knowledge: n is the number of rows of F.
            res = self._run("theorem2", ep, lambda: theorem2_full(structure.H, F, structure.G, W, O, N, m, p))
            if res is not None:
                out.append(self._publish("theorem2", ep, res, 0, -1, claims_A=True))
        if mech in ("plain", "dense"):
            try:
                ep.theorem3 = Theorem3Stream(structure.H, structure.G, N, m, p, n=self.n)
            except (AttackRefused, ValueError, np.linalg.LinAlgError) as exc:
                self._refuse_exc("theorem3", ep, exc)
        if mech.startswith("affine_permuted"):
            ep.theorem6 = Theorem6Stream(reg=self.theorem6_reg, n=self.n)
        orphans = [o for o in self._orphans if key_identity(o) == key]
        self._orphans = [o for o in self._orphans if key_identity(o) != key]
        for item in orphans:
            out.extend(self.on_instance(item) if isinstance(item, QPInstance) else self.on_solution(item))
        return out

    @staticmethod
    def _exact_attack(mechanism: str):
        """The exact-spectrum attack for the (public) mechanism: the row-scaled variant undoes D first."""
        return scaled_exact_spectrum_attack if "scaled" in mechanism else exact_spectrum_attack

    @staticmethod
    def _prune(ep: _Epoch) -> None:
        """Bound the memory of a long epoch: keep the first instances (the exact attack's) and a
        window of recent ones (Theorem 6 pairing)."""
        if len(ep.instances) <= KEEP_INSTANCES:
            return
        keep = set(ep.order[:EXACT_SPECTRUM_INSTANCES]) | set(ep.order[-KEEP_INSTANCES:])
        for k in [k for k in ep.instances if k not in keep]:
            del ep.instances[k]
        for k in [k for k in ep.solutions if k not in keep]:
            del ep.solutions[k]

    def _lookup(self, item: QPInstance | CloudAnswer) -> _Epoch | None:
        """The key an instance or answer belongs to: by ``key_id``; a message without one (0)
        goes to the newest key of its epoch (what a sender that fills no identifier means)."""
        ep = self._epochs.get(key_identity(item))
        if ep is None and not item.key_id:
            epoch = item.key_epoch if isinstance(item, CloudAnswer) else item.epoch
            same_epoch = [e for e in self._epochs.values() if e.structure is not None and e.structure.epoch == epoch]
            ep = same_epoch[-1] if same_epoch else None
        return ep

    def _orphan(self, item: QPInstance | CloudAnswer) -> list[Estimate]:
        """Keep traffic of a key not seen yet (its structure may come later); drop that of a forgotten key."""
        if len(self._orphans) < MAX_ORPHANS and key_identity(item) not in self._retired:
            self._orphans.append(item)
        return []

    def on_handshake(self, hs: SeparateHandshake) -> list[Estimate]:
        """A separate-form handshake (Section 3): Theorem 1, Corollaries 1–2 or the polynomial
        remark, depending on the (public) mechanism; the whole attack needs nothing else."""
        key = key_identity(hs)
        if key in self._handshakes:
            return []
        self._handshakes.add(key)
        ep = _Epoch(hs.mechanism, key_id=key[1] if key[0] == "id" else 0)
        n, m = hs.n, hs.m
        mech = hs.mechanism
        M = hs.M[: n + m, : n + m]
        if hs.degree > 1:
            def dynamics(x: Array, u: Array) -> Array:
                return hs.A @ x + hs.B @ u + hs.E_z @ monomials(x, hs.degree) + hs.c_x

            def stage_cost(x: Array, u: Array) -> float:
                psi = np.concatenate([x, u, monomials(x, hs.degree), [1.0]])
                return float(psi @ hs.M @ psi)

            name, run = "polynomial_remark", lambda: polynomial_input_remark(dynamics, stage_cost, n, m, hs.degree)
        elif "lifted" in mech or mech == "structured_noise":
            name, run = "corollary2", lambda: corollary2_lifted(hs.A, hs.B, M)
        elif "affine" in mech:
            name, run = "corollary1", lambda: corollary1_affine(hs.A, hs.B, M, offset=hs.c_x)
        else:
            name, run = "theorem1", lambda: theorem1_separate(hs.A, hs.B, M)
        res = self._run(name, ep, run)
        if res is None:
            return []
        if "eigenvalues_nonzero" in res.estimates:
            res.estimates["eigenvalues"] = res.estimates["eigenvalues_nonzero"]
        return [self._publish(name, ep, res, 0, -1)]

    def on_instance(self, instance: QPInstance) -> list[Estimate]:
        """An instance sent to the cloud."""
        ep = self._lookup(instance)
        if ep is None:
            return self._orphan(instance)
        assert ep.structure is not None  # only dense-form keys are looked up
        k = instance.index
        if k in ep.instances:
            return []  # duplicate
        ep.instances[k] = instance
        ep.order.append(k)
        self.instances_seen += 1
        out: list[Estimate] = []
        mech = ep.mechanism
        p = self.dimensions(ep.structure)[2]
        if ep.theorem3 is not None:
            try:
                ep.theorem3.update(_vector(instance.f), _vector(instance.e))
                res = ep.theorem3.estimate(with_cost_set=False)
            except (AttackRefused, ValueError, np.linalg.LinAlgError) as exc:
                self._refuse_exc("theorem3", ep, exc, used=len(ep.order), last=k)
            else:
                out.append(self._publish("theorem3", ep, res, len(ep.order), k))
        if ep.theorem6 is not None and ep.solutions:
            out.extend(self._advance_theorem6(ep))
        self._prune(ep)
        uses_exact = mech in ("permuted", "dense_permuted", "affine") or mech.startswith("affine_permuted")
        # From the first instance of the epoch (the bound widths separate the rows), again at
        # EXACT_SPECTRUM_INSTANCES if that was refused (the bound variation separates them). Once
        # answered, every later instance of the key is checked against the answer (issue 16).
        if uses_exact and p > 0:
            if ep.exact_result is not None:
                out.extend(self._check_exact(ep, k))
            elif not ep.exact_done and len(ep.order) <= EXACT_SPECTRUM_INSTANCES:
                used_idx = list(ep.order)
                exact = self._exact(ep, used_idx, retried=len(used_idx) < EXACT_SPECTRUM_INSTANCES)
                ep.exact_done = exact is not None or len(used_idx) >= EXACT_SPECTRUM_INSTANCES
                if exact is not None:
                    out.append(self._adopt_exact(ep, exact, used_idx))
        return out

    def _exact(self, ep: _Epoch, used_idx: list[int], *, retried: bool = False,
               sign_reference: object = None) -> AttackResult | None:
        """The exact-spectrum attack (row-scaled variant for ``*_scaled*``) on the instances ``used_idx``."""
        assert ep.structure is not None
        N, m, p = self.dimensions(ep.structure)
        es = [_vector(ep.instances[i].e) for i in used_idx]
        G = ep.structure.G
        attack = self._exact_attack(ep.mechanism)
        return self._run("exact_spectrum", ep, lambda: attack(G, es, m=m, p=p, N=N, n=self.n,
                                                              sign_reference=sign_reference),
                         used=len(used_idx), last=used_idx[-1], retried=retried)

    def _adopt_exact(self, ep: _Epoch, exact: AttackResult, used_idx: list[int]) -> Estimate:
        """Publish an exact answer and keep it for the checks of later instances."""
        ep.exact_result, ep.exact_used, ep.exact_used_idx, ep.exact_confirmed = exact, len(used_idx), used_idx, 0
        exact.diagnostics.setdefault("instances_confirmed", 0)
        return self._publish("exact_spectrum", ep, exact, len(used_idx), used_idx[-1],
                             sign_ambiguous=not exact.diagnostics.get("global_sign_resolved", False))

    def _check_exact(self, ep: _Epoch, k: int) -> list[Estimate]:
        """Check a new instance ``k`` of the key against the published exact answer.

        The answer names the rows of G̃ it read as input constraints (``input_rows``); an input
        row's bound ``ẽ = P(W − Gr)`` (times D when scaled) has a zero O-row, so it is the same in
        every instance of the key up to the rounding of ``ẽ`` (``row_pairing.bound_rounding``).
        The ratio of the largest variation to that bound is ``instance_check_residual``. Agreement
        counts the instance (``instances_confirmed``; the first agreement republishes the answer
        with it, so a one-instance answer is seen confirmed); a contradiction revisits the answer:
        the attack runs again on the answer's instances plus ``k`` (bound variation now separates
        the rows), and its answer replaces the published one, or its refusal withdraws it.
        """
        res = ep.exact_result
        assert res is not None
        rows = np.asarray(res.estimates.get("input_rows", np.zeros(0, dtype=np.intp)), dtype=np.intp)
        ref = _vector(ep.instances[ep.exact_used_idx[0]].e) if ep.exact_used_idx[0] in ep.instances else None
        new = _vector(ep.instances[k].e)
        if ref is None or ref.shape != new.shape or rows.size == 0:
            return []
        bound = bound_rounding(np.column_stack([ref, new]))
        check = float(np.abs(new[rows] - ref[rows]).max() / bound) if bound > 0 else float("inf")
        if check <= 1.0:
            ep.exact_confirmed += 1
            res.diagnostics["instances_confirmed"] = ep.exact_confirmed
            res.diagnostics["instance_check_residual"] = max(check, float(res.diagnostics.get(
                "instance_check_residual", 0.0)))
            if ep.exact_confirmed > 1:
                return []
            return [self._publish("exact_spectrum", ep, res, ep.exact_used, k,
                                  sign_ambiguous=not res.diagnostics.get("global_sign_resolved", False))]
        # Contradicted: the split the answer rests on is wrong. Withdraw it and revisit.
        ep.exact_result = None
        if self.latest.get("exact_spectrum") is not None and self.latest["exact_spectrum"].key_id == ep.key_id:
            del self.latest["exact_spectrum"]
        used_idx = [*ep.exact_used_idx[:EXACT_SPECTRUM_INSTANCES], k]
        again = self._exact(ep, used_idx)
        if again is None:
            self._refuse("exact_spectrum", ep.mechanism, "contradicted",
                         f"instance {k} contradicts the published answer (input-row bound variation "
                         f"{check:.1e} times the rounding bound) and the attack on {len(used_idx)} instances "
                         "refuses", key_id=ep.key_id, used=len(used_idx), last=k)
            return []
        again.diagnostics["revised_after_contradiction"] = 1
        return [self._adopt_exact(ep, again, used_idx)]

    def on_solution(self, solution: CloudAnswer) -> list[Estimate]:
        """The cloud's answer ζ*_i (status 0/1 = solved)."""
        ep = self._lookup(solution)
        if ep is None:
            return self._orphan(solution)
        if ep.theorem6 is None or not solution.ok:
            return []
        k = solution.instance
        if (ep.last_paired is not None and k <= ep.last_paired) or k in ep.solutions:
            return []
        ep.solutions[k] = solution
        return self._advance_theorem6(ep)

    def _advance_theorem6(self, ep: _Epoch) -> list[Estimate]:
        """Feed Theorem 6 the (f̃_i, ζ*_i) pairs in instance order, whatever order the two topics
        arrived in.

        A missing pair (a lost instance or answer, or a proxy that stopped serving for a while)
        breaks the δ-dynamics eq:delta_system across it: once ``GAP_PATIENCE`` later pairs are
        complete, the missing ones are given up, the stream's chain of differences restarts at
        the next pair (:meth:`Theorem6Stream.break_chain`) and the columns collected before the
        gap are kept (same key). Answers whose instance never came are dropped then.
        """
        out: list[Estimate] = []
        stream = ep.theorem6
        assert stream is not None
        while True:
            ready = sorted(k for k in ep.solutions if k in ep.instances)
            if not ready:
                return out
            k = ready[0]
            expected = None if ep.last_paired is None else ep.last_paired + 1
            if expected is not None and k != expected:
                if len(ready) < GAP_PATIENCE:
                    return out  # the missing instance or answer may still arrive
                stream.break_chain()
                ep.gaps += 1
                for lost in [j for j in ep.solutions if j < k]:
                    del ep.solutions[lost]  # an answer whose instance never came
            solution = ep.solutions.pop(k)
            ep.last_paired = k
            try:
                stream.update(_vector(ep.instances[k].f), solution.zeta)
                res = stream.estimate()
            except (AttackRefused, ValueError, np.linalg.LinAlgError) as exc:
                self._refuse_exc("theorem6", ep, exc, used=stream.count, last=k)
                continue
            res.diagnostics["gaps"] = ep.gaps
            out.append(self._publish("theorem6", ep, res, stream.count, k))
            out.extend(self._resolve_sign(ep, res))

    def _resolve_sign(self, ep: _Epoch, res: AttackResult) -> list[Estimate]:
        """The exact attack leaves a global sign open; Theorem 6's approximate spectrum fixes it."""
        if not (ep.exact_used and not ep.sign_resolved and ep.theorem6 is not None
                and ep.theorem6.count >= SIGN_REFERENCE_INSTANCES and "exact_spectrum" in self.latest):
            return []
        ep.sign_resolved = True
        if ep.exact_result is None or any(i not in ep.instances for i in ep.exact_used_idx):
            return []
        again = self._exact(ep, ep.exact_used_idx, sign_reference=res.estimates["eigenvalues"])
        if again is None:
            return []
        again.diagnostics.update({k: v for k, v in (ep.exact_result.diagnostics.items() if ep.exact_result else ())
                                  if k in ("instances_confirmed", "instance_check_residual")})
        ep.exact_result = again
        return [self._publish("exact_spectrum", ep, again, ep.exact_used,
                              ep.last_paired or 0, sign_ambiguous=False)]

    # -- helpers ----------------------------------------------------------------------
    def _run(self, name: str, ep: _Epoch, attack: Callable[[], AttackResult], *, used: int = 0, last: int = -1,
             retried: bool = False) -> AttackResult | None:
        """Run one attack; a refusal (or malformed data) is recorded and gives ``None``.

        ``retried``: the attack will be tried again on more data of this key (a refusal of a
        condition in :data:`RETRY_CONDITIONS` is then "collecting"). Programming errors
        (TypeError, …) are not caught: the node's guarded callback counts them.
        """
        try:
            return attack()
        except (AttackRefused, ExactSpectrumError, ValueError, np.linalg.LinAlgError) as exc:
            self._refuse_exc(name, ep, exc, used=used, last=last, retried=retried)
            return None

    def _refuse_exc(self, name: str, ep: _Epoch, exc: Exception, *, used: int = 0, last: int = -1,
                    retried: bool = False) -> None:
        """Record the refusal ``exc`` of attack ``name`` on the data of key ``ep``."""
        condition = exc.condition if isinstance(exc, AttackRefused) else type(exc).__name__
        collecting = condition in COLLECTING_CONDITIONS or (retried and condition in RETRY_CONDITIONS)
        self._refuse(name, ep.mechanism, condition, str(exc), key_id=ep.key_id,
                     used=used, last=last, collecting=collecting)

    def _refuse(self, name: str, mechanism: str, condition: str, reason: str, *, key_id: int = 0, used: int = 0,
                last: int = -1, collecting: bool = False) -> None:
        self.refusals[name] = reason
        self._new_refusals.append(Refusal(attack=name, mechanism=mechanism, condition=condition, reason=reason,
                                          key_id=int(key_id), instances_used=int(used), last_instance=int(last),
                                          collecting=collecting))

    def _publish(self, name: str, ep: _Epoch, res: AttackResult, used: int, last: int, *,
                 claims_A: bool = False, sign_ambiguous: bool = False) -> Estimate:
        est = res.estimates
        A = est.get("A", est.get("A_hat", est.get("A_t")))
        B = est.get("B", est.get("B_t"))
        eig = est.get("eigenvalues")
        if eig is None and A is not None:
            eig = np.linalg.eigvals(A)
        # An attack that checked its answer a posteriori says so: either a ``verified`` flag, or the
        # residual of the check and the bound it had to meet (exact spectrum: data_reproduced).
        diag = res.diagnostics
        verified = bool(diag.get("verified", False)) or (
            "verification_residual" in diag and "verification_bound" in diag
            and float(diag["verification_residual"]) <= float(diag["verification_bound"]))
        estimate = Estimate(
            attack=name, mechanism=ep.mechanism, instances_used=int(used), last_instance=int(last),
            eigenvalues=np.asarray(eig if eig is not None else [], dtype=np.complex128),
            A_hat=None if A is None else np.asarray(A, dtype=np.float64),
            B_hat=None if B is None else np.asarray(B, dtype=np.float64),
            residuals=_float_items(res.diagnostics), claims_A=claims_A, sign_ambiguous=sign_ambiguous,
            key_id=ep.key_id, verified=verified,
            verification_residual=float(res.diagnostics.get("verification_residual", float("nan")))
            if verified else float("nan"),
        )
        self.latest[name] = estimate
        self.refusals.pop(name, None)
        return estimate


def evaluate(estimate: Estimate, A: Array, B: Array | None = None) -> dict[str, float | int | None]:
    """Errors against ground truth (outside the cloud's view).

    Returns ``eig_rel_error``: the eigenvalue error of :func:`~.attacks.metrics.eig_error` (optimal
    matching, min over the global sign where the attack leaves it open), ``None`` when there is no
    estimate or when the error is infinite, i.e. the estimate has a different number of
    eigenvalues than A (JSON has no infinity); ``eig_unmatched``: how many eigenvalues are
    missing or extra (0 when the counts agree: a positive count means an infinite error);
    ``eps_A``, ``eps_B``: ε_A and ε_B (eq:A_error_index) where the attack claims A and B themselves.
    """
    true = np.linalg.eigvals(A)
    err: float | None = None
    unmatched = 0
    if estimate.eigenvalues.size:
        unmatched = unmatched_count(true, estimate.eigenvalues)
        err = eig_error(true, estimate.eigenvalues)
        if estimate.sign_ambiguous:
            err = min(err, eig_error(true, -estimate.eigenvalues))
        if not np.isfinite(err):
            err = None
    eps_A = eps_B = None
    if estimate.claims_A and estimate.A_hat is not None and estimate.A_hat.shape == A.shape:
        eps_A = float(np.linalg.norm(estimate.A_hat - A) / np.linalg.norm(A))
        if B is not None and estimate.B_hat is not None and estimate.B_hat.shape == B.shape:
            eps_B = float(np.linalg.norm(estimate.B_hat - B) / np.linalg.norm(B))
    return {"eig_rel_error": err, "eig_unmatched": unmatched, "eps_A": eps_A, "eps_B": eps_B}
