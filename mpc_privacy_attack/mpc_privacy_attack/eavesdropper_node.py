"""The ``eavesdropper`` node: sees exactly what the cloud receives and sends, and learns from it.

Subscribes ``/cloud/qp_structure`` (transient_local, so joining late loses nothing of the current
epoch), ``/cloud/qp_instance`` and ``/cloud/qp_solution``; runs the strongest attack the observed
mechanism admits, incrementally (:class:`~mpc_privacy_attack.eavesdropper_core.EavesdropperCore`), and
publishes ``/attack/estimate`` per update. Errors against ground truth are filled only when a
ground-truth model file is given (parameter ``ground_truth_model_file``).

An update that gives no estimate is published too, with ``status`` STATUS_COLLECTING (not enough
data of this key yet) or STATUS_REFUSED (a precondition failed) and the ``reason``; each distinct
refusal (attack, failed condition) is logged once. ``key_id`` names the key the data belong to.
"""

from __future__ import annotations

import sys

import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile

from mpc_privacy_attack.cloud_view import handshake_view, instance_view, solution_view, structure_view
from mpc_privacy_attack.eavesdropper_core import EavesdropperCore, Estimate, Refusal, evaluate
from mpc_privacy_attack.eigen_format import format_eigenvalues
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.main import guarded, run_node
from mpc_privacy_cloud.ros.msg_convert import MessageError, matrix_to_msg
from mpc_privacy_cloud.ros.params import DYNAMIC, ParameterSet, non_negative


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
        })
        n = self.params["state_dimension"] or None
        self.core = EavesdropperCore(n=n)
        self.truth = None
        if self.params["ground_truth_model_file"]:
            from mpc_privacy_plant.models import load_model

            self.truth = load_model(self.params["ground_truth_model_file"])
        from mpc_privacy_msgs.msg import AttackEstimate, QPInstance, QPSolution, QPStructure, SeparateHandshake

        self._msg = AttackEstimate
        self._pub = self.create_publisher(AttackEstimate, topics.ATTACK_ESTIMATE, topics.stream_qos())
        handlers = (
            (QPStructure, topics.QP_STRUCTURE, lambda m: self._emit(self.core.on_structure(structure_view(m)))),
            (SeparateHandshake, topics.SEPARATE_HANDSHAKE, self._on_handshake),
            (QPInstance, topics.QP_INSTANCE, lambda m: self._emit(self.core.on_instance(instance_view(m)))),
            (QPSolution, topics.QP_SOLUTION, lambda m: self._emit(self.core.on_solution(solution_view(m)))),
        )
        self.published: list[Estimate] = []  # the estimates published (status STATUS_ESTIMATE)
        self.refused: list[Refusal] = []  # the refusals published (STATUS_REFUSED / STATUS_COLLECTING)
        self._counts: dict[str, int] = {}
        self._logged_refusals: set[tuple[str, str, bool]] = set()
        for msg_type, topic, handler in handlers:
            self.create_subscription(msg_type, topic, guarded(self, topic, handler), observer_qos(topic))
        self.get_logger().info("eavesdropper node up")

    def _on_handshake(self, msg) -> None:
        try:
            view = handshake_view(msg)
        except MessageError as exc:
            self.get_logger().warning(f"unusable handshake: {exc}", throttle_duration_sec=2.0)
            return
        self._emit(self.core.on_handshake(view))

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
                msg.eig_rel_error = ev["eig_rel_error"] if ev["eig_rel_error"] is not None else float("nan")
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
        """The ``attack`` entry of summary.json, evaluated against ``model`` (outside the cloud's view)."""
        best = None
        for name in ("theorem2", "exact_spectrum", "theorem1", "corollary1", "corollary2", "polynomial_remark",
                     "theorem3", "theorem6"):
            if name in self.core.latest:
                best = self.core.latest[name]
                break
        eig_true = [[float(z.real), float(z.imag)] for z in np.linalg.eigvals(model.A)]
        if best is None:
            return {"name": None, "instances_used": 0, "eig_true": eig_true, "eig_est": None,
                    "eig_rel_error": None, "eps_A": None, "eps_B": None, "refusals": dict(self.core.refusals)}
        ev = evaluate(best, model.A, model.B)
        out = {"name": best.attack, "instances_used": best.instances_used, "eig_true": eig_true,
               "eig_est": [[float(z.real), float(z.imag)] for z in best.eigenvalues],
               "eig_rel_error": ev["eig_rel_error"], "eps_A": ev["eps_A"], "eps_B": ev["eps_B"],
               "sign_ambiguous": best.sign_ambiguous}
        out["all"] = {name: {"instances_used": e.instances_used, **evaluate(e, model.A, model.B)}
                      for name, e in self.core.latest.items()}
        return out


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_attack eavesdropper``."""
    return run_node(EavesdropperNode, args)


if __name__ == "__main__":
    sys.exit(main())
