"""The ``cloud`` node: solves whatever QP it receives (Clarabel) and answers with a status.

Subscribes ``/cloud/qp_structure`` (transient_local: a restarted cloud gets the current epoch at
once), ``/cloud/separate_handshake`` and ``/cloud/qp_instance``; publishes ``/cloud/qp_solution``.
All the work is in :class:`mpc_privacy_cloud.service.CloudService`; this node converts messages,
and no message, however malformed, stops it.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile

from mpc_privacy_cloud.protocol import AnswerStatus, CloudAnswer
from mpc_privacy_cloud.qp import DEFAULT_EPS, QP_BACKENDS
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.main import guarded, run_node
from mpc_privacy_cloud.ros.msg_convert import (
    MessageError,
    answer_to_msg,
    handshake_from_msg,
    instance_from_msg,
    structure_from_msg,
)
from mpc_privacy_cloud.ros.params import DYNAMIC, ParameterSet, fraction, non_negative, one_of, positive
from mpc_privacy_cloud.service import KEEP_KEYS, CloudService, StructureError
from mpc_privacy_msgs.msg import QPInstance, QPSolution, QPStructure, SeparateHandshake

__all__ = ["CloudNode", "answer_to_msg", "main"]  # answer_to_msg lives in msg_convert (kept importable here)


def reader_qos(topic: str):
    """The cloud's subscription QoS of a session topic: :func:`topics.qos_for`, except that the
    latched structure topics keep :data:`KEEP_KEYS` samples in the reader's history.

    Each proxy's writer keeps its own last structure (depth 1), but the reader's KEEP_LAST history
    spans all writers of the topic: with depth 1, the structures of two proxies arriving together
    (a cloud that joins late receives both at once) would leave only one of them.
    """
    qos = topics.qos_for(topic)
    if topic not in topics.LATCHED_TOPICS:
        return qos
    return QoSProfile(history=qos.history, depth=max(qos.depth, KEEP_KEYS), reliability=qos.reliability,
                      durability=qos.durability)


class CloudNode(Node):
    """Honest-but-curious cloud (Definition 1): follows the protocol, sees no key."""

    def __init__(self, name: str = "cloud", **kwargs) -> None:
        super().__init__(name, **kwargs)
        self.params = ParameterSet(self, {
            "solver": ("clarabel", "QP back-end: clarabel (interior point) | daqp (dual active set, needs H ≻ 0)",
                       one_of(*QP_BACKENDS)),
            "eps": (DEFAULT_EPS, "Clarabel gap/feasibility tolerance (DAQP: primal feasibility tolerance)", positive),
            "max_iter": (200, "iteration limit (Clarabel: interior-point iterations; DAQP: working-set changes)",
                         positive),
            "time_budget": (0.0, "seconds per solve (0 = no limit)", non_negative),
            "direct_solve_method": ("qdldl", "Clarabel's LDL back-end", one_of("qdldl", "faer")),
            "refine": (True, "refine every answer on the transformed QP (active set, certified) and return "
                             "its duals (false: the back-end's answer and duals as they are)", None),
            "drop_fraction": (0.0, "fault injection for tests: ignore this fraction of instances (0 = none)",
                              fraction, DYNAMIC),
            "drop_seed": (0, "seed of the fault injection's draws", non_negative),
            "structure_wait": (0.5, "seconds an instance may wait for the structure of its epoch", positive,
                               DYNAMIC),
        })
        self._drop_rng = np.random.default_rng(self.params["drop_seed"])
        self.dropped: list[int] = []
        budget = self.params["time_budget"]
        self.service = CloudService(eps=self.params["eps"], max_iter=self.params["max_iter"],
                                    time_limit=budget if budget > 0 else None,
                                    direct_solve_method=self.params["direct_solve_method"],
                                    backend=self.params["solver"], refine=self.params["refine"])
        self._pub = self.create_publisher(QPSolution, topics.QP_SOLUTION, topics.stream_qos())
        for msg_type, topic, handler in ((QPStructure, topics.QP_STRUCTURE, self._on_structure),
                                         (SeparateHandshake, topics.SEPARATE_HANDSHAKE, self._on_handshake),
                                         (QPInstance, topics.QP_INSTANCE, self._on_instance)):
            self.create_subscription(msg_type, topic, guarded(self, topic, handler), reader_qos(topic))
        self.rejected = 0
        # Instances of a key whose structure has not arrived yet are held by the service
        # (CloudService.hold): answered as soon as it arrives, or after structure_wait.
        self.create_timer(0.05, self._expire_early)
        self.get_logger().info(f"cloud node up (solver {self.params['solver']}, eps={self.params['eps']:g}, "
                               f"refine {'on' if self.params['refine'] else 'off'})")

    def _warn(self, text: str) -> None:
        self.rejected += 1
        self.get_logger().warning(text, throttle_duration_sec=2.0)

    def _on_structure(self, msg) -> None:
        try:
            structure = structure_from_msg(msg)
            self.service.adopt(structure)
        except (MessageError, StructureError) as exc:
            self._warn(f"rejected QP structure of key {msg.key_id:016x}, epoch {msg.key_epoch}: {exc}")
            return
        self.get_logger().info(f"structure of key {structure.key_id:016x}, epoch {structure.epoch}: "
                               f"{structure.n_variables} "
                               f"variables, {self.service.n_constraints} constraints, solver "
                               f"{self.service.active_backend} ({len(self.service.held_keys)} keys held)")
        if self.service.fallback_reason:
            self.get_logger().warning(f"epoch {msg.key_epoch}: {self.params['solver']} refused the structure "
                                      f"({self.service.fallback_reason}); solving it with clarabel")
        self._release_early()

    def _on_handshake(self, msg) -> None:
        try:
            handshake = handshake_from_msg(msg)
            self.service.adopt(handshake)
        except (MessageError, StructureError) as exc:
            self._warn(f"rejected separate-form handshake of key {msg.key_id:016x}, epoch {msg.key_epoch}: {exc}")
            return
        self.get_logger().info(f"separate-form handshake of key {handshake.key_id:016x}, epoch {msg.key_epoch} "
                               f"({msg.mechanism}): {handshake.n} transformed states, {handshake.m} inputs, "
                               f"N = {handshake.horizon}")
        self._release_early()

    def _release_early(self) -> None:
        """Publish the answers of the held instances whose structure is now held, or that waited
        ``structure_wait`` (NO_STRUCTURE: the proxy publishes its structure again)."""
        for answer in self.service.release(time.monotonic(), self.params["structure_wait"]):
            self._publish(answer)

    def _expire_early(self) -> None:
        """Answer held instances whose structure did not come in time (NO_STRUCTURE, the proxy resends)."""
        expiry = self.service.next_expiry(self.params["structure_wait"])
        if expiry is not None and time.monotonic() > expiry:
            self._release_early()

    def _on_instance(self, msg) -> None:
        try:
            data = instance_from_msg(msg)
        except MessageError as exc:
            self._publish(CloudAnswer(int(msg.instance), int(msg.key_epoch), AnswerStatus.INVALID_INPUT,
                                      key_id=int(msg.key_id), message=str(exc), solver=self.service.active_backend))
            return
        if self.service.hold(data, now=time.monotonic()):
            return  # its structure has not arrived yet
        if self.params["drop_fraction"] > 0 and self._drop_rng.random() < self.params["drop_fraction"]:
            self.dropped.append(int(msg.instance))  # simulated loss on the plant–cloud link
            return
        # the structure of the instance's own key decides the form (dense f̃, or separate x̃ in x0)
        self._publish(self.service.answer(data))

    def _publish(self, answer: CloudAnswer) -> None:
        if not answer.ok:
            self._warn(f"instance {answer.instance}: {answer.status}: {answer.message}")
        self._pub.publish(answer_to_msg(answer))


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_cloud cloud``."""
    return run_node(CloudNode, args)


if __name__ == "__main__":
    sys.exit(main())
