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

from mpc_privacy_cloud import topics
from mpc_privacy_cloud.msg_convert import MessageError, handshake_from_msg, matrix_from_msg, vector_from_msg
from mpc_privacy_cloud.qp import QP_BACKENDS, QPStatus
from mpc_privacy_cloud.ros_main import guarded, run_node
from mpc_privacy_cloud.ros_params import DYNAMIC, ParameterSet, fraction, non_negative, one_of, positive
from mpc_privacy_cloud.service import NO_STRUCTURE, CloudAnswer, CloudService, StructureError
from mpc_privacy_msgs.msg import QPSolution as _Solution

#: QPStatus (and the service's "no structure") → the QPSolution.STATUS_* constant.
_STATUS_CODES = {
    QPStatus.SOLVED: _Solution.STATUS_SOLVED, QPStatus.ALMOST_SOLVED: _Solution.STATUS_ALMOST_SOLVED,
    QPStatus.PRIMAL_INFEASIBLE: _Solution.STATUS_PRIMAL_INFEASIBLE,
    QPStatus.DUAL_INFEASIBLE: _Solution.STATUS_DUAL_INFEASIBLE,
    QPStatus.MAX_ITERATIONS: _Solution.STATUS_MAX_ITERATIONS, QPStatus.MAX_TIME: _Solution.STATUS_MAX_TIME,
    QPStatus.NUMERICAL_ERROR: _Solution.STATUS_NUMERICAL_ERROR, QPStatus.INVALID_INPUT: _Solution.STATUS_INVALID_INPUT,
    NO_STRUCTURE: _Solution.STATUS_NO_STRUCTURE,
}


def answer_to_msg(answer: CloudAnswer):
    """``QPSolution`` message of a :class:`CloudAnswer`."""
    from mpc_privacy_msgs.msg import QPSolution

    msg = QPSolution(instance=int(answer.instance), key_epoch=int(answer.key_epoch),
                     status=_STATUS_CODES[answer.status], message=answer.message,
                     objective=float(answer.objective), iterations=int(answer.iterations),
                     solve_time=float(answer.solve_time), primal_residual=float(answer.primal_residual),
                     dual_residual=float(answer.dual_residual), solver=answer.solver)
    msg.zeta = answer.zeta
    msg.states = answer.states
    return msg


class CloudNode(Node):
    """Honest-but-curious cloud (Definition 1): follows the protocol, sees no key."""

    def __init__(self, name: str = "cloud", **kwargs) -> None:
        super().__init__(name, **kwargs)
        self.params = ParameterSet(self, {
            "solver": ("clarabel", "QP back-end: clarabel (interior point) | daqp (dual active set, needs H ≻ 0)",
                       one_of(*QP_BACKENDS)),
            "eps": (1e-9, "Clarabel gap/feasibility tolerance (DAQP: primal feasibility tolerance)", positive),
            "max_iter": (200, "iteration limit (Clarabel: interior-point iterations; DAQP: working-set changes)",
                         positive),
            "time_budget": (0.0, "seconds per solve (0 = no limit)", non_negative),
            "direct_solve_method": ("qdldl", "Clarabel's LDL back-end", one_of("qdldl", "faer")),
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
                                    backend=self.params["solver"])
        from mpc_privacy_msgs.msg import QPInstance, QPSolution, QPStructure, SeparateHandshake

        self._pub = self.create_publisher(QPSolution, topics.QP_SOLUTION, topics.stream_qos())
        for msg_type, topic, handler in ((QPStructure, topics.QP_STRUCTURE, self._on_structure),
                                         (SeparateHandshake, topics.SEPARATE_HANDSHAKE, self._on_handshake),
                                         (QPInstance, topics.QP_INSTANCE, self._on_instance)):
            self.create_subscription(msg_type, topic, guarded(self, topic, handler), topics.qos_for(topic))
        self.rejected = 0
        # Instances of an epoch whose structure has not arrived yet (the two topics are not ordered
        # with respect to each other): answered as soon as it arrives, or after structure_wait.
        self._early: list[tuple[float, object]] = []
        self.create_timer(0.05, self._expire_early)
        self.get_logger().info(f"cloud node up (solver {self.params['solver']}, eps={self.params['eps']:g})")

    def _warn(self, text: str) -> None:
        self.rejected += 1
        self.get_logger().warning(text, throttle_duration_sec=2.0)

    def _on_structure(self, msg) -> None:
        try:
            n = int(msg.n_vars)
            H = matrix_from_msg(msg.h, "h", shape=(n, n))
            G = matrix_from_msg(msg.g, "g", shape=(int(msg.n_constraints), n), allow_empty=True)
            F = matrix_from_msg(msg.f, "f", allow_empty=True)
            O = matrix_from_msg(msg.o, "o", allow_empty=True)
            W = vector_from_msg(msg.w, "w")
            self.service.set_structure(int(msg.key_epoch), H, G, F=F, W=W, O=O)
        except (MessageError, StructureError) as exc:
            self._warn(f"rejected QP structure of epoch {msg.key_epoch}: {exc}")
            return
        self.get_logger().info(f"structure of key epoch {msg.key_epoch}: {n} variables, "
                               f"{self.service.n_constraints} constraints, solver {self.service.active_backend}")
        if self.service.fallback_reason:
            self.get_logger().warning(f"epoch {msg.key_epoch}: {self.params['solver']} refused the structure "
                                      f"({self.service.fallback_reason}); solving it with clarabel")
        self._release_early()

    def _on_handshake(self, msg) -> None:
        try:
            handshake, horizon = handshake_from_msg(msg)
            self.service.set_handshake(handshake, horizon)
        except (MessageError, StructureError) as exc:
            self._warn(f"rejected separate-form handshake of epoch {msg.key_epoch}: {exc}")
            return
        self.get_logger().info(f"separate-form handshake of key epoch {msg.key_epoch} ({msg.mechanism}): "
                               f"{handshake.n} transformed states, {handshake.m} inputs, N = {horizon}")
        self._release_early()

    def _release_early(self) -> None:
        early, self._early = self._early, []
        for _, msg in early:
            self._on_instance(msg, wait=False)

    def _expire_early(self) -> None:
        """Answer held instances whose structure did not come in time (NO_STRUCTURE, the proxy resends)."""
        if self._early and time.monotonic() - self._early[0][0] > self.params["structure_wait"]:
            self._release_early()

    def _on_instance(self, msg, wait: bool = True) -> None:
        newer = self.service.key_epoch is None or int(msg.key_epoch) > self.service.key_epoch
        if wait and newer and len(self._early) < 100:
            self._early.append((time.monotonic(), msg))
            return
        if wait and self.params["drop_fraction"] > 0 and self._drop_rng.random() < self.params["drop_fraction"]:
            self.dropped.append(int(msg.instance))  # simulated loss on the plant–cloud link
            return
        try:
            f = vector_from_msg(msg.f, "f")
            e = vector_from_msg(msg.e, "e", allow_inf=True)
            x0 = vector_from_msg(msg.x0, "x0")
        except MessageError as exc:
            answer = CloudAnswer(int(msg.instance), int(msg.key_epoch), QPStatus.INVALID_INPUT,
                                 message=str(exc), solver=self.service.active_backend)
        else:
            if self.service.separate and not f.size:
                answer = self.service.solve_separate(int(msg.instance), int(msg.key_epoch), x0)
            else:
                answer = self.service.solve(int(msg.instance), int(msg.key_epoch), f, e, x0)
        if not answer.ok:
            self._warn(f"instance {answer.instance}: {answer.status}: {answer.message}")
        self._pub.publish(answer_to_msg(answer))


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_cloud cloud``."""
    return run_node(CloudNode, args)


if __name__ == "__main__":
    sys.exit(main())
