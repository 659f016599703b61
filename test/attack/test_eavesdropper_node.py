"""The eavesdropper node over ROS 2 (issue 12): after a gap in the instance stream it publishes
again, refusals go out on /attack/estimate with a status and a reason and are logged once, and
every message names the key (key_id) its data belong to."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from test_eavesdropper_core import N, _key_stream

from mpc_privacy_plant.models import load_model

pytestmark = pytest.mark.ros


class _LogRecorder:
    """Stands in for a node's logger: records (severity, text) and forwards to the real one (one
    call site per severity, as rclpy requires)."""

    def __init__(self, logger: Any) -> None:
        self._logger = logger
        self.lines: list[tuple[str, str]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._logger, name)

    def info(self, text: str, **kwargs: Any) -> Any:
        self.lines.append(("info", text))
        return self._logger.info(text, **kwargs)

    def warning(self, text: str, **kwargs: Any) -> Any:
        self.lines.append(("warning", text))
        return self._logger.warning(text, **kwargs)

    def error(self, text: str, **kwargs: Any) -> Any:
        self.lines.append(("error", text))
        return self._logger.error(text, **kwargs)


def test_eavesdropper_node_publishes_after_a_gap_and_publishes_refusals(ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from ros_helpers import spin_until

    from mpc_privacy_attack.eavesdropper_node import EavesdropperNode
    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_cloud.ros.msg_convert import matrix_to_msg
    from mpc_privacy_msgs.msg import AttackEstimate, QPInstance, QPSolution, QPStructure

    key_id = 0xA5A5_0000_1111_2222
    s = _key_stream(load_model(), 40, seed=7, key_id=key_id)
    spy = EavesdropperNode(context=ros_context)
    recorder = _LogRecorder(spy.get_logger())
    spy._logger = recorder  # rclpy's Node.get_logger() returns this attribute
    src = Node("cloud_traffic", context=ros_context)
    received: list[AttackEstimate] = []
    src.create_subscription(AttackEstimate, topics.ATTACK_ESTIMATE, received.append, topics.stream_qos())
    pub_s = src.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.structure_qos())
    pub_i = src.create_publisher(QPInstance, topics.QP_INSTANCE, topics.stream_qos())
    pub_z = src.create_publisher(QPSolution, topics.QP_SOLUTION, topics.stream_qos())
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (spy, src):
        executor.add_node(node)

    def send(i: int, index: int) -> None:
        inst, sol = s.instances[i], s.solutions[i]
        pub_i.publish(QPInstance(instance=index, key_epoch=0, key_id=key_id, f=inst.f.tolist(),
                                 e=inst.e.tolist(), x0=[]))
        pub_z.publish(QPSolution(instance=index, key_epoch=0, key_id=key_id, zeta=sol.zeta.tolist(),
                                 status=QPSolution.STATUS_SOLVED))
        count = len(received)
        spin_until(executor, lambda: len(received) > count, timeout=0.5)

    try:
        assert spin_until(executor, lambda: all(p.get_subscription_count() >= 1 for p in (pub_s, pub_i, pub_z))
                          and src.count_publishers(topics.ATTACK_ESTIMATE) >= 1, timeout=10.0)
        st = s.structure
        pub_s.publish(QPStructure(key_epoch=0, key_id=key_id, mechanism=st.mechanism, horizon=N,
                                  n_vars=st.n_variables, n_constraints=st.n_constraints,
                                  h=matrix_to_msg(st.H), g=matrix_to_msg(st.G), f=matrix_to_msg(None),
                                  o=matrix_to_msg(None), w=[]))
        assert spin_until(executor, lambda: spy.core._epochs, timeout=5.0)
        for i in range(30):
            send(i, i)
        before = [m for m in received if m.attack == "theorem6" and m.status == AttackEstimate.STATUS_ESTIMATE]
        assert before
        # the proxy stops serving for 50 steps, then serves again (indices continue) a plant that
        # rests at an equilibrium: the same instance and answer again (before the fix: "rank < 0"
        # refusals, unpublished, and no estimate ever again)
        for k in range(80, 90):
            send(29, k)
        assert spin_until(executor, lambda: any(m.attack == "theorem6" and m.last_instance == 89
                                                and m.status == AttackEstimate.STATUS_ESTIMATE for m in received))
    finally:
        executor.shutdown()
        for node in (spy, src):
            node.destroy_node()

    estimates = [m for m in received if m.status == AttackEstimate.STATUS_ESTIMATE]
    after = [m for m in estimates if m.attack == "theorem6" and m.last_instance >= 80]
    assert after, "no estimate after the gap"
    assert all(m.key_id == key_id for m in received)
    assert all(not m.verified and np.isnan(m.verification_residual) for m in estimates)
    # refusals are on the topic, with their status and reason, and carry no estimate
    notices = [m for m in received if m.status != AttackEstimate.STATUS_ESTIMATE]
    collecting = [m for m in notices if m.status == AttackEstimate.STATUS_COLLECTING]
    refused = [m for m in notices if m.status == AttackEstimate.STATUS_REFUSED]
    assert collecting and all(m.attack == "theorem6" and "I >= n+3" in m.reason for m in collecting)
    # N = 5 < 2n + 1 = 9: the exact-spectrum attack refuses, and says why
    assert refused and all(m.attack == "exact_spectrum" and "N >= 2n+1" in m.reason for m in refused)
    assert all(len(m.eig_real) == 0 and m.a_hat.rows == 0 for m in notices)
    assert not [m for m in received if "< 0" in m.reason]
    # ... and each distinct refusal is logged once, not once per message
    logged = [text for _, text in recorder.lines if "refused" in text or "collecting" in text]
    assert len([t for t in logged if t.startswith("theorem6 collecting")]) == 1, logged
    assert len([t for t in logged if t.startswith("exact_spectrum refused")]) == 1, logged
    assert len(collecting) > 1  # (several messages, one log line)
    assert sum(spy.callback_errors.values()) == 0


def test_eavesdropper_node_attacks_every_key_of_a_burst(ros_context):
    """Twelve keys published back to back before the node's callbacks run (a key per instance):
    every one is attacked. With the structure topic's keep-last-1 history on the reader side,
    only the newest survived the burst (a rekeyed session lost keys live that analyze found)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from ros_helpers import spin_until

    from mpc_privacy_attack.eavesdropper_node import EavesdropperNode
    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_cloud.ros.msg_convert import matrix_to_msg
    from mpc_privacy_msgs.msg import QPStructure
    from mpc_privacy_plant.mechanisms import make_mechanism

    model = load_model()
    st = make_mechanism("dense_full", model, 6, seed=2).structure()
    spy = EavesdropperNode(context=ros_context)
    src = Node("structure_burst", context=ros_context)
    pub = src.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.structure_qos())
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (spy, src):
        executor.add_node(node)
    keys = list(range(1001, 1013))
    try:
        assert spin_until(executor, lambda: pub.get_subscription_count() >= 1, timeout=10.0)
        for key_id in keys:  # no spinning in between: the samples queue at the reader
            pub.publish(QPStructure(key_epoch=0, key_id=key_id, mechanism="dense_full", horizon=6,
                                    n_vars=st.H.shape[0], n_constraints=st.G.shape[0], h=matrix_to_msg(st.H),
                                    g=matrix_to_msg(st.G), f=matrix_to_msg(st.F), o=matrix_to_msg(st.O),
                                    w=st.W.tolist()))
        assert spin_until(executor, lambda: len(spy.published) >= len(keys), timeout=10.0), \
            [e.key_id for e in spy.published]
    finally:
        executor.shutdown()
        for node in (spy, src):
            node.destroy_node()
    assert [e.key_id for e in spy.published] == keys
    assert all(e.attack == "theorem2" for e in spy.published)
