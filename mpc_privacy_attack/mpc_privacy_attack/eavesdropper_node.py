"""The ``eavesdropper`` node: sees exactly what the cloud receives and sends, and learns from it.

Subscribes ``/cloud/qp_structure`` (transient_local, so joining late loses nothing of the current
epoch), ``/cloud/qp_instance`` and ``/cloud/qp_solution``; runs the strongest attack the observed
mechanism admits, incrementally (:class:`~mpc_privacy_attack.eavesdropper_core.EavesdropperCore`), and
publishes ``/attack/estimate`` per update. Errors against ground truth are filled only when a
ground-truth model file is given (parameter ``ground_truth_model_file``).

An update that gives no estimate is published too, with ``status`` STATUS_COLLECTING (not enough
data of this key yet) or STATUS_REFUSED (a precondition failed) and the ``reason``; each distinct
refusal (attack, failed condition) is logged once. ``key_id`` names the key the data belong to.

The attacks never slow the loop they watch (issue 17): the subscription callbacks only queue the
message (:class:`~mpc_privacy_attack.attack_worker.AttackWorker`, parameter ``attack_queue`` =
its capacity) and the attack updates run on the worker's own thread. A stream message that finds
the queue full is skipped and counted (``skipped`` in the ``attack`` entry of summary.json, and
one throttled WARN); structures and handshakes are never skipped. ``attack_queue = 0`` runs the
updates in the callbacks, as before.
"""

from __future__ import annotations

import sys
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile

from mpc_privacy_attack.attack_worker import DEFAULT_CAPACITY, AttackWorker
from mpc_privacy_attack.eavesdropper_core import EavesdropperCore, Estimate, Refusal, evaluate
from mpc_privacy_attack.eigen_format import format_eigenvalues
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.main import guarded, run_node
from mpc_privacy_cloud.ros.msg_convert import (
    MessageError,
    answer_from_msg,
    handshake_from_msg,
    instance_from_msg,
    matrix_to_msg,
    structure_from_msg,
)
from mpc_privacy_cloud.ros.params import DYNAMIC, ParameterSet, non_negative
from mpc_privacy_msgs.msg import AttackEstimate, QPInstance, QPSolution, QPStructure, SeparateHandshake
from mpc_privacy_plant.models import load_model

#: Estimates and refusals kept in :attr:`EavesdropperNode.published` / ``refused`` (the newest;
#: an estimate with its Â, B̂ and residuals is about 1 KiB, and Theorem 6 gives one per step).
PUBLISHED_KEPT = 1000


def observer_qos(topic: str) -> QoSProfile:
    """The session profile of ``topic`` (:func:`topics.qos_for`) with KEEP_ALL history.

    The structure topics are keep-last-1: a subscriber with that depth keeps only the newest of
    two structures that arrive before its callback runs, so with a key per instance
    (``*_rekeyed``) keys were lost (29 of 30 handshakes attacked live, 30 offline). KEEP_ALL keeps
    every sample until the executor takes it; the history is local to the reader, so it matches
    the publishers' profiles (and a late joiner still gets the latched structure).
    """
    qos = topics.qos_for(topic)
    qos.history = HistoryPolicy.KEEP_ALL
    return qos


class EavesdropperNode(Node):
    """Honest-but-curious cloud's curiosity, as a node."""

    def __init__(self, name: str = "eavesdropper", **kwargs) -> None:
        super().__init__(name, **kwargs)
        self.params = ParameterSet(self, {
            "ground_truth_model_file": ("", "model file to evaluate estimates against ('' = none)", None),
            "state_dimension": (0, "n if the cloud knows it (0 = choose from singular-value gaps)", non_negative),
            "log_every": (50, "log a compact line every this many estimates of an attack", non_negative, DYNAMIC),
            "attack_queue": (DEFAULT_CAPACITY, "messages the attack thread may lag behind before stream messages "
                                               "are skipped (counted); 0 = attack in the callbacks", non_negative),
        })
        capacity = int(self.params["attack_queue"])
        self.worker = AttackWorker(capacity, self._worker_error) if capacity > 0 else None
        n = self.params["state_dimension"] or None
        self.core = EavesdropperCore(n=n)
        self.truth = None
        if self.params["ground_truth_model_file"]:
            self.truth = load_model(self.params["ground_truth_model_file"])
        self._msg = AttackEstimate
        self._pub = self.create_publisher(AttackEstimate, topics.ATTACK_ESTIMATE, topics.stream_qos())
        handlers = (
            (QPStructure, topics.QP_STRUCTURE, lambda m: self._emit(self.core.on_structure(structure_from_msg(m)))),
            (SeparateHandshake, topics.SEPARATE_HANDSHAKE, self._on_handshake),
            (QPInstance, topics.QP_INSTANCE, lambda m: self._emit(self.core.on_instance(instance_from_msg(m)))),
            (QPSolution, topics.QP_SOLUTION, lambda m: self._emit(self.core.on_solution(answer_from_msg(m)))),
        )
        # the last PUBLISHED_KEPT estimates published (status STATUS_ESTIMATE) and refusals
        # (STATUS_REFUSED / STATUS_COLLECTING): ring buffers, a long run keeps its memory bounded
        self.published: deque[Estimate] = deque(maxlen=PUBLISHED_KEPT)
        self.refused: deque[Refusal] = deque(maxlen=PUBLISHED_KEPT)
        self._counts: dict[str, int] = {}
        self._logged_refusals: set[tuple[str, str, bool]] = set()
        for msg_type, topic, handler in handlers:
            self.create_subscription(msg_type, topic, self._callback(topic, handler), observer_qos(topic))
        self.get_logger().info("eavesdropper node up")

    def _callback(self, topic: str, handler: Callable[[Any], None]) -> Callable[[Any], None]:
        """The subscription callback of ``topic``: queue ``handler(msg)`` on the attack thread
        (inline, :func:`guarded`, with ``attack_queue = 0``). Structures and handshakes are never skipped."""
        if self.worker is None:
            return guarded(self, topic, handler)
        worker = self.worker
        keep = topic in (topics.QP_STRUCTURE, topics.SEPARATE_HANDSHAKE)

        def enqueue(msg: Any) -> None:
            if not worker.submit(topic, handler, msg, keep=keep):
                self.get_logger().warning(f"attack thread behind: {topic} message skipped "
                                          f"({sum(worker.skipped.values())} so far)", throttle_duration_sec=5.0)

        return guarded(self, topic, enqueue)

    def _worker_error(self, topic: str, exc: BaseException) -> None:
        """An attack update raised on the worker thread: counted like :func:`guarded` does, and logged."""
        counts: Counter[tuple[str, str]] = self.__dict__.setdefault("callback_errors", Counter())  # as guarded() does
        counts[(topic, type(exc).__name__)] += 1
        self.get_logger().error(f"{topic}: message dropped ({type(exc).__name__}: {exc})", throttle_duration_sec=2.0)

    @property
    def busy(self) -> bool:
        """Are attack updates waiting or running? (``mpc-privacy session`` settles only when not.)"""
        return self.worker is not None and self.worker.busy

    def drain(self, timeout: float) -> bool:
        """Wait until the attack thread has run every queued update; ``True`` if it has in ``timeout`` s."""
        return self.worker is None or self.worker.drain(timeout)

    @property
    def skipped(self) -> dict[str, int]:
        """Stream messages skipped because the attack thread was behind, per topic (``{}``: none)."""
        return dict(self.worker.skipped) if self.worker is not None else {}

    def close(self) -> None:
        """Stop the attack thread (what still waits is dropped and counted); idempotent."""
        if self.worker is not None:
            self.worker.close()

    def destroy_node(self) -> None:
        """Stop the attack thread, then destroy the node (its publisher is not used afterwards)."""
        self.close()
        super().destroy_node()

    def _on_handshake(self, msg) -> None:
        try:
            handshake = handshake_from_msg(msg)
        except MessageError as exc:
            self.get_logger().warning(f"unusable handshake: {exc}", throttle_duration_sec=2.0)
            return
        self._emit(self.core.on_handshake(handshake))

    def _emit(self, estimates: list[Estimate]) -> None:
        """Publish the estimates of one update, then the refusals the core recorded during it."""
        for est in estimates:
            self.published.append(est)
            msg = self._msg(status=self._msg.STATUS_ESTIMATE, reason="", key_id=est.key_id,
                            verified=est.verified, verification_residual=est.verification_residual,
                            attack=est.attack, mechanism=est.mechanism, instances_used=est.instances_used,
                            last_instance=max(est.last_instance, 0), a_hat=matrix_to_msg(est.A_hat),
                            b_hat=matrix_to_msg(est.B_hat), residual_names=list(est.residuals),
                            has_ground_truth=self.truth is not None,
                            eig_rel_error=float("nan"), eps_a=float("nan"), eps_b=float("nan"))
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.eig_real = np.real(est.eigenvalues).astype(np.float64)
            msg.eig_imag = np.imag(est.eigenvalues).astype(np.float64)
            msg.residuals = np.asarray(list(est.residuals.values()), dtype=np.float64)
            text = ""
            if self.truth is not None:
                ev = evaluate(est, self.truth.A, self.truth.B)
                msg.eig_rel_error = (float("inf") if ev.get("eig_unmatched") else float("nan")) \
                    if ev["eig_rel_error"] is None else ev["eig_rel_error"]  # inf: a missing or extra eigenvalue
                msg.eps_a = ev["eps_A"] if ev["eps_A"] is not None else float("nan")
                msg.eps_b = ev["eps_B"] if ev["eps_B"] is not None else float("nan")
                text = f", eig error {msg.eig_rel_error:.2e}"
            self._pub.publish(msg)
            count = self._counts[est.attack] = self._counts.get(est.attack, 0) + 1
            every = self.params["log_every"]
            if count == 1 or (every and count % every == 0):
                eig = format_eigenvalues(est.eigenvalues, 4, sort=True)
                self.get_logger().info(f"{est.attack} after {est.instances_used} instances: "
                                       f"eig(Â) = [{eig}]{text}")
        self._emit_refusals(self.core.take_refusals())

    def _emit_refusals(self, refusals: list[Refusal]) -> None:
        """Publish each refusal (status, reason, no estimate); log each distinct one once."""
        for ref in refusals:
            self.refused.append(ref)
            status = self._msg.STATUS_COLLECTING if ref.collecting else self._msg.STATUS_REFUSED
            msg = self._msg(status=status, reason=ref.reason, key_id=ref.key_id, verified=False,
                            verification_residual=float("nan"), attack=ref.attack, mechanism=ref.mechanism,
                            instances_used=ref.instances_used, last_instance=max(ref.last_instance, 0),
                            has_ground_truth=self.truth is not None,
                            eig_rel_error=float("nan"), eps_a=float("nan"), eps_b=float("nan"))
            msg.header.stamp = self.get_clock().now().to_msg()
            self._pub.publish(msg)
            if (ref.attack, ref.condition, ref.collecting) not in self._logged_refusals:
                self._logged_refusals.add((ref.attack, ref.condition, ref.collecting))
                text = f"({ref.mechanism}, after {ref.instances_used} instances): {ref.reason}"
                # two call sites: rclpy refuses different severities from one (caller-keyed throttling)
                if ref.collecting:
                    self.get_logger().info(f"{ref.attack} collecting {text}")
                else:
                    self.get_logger().warning(f"{ref.attack} refused {text}")

    def summary(self, model) -> dict:
        """The ``attack`` entry of summary.json, evaluated against ``model`` (outside the cloud's view).

        ``skipped`` counts, per topic, the stream messages the attack thread was too far behind
        to take (``{}`` in a run where it kept up; see :class:`~mpc_privacy_attack.attack_worker.AttackWorker`).
        """
        best = None
        for name in ("theorem2", "exact_spectrum", "theorem1", "corollary1", "corollary2", "polynomial_remark",
                     "theorem3", "theorem6"):
            if name in self.core.latest:
                best = self.core.latest[name]
                break
        eig_true = [[float(z.real), float(z.imag)] for z in np.linalg.eigvals(model.A)]
        if best is None:
            return {"name": None, "instances_used": 0, "eig_true": eig_true, "eig_est": None,
                    "eig_rel_error": None, "eps_A": None, "eps_B": None, "refusals": dict(self.core.refusals),
                    "skipped": self.skipped}
        ev = evaluate(best, model.A, model.B)
        out = {"name": best.attack, "instances_used": best.instances_used, "eig_true": eig_true,
               "eig_est": [[float(z.real), float(z.imag)] for z in best.eigenvalues],
               "eig_rel_error": ev["eig_rel_error"], "eig_unmatched": ev.get("eig_unmatched", 0),
               "eps_A": ev["eps_A"], "eps_B": ev["eps_B"],
               "sign_ambiguous": best.sign_ambiguous, "skipped": self.skipped}
        out["all"] = {name: {"instances_used": e.instances_used, **evaluate(e, model.A, model.B)}
                      for name, e in self.core.latest.items()}
        return out


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_attack eavesdropper``."""
    return run_node(EavesdropperNode, args)


if __name__ == "__main__":
    sys.exit(main())
