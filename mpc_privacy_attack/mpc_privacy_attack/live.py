"""The curious cloud's bookkeeping, without ROS: feed it what the cloud sees, get estimates.

:class:`EavesdropperCore` is used by the live ``eavesdropper`` node and by ``mpc-privacy analyze``
alike, so the offline analysis of a bag reproduces the live estimates exactly (the same messages
in the same order give the same numbers). It knows the scheme (Kerckhoffs, Standing Assumption):
the mechanism name and horizon come with the structure; m and p follow from the dimensions.

Which attack runs for which mechanism (design.md table; the strongest that applies):

=============================  =====================================================================
``dense_full``                 Theorem 2 on (H, F, G, W, O), once per structure
``plain`` / ``dense``          Theorem 3 stream on (H, G, x₀ᵀF, W + Ox₀)
``permuted``/``dense_permuted`` exact spectrum (issue 9: permutation hides nothing) + Theorem 5 stream
``affine``                     exact spectrum on (G̃, ẽ)
``affine_permuted[_rekeyed]``  exact spectrum on (G̃, ẽ) + Theorem 6 stream, per key epoch
``separate[_rekeyed]``         Theorem 1 on the handshake (Ã, B̃, M̃)
``separate_affine``            Corollary 1
``separate_lifted*``, noise    Corollary 2 (the nonzero spectrum of A)
``polynomial``                 the polynomial remark
=============================  =====================================================================

No rclpy import.
"""

from __future__ import annotations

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

Array = NDArray[np.float64]

EXACT_SPECTRUM_INSTANCES = 2  # tried from instance 1 of an epoch; retried here if refused (two states)
#: Theorem 6 instances after which its (approximate) spectrum fixes the exact attack's global sign:
#: its eigenvalue error is a few per cent, far below the distance 2|λ| between λ and −λ.
SIGN_REFERENCE_INSTANCES = 20
#: Complete (instance, answer) pairs waited for beyond a missing one before Theorem 6 restarts.
GAP_PATIENCE = 5
MAX_ORPHANS = 1000
KEEP_INSTANCES = 256  # recent instances kept per epoch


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


def _float_items(diag: dict[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in diag.items()
            if isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool)}


@dataclass
class _Epoch:
    structure: dict[str, Any]
    instances: dict[int, dict[str, Any]] = field(default_factory=dict)
    order: list[int] = field(default_factory=list)
    exact_done: bool = False
    exact_used: int = 0  # instances the successful exact-spectrum attack used
    sign_resolved: bool = False
    theorem6: Theorem6Stream | None = None
    theorem3: Theorem3Stream | None = None
    last_paired: int | None = None
    solutions: dict[int, dict[str, Any]] = field(default_factory=dict)  # answers not yet paired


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
        self._epochs: dict[int, _Epoch] = {}
        self.latest: dict[str, Estimate] = {}
        self.refusals: dict[str, str] = {}
        self.instances_seen = 0
        self._handshakes: set[tuple[str, int]] = set()
        # Traffic of an epoch whose structure has not arrived yet (a transient_local structure can
        # be delivered after the first instances): replayed in arrival order once it arrives.
        self._orphans: list[tuple[str, dict[str, Any]]] = []

    # -- dimensions from the public structure -----------------------------------------
    @staticmethod
    def dimensions(structure: dict[str, Any]) -> tuple[int, int, int]:
        """``(N, m, p)`` from the structure: ``nv = Nm``, ``c = 2N(m + p)``."""
        N = int(structure["horizon"])
        nv = structure["H"].shape[0]
        c = structure["G"].shape[0]
        m = nv // N
        p = c // (2 * N) - m if c else 0
        return N, m, p

    def on_structure(self, structure: dict[str, Any]) -> list[Estimate]:
        """A (new) key epoch's structure; returns estimates that need only the structure."""
        epoch = int(structure["epoch"])
        if epoch in self._epochs:
            return []
        N, nv = int(structure["horizon"]), structure["H"].shape[0]
        if N < 1 or nv == 0 or nv % N or structure["H"].shape != (nv, nv) or structure["G"].shape[1:] not in (
                (nv,), (0,)):
            self.refusals["structure"] = f"inconsistent structure of epoch {epoch} (N = {N}, H {structure['H'].shape})"
            return []
        ep = _Epoch(structure)
        self._epochs[epoch] = ep
        for old in [e for e in self._epochs if e < epoch - 2]:
            del self._epochs[old]
        mech = structure["mechanism"]
        N, m, p = self.dimensions(structure)
        out: list[Estimate] = []
        if mech == "dense_full" and structure["F"].size and structure["O"].size:
            res = self._run("theorem2", lambda: theorem2_full(structure["H"], structure["F"], structure["G"],
                                                              structure["W"], structure["O"], N, m, p, n=self.n))
            if res is not None:
                out.append(self._publish("theorem2", mech, res, 0, -1, claims_A=True))
        if mech in ("plain", "dense"):
            try:
                ep.theorem3 = Theorem3Stream(structure["H"], structure["G"], N, m, p, n=self.n)
            except (AttackRefused, ValueError, np.linalg.LinAlgError) as exc:
                self.refusals["theorem3"] = str(exc)
        if mech.startswith("affine_permuted"):
            ep.theorem6 = Theorem6Stream(reg=self.theorem6_reg, n=self.n)
        orphans = [o for o in self._orphans if int(o[1]["epoch"]) == epoch]
        self._orphans = [o for o in self._orphans if int(o[1]["epoch"]) != epoch]
        for kind, view in orphans:
            out.extend(self.on_instance(view) if kind == "instance" else self.on_solution(view))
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

    def _orphan(self, kind: str, view: dict[str, Any]) -> list[Estimate]:
        if len(self._orphans) < MAX_ORPHANS and int(view["epoch"]) > max(self._epochs, default=-1):
            self._orphans.append((kind, view))
        return []

    def on_handshake(self, view: dict[str, Any]) -> list[Estimate]:
        """A separate-form handshake (Section 3): Theorem 1, Corollaries 1–2 or the polynomial
        remark, depending on the (public) mechanism; the whole attack needs nothing else."""
        hs = view["handshake"]
        key = ("handshake", hs.epoch)
        if key in self._handshakes:
            return []
        self._handshakes.add(key)
        n, m = hs.n, hs.m
        mech = hs.mechanism
        M = hs.M[: n + m, : n + m]
        if hs.degree > 1:
            from mpc_privacy_cloud.separate_mpc import monomials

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
        res = self._run(name, run)
        if res is None:
            return []
        if "eigenvalues_nonzero" in res.estimates:
            res.estimates["eigenvalues"] = res.estimates["eigenvalues_nonzero"]
        return [self._publish(name, mech, res, 0, -1)]

    def on_instance(self, instance: dict[str, Any]) -> list[Estimate]:
        """An instance sent to the cloud."""
        ep = self._epochs.get(int(instance["epoch"]))
        if ep is None:
            return self._orphan("instance", instance)
        k = int(instance["instance"])
        if k in ep.instances:
            return []  # duplicate
        ep.instances[k] = instance
        ep.order.append(k)
        self.instances_seen += 1
        out: list[Estimate] = []
        mech = ep.structure["mechanism"]
        N, m, p = self.dimensions(ep.structure)
        if ep.theorem3 is not None:
            try:
                ep.theorem3.update(instance["f"], instance["e"])
                res = ep.theorem3.estimate(with_cost_set=False)
            except (AttackRefused, ValueError, np.linalg.LinAlgError) as exc:
                self.refusals["theorem3"] = str(exc)
            else:
                out.append(self._publish("theorem3", mech, res, len(ep.order), k))
        if ep.theorem6 is not None and ep.solutions:
            out.extend(self._advance_theorem6(ep))
        self._prune(ep)
        uses_exact = mech in ("permuted", "dense_permuted", "affine") or mech.startswith("affine_permuted")
        # From the first instance of the epoch (the bound widths separate the rows), again at
        # EXACT_SPECTRUM_INSTANCES if that was refused (the bound variation separates them).
        if uses_exact and not ep.exact_done and len(ep.order) <= EXACT_SPECTRUM_INSTANCES and p > 0:
            used = len(ep.order)
            es = [ep.instances[i]["e"] for i in ep.order]
            res = self._run("exact_spectrum",
                            lambda: self._exact_attack(mech)(ep.structure["G"], es, m=m, p=p, N=N, n=self.n))
            ep.exact_done = res is not None or used >= EXACT_SPECTRUM_INSTANCES
            if res is not None:
                ep.exact_used = used
                out.append(self._publish("exact_spectrum", mech, res, used, k,
                                         sign_ambiguous=not res.diagnostics.get("global_sign_resolved", False)))
        return out

    def on_solution(self, solution: dict[str, Any]) -> list[Estimate]:
        """The cloud's answer ζ*_i (status 0/1 = solved)."""
        ep = self._epochs.get(int(solution["epoch"]))
        if ep is None:
            return self._orphan("solution", solution)
        if ep.theorem6 is None or int(solution["status"]) not in (0, 1):
            return []
        k = int(solution["instance"])
        if (ep.last_paired is not None and k <= ep.last_paired) or k in ep.solutions:
            return []
        ep.solutions[k] = solution
        return self._advance_theorem6(ep)

    def _advance_theorem6(self, ep: _Epoch) -> list[Estimate]:
        """Feed Theorem 6 the (f̃_i, ζ*_i) pairs in instance order, whatever order the two topics
        arrived in; a missing pair (a lost answer) restarts the stream, since it breaks the
        δ-dynamics eq:delta_system."""
        out: list[Estimate] = []
        while True:
            ready = sorted(k for k in ep.solutions if k in ep.instances)
            if not ready:
                return out
            k = ready[0]
            expected = None if ep.last_paired is None else ep.last_paired + 1
            if expected is not None and k != expected:
                if expected in ep.solutions or len(ready) < GAP_PATIENCE:
                    return out  # the missing instance or answer may still arrive
                ep.theorem6 = Theorem6Stream(reg=self.theorem6_reg, n=self.n)
            solution = ep.solutions.pop(k)
            ep.last_paired = k
            try:
                ep.theorem6.update(ep.instances[k]["f"], solution["zeta"])
                res = ep.theorem6.estimate()
            except (AttackRefused, ValueError, np.linalg.LinAlgError) as exc:
                self.refusals["theorem6"] = str(exc)
                continue
            out.append(self._publish("theorem6", ep.structure["mechanism"], res, ep.theorem6.count, k))
            out.extend(self._resolve_sign(ep, res))

    def _resolve_sign(self, ep: _Epoch, res: AttackResult) -> list[Estimate]:
        """The exact attack leaves a global sign open; Theorem 6's approximate spectrum fixes it."""
        if not (ep.exact_used and not ep.sign_resolved and ep.theorem6.count >= SIGN_REFERENCE_INSTANCES
                and "exact_spectrum" in self.latest):
            return []
        ep.sign_resolved = True
        N, m, p = self.dimensions(ep.structure)
        es = [ep.instances[i]["e"] for i in ep.order[:ep.exact_used]]
        ref = res.estimates["eigenvalues"]
        again = self._run("exact_spectrum", lambda: self._exact_attack(ep.structure["mechanism"])(
            ep.structure["G"], es, m=m, p=p, N=N, n=self.n, sign_reference=ref))
        if again is None:
            return []
        return [self._publish("exact_spectrum", ep.structure["mechanism"], again, ep.exact_used,
                              ep.last_paired or 0, sign_ambiguous=False)]

    # -- helpers ----------------------------------------------------------------------
    def _run(self, name: str, attack) -> AttackResult | None:
        try:
            return attack()
        except (AttackRefused, ExactSpectrumError, ValueError, np.linalg.LinAlgError) as exc:
            self.refusals[name] = str(exc)
            return None

    def _publish(self, name: str, mechanism: str, res: AttackResult, used: int, last: int, *,
                 claims_A: bool = False, sign_ambiguous: bool = False) -> Estimate:
        est = res.estimates
        A = est.get("A", est.get("A_hat", est.get("A_t")))
        B = est.get("B", est.get("B_t"))
        eig = est.get("eigenvalues")
        if eig is None and A is not None:
            eig = np.linalg.eigvals(A)
        estimate = Estimate(
            attack=name, mechanism=mechanism, instances_used=int(used), last_instance=int(last),
            eigenvalues=np.asarray(eig if eig is not None else [], dtype=np.complex128),
            A_hat=None if A is None else np.asarray(A, dtype=np.float64),
            B_hat=None if B is None else np.asarray(B, dtype=np.float64),
            residuals=_float_items(res.diagnostics), claims_A=claims_A, sign_ambiguous=sign_ambiguous,
        )
        self.latest[name] = estimate
        self.refusals.pop(name, None)
        return estimate


def evaluate(estimate: Estimate, A: Array, B: Array | None = None) -> dict[str, float | None]:
    """Errors against ground truth (outside the cloud's view): eigenvalue error after optimal
    matching (min over the global sign where the attack leaves it open), ε_A and ε_B where the
    attack claims A and B themselves."""
    from mpc_privacy_attack.attacks.metrics import eig_error

    true = np.linalg.eigvals(A)
    err: float | None = None
    if estimate.eigenvalues.size:
        err = eig_error(true, estimate.eigenvalues)
        if estimate.sign_ambiguous:
            err = min(err, eig_error(true, -estimate.eigenvalues))
    eps_A = eps_B = None
    if estimate.claims_A and estimate.A_hat is not None and estimate.A_hat.shape == A.shape:
        eps_A = float(np.linalg.norm(estimate.A_hat - A) / np.linalg.norm(A))
        if B is not None and estimate.B_hat is not None and estimate.B_hat.shape == B.shape:
            eps_B = float(np.linalg.norm(estimate.B_hat - B) / np.linalg.norm(B))
    return {"eig_rel_error": err, "eps_A": eps_A, "eps_B": eps_B}
