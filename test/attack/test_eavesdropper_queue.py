"""The eavesdropper never slows the loop (issue 17): its callbacks only queue, its attacks run on
their own thread from a bounded queue, and what it skipped is counted and reported."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from mpc_privacy_attack.attack_worker import AttackWorker

# -- the worker alone (no ROS) ---------------------------------------------------------------


def _gate() -> tuple[threading.Event, list[Any], Any]:
    """A handler that records its message and blocks until the returned event is set."""
    release = threading.Event()
    seen: list[Any] = []

    def handler(msg: Any) -> None:
        release.wait(10.0)
        seen.append(msg)

    return release, seen, handler


def test_worker_runs_in_order_and_skips_stream_items_beyond_its_capacity():
    release, seen, handler = _gate()
    worker = AttackWorker(3)
    try:
        assert worker.submit("/s", handler, 0)
        deadline = time.monotonic() + 5.0
        while worker.pending and time.monotonic() < deadline:  # item 0 taken by the thread
            time.sleep(0.005)
        accepted = [worker.submit("/s", handler, i) for i in range(1, 8)]
        # the thread holds item 0; three wait; the four others find the queue full
        assert accepted == [True, True, True, False, False, False, False]
        assert worker.skipped == {"/s": 4}
        assert worker.pending == 3 and worker.busy
        release.set()
        assert worker.drain(5.0)
        assert seen == [0, 1, 2, 3]
        assert worker.processed == 4 and not worker.busy
        assert worker.high_water == 3
    finally:
        release.set()
        worker.close()


def test_a_key_item_is_never_skipped_it_replaces_the_newest_stream_item():
    release, seen, handler = _gate()
    worker = AttackWorker(2)
    try:
        worker.submit("/s", handler, "busy")
        deadline = time.monotonic() + 5.0
        while worker.pending and time.monotonic() < deadline:
            time.sleep(0.005)
        assert worker.submit("/s", handler, "a") and worker.submit("/s", handler, "b")
        assert worker.submit("/key", handler, "K", keep=True)  # full: "b" gives way
        assert worker.submit("/key", handler, "K2", keep=True)  # full again: "a" gives way
        assert worker.skipped == {"/s": 2}
        # only key items left: a third one still enters (beyond the capacity), nothing to evict
        assert worker.submit("/key", handler, "K3", keep=True)
        assert worker.pending == 3
        release.set()
        assert worker.drain(5.0)
        assert seen == ["busy", "K", "K2", "K3"]
    finally:
        release.set()
        worker.close()


def test_worker_counts_a_failing_handler_and_keeps_running():
    errors: list[tuple[str, str]] = []
    worker = AttackWorker(10, on_error=lambda topic, exc: errors.append((topic, str(exc))))
    done: list[int] = []

    def bad(msg: int) -> None:
        raise ValueError(f"bad {msg}")

    try:
        worker.submit("/x", bad, 1)
        worker.submit("/x", done.append, 2)
        assert worker.drain(5.0)
        assert done == [2]
        assert worker.errors == {("/x", "ValueError"): 1}
        assert errors == [("/x", "bad 1")]
    finally:
        worker.close()


def test_close_drops_what_waits_counts_it_and_refuses_more():
    release, seen, handler = _gate()
    worker = AttackWorker(10)
    worker.submit("/s", handler, 0)
    deadline = time.monotonic() + 5.0
    while worker.pending and time.monotonic() < deadline:
        time.sleep(0.005)
    worker.submit("/s", handler, 1)
    worker.submit("/s", handler, 2)
    threading.Timer(0.2, release.set).start()
    worker.close(timeout=5.0)
    assert seen == [0]  # the running item finished, the waiting ones were dropped
    assert worker.skipped == {"/s": 2}
    assert not worker.submit("/s", handler, 3)
    assert not worker._thread.is_alive()


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="at least 1"):
        AttackWorker(0)


# -- the node -----------------------------------------------------------------------------------


@pytest.mark.ros
def test_slow_attacks_never_hold_the_executor_and_skips_are_reported(ros_context):
    """Each instance costs the attack 0.2 s: the executor still takes every message at once (the
    callbacks only queue), the queue of 5 overflows, the skipped messages are counted per topic in
    the summary, the others are attacked in arrival order, and a structure that arrives while the
    queue is full is still attacked (structures are never skipped)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from ros_helpers import spin_until

    from mpc_privacy_attack.eavesdropper_node import EavesdropperNode
    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_cloud.ros.msg_convert import matrix_to_msg
    from mpc_privacy_msgs.msg import QPInstance, QPStructure
    from mpc_privacy_plant.mechanisms import make_mechanism
    from mpc_privacy_plant.models import load_model

    model = load_model()
    spy = EavesdropperNode(context=ros_context, parameter_overrides=[Parameter("attack_queue", value=5)])
    attacked: list[int] = []

    def slow(instance: Any) -> list[Any]:
        time.sleep(0.2)
        # the index of the instance (a view dict, or the protocol's QPInstance)
        attacked.append(int(instance["instance"]) if isinstance(instance, dict) else int(instance.index))
        return []

    spy.core.on_instance = slow  # type: ignore[method-assign]
    src = Node("cloud_traffic", context=ros_context)
    pub_i = src.create_publisher(QPInstance, topics.QP_INSTANCE, topics.stream_qos())
    pub_s = src.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.structure_qos())
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (spy, src):
        executor.add_node(node)
    n_msgs = 40
    try:
        assert spin_until(executor, lambda: pub_i.get_subscription_count() >= 1
                          and pub_s.get_subscription_count() >= 1, timeout=10.0)
        base = spy.callbacks_run
        for i in range(n_msgs):
            pub_i.publish(QPInstance(instance=i, key_epoch=0, key_id=7, f=[0.0, 1.0], e=[1.0], x0=[]))
            assert spin_until(executor, lambda i=i: spy.callbacks_run >= base + i + 1, timeout=5.0)
        # every message reached its callback while the attacks were still far behind
        assert spy.worker is not None
        assert spy.worker.processed < n_msgs
        st = make_mechanism("dense_full", model, 6, seed=2).structure()
        pub_s.publish(QPStructure(key_epoch=0, key_id=4242, mechanism="dense_full", horizon=6,
                                  n_vars=st.H.shape[0], n_constraints=st.G.shape[0], h=matrix_to_msg(st.H),
                                  g=matrix_to_msg(st.G), f=matrix_to_msg(st.F), o=matrix_to_msg(st.O),
                                  w=st.W.tolist()))
        assert spin_until(executor, lambda: spy.callbacks_run >= base + n_msgs + 1, timeout=5.0)
        assert spin_until(executor, lambda: not spy.busy, timeout=30.0)
    finally:
        executor.shutdown()
        summary = spy.summary(model)
        for node in (spy, src):
            node.destroy_node()
    skipped = summary["skipped"].get(topics.QP_INSTANCE, 0)
    assert skipped >= 1
    assert len(attacked) + skipped == n_msgs
    assert attacked == sorted(attacked)  # arrival order kept
    assert [e.key_id for e in spy.published] == [4242]  # the structure was attacked (Theorem 2)
    assert topics.QP_STRUCTURE not in summary["skipped"]
    assert sum(spy.callback_errors.values()) == 0


@pytest.mark.ros
def test_queued_and_inline_attacks_publish_the_same_estimates(ros_context):
    """The same burst of keys (a dense_full structure each: Theorem 2) through a queued and an
    inline (``attack_queue = 0``) eavesdropper: the same estimates, in the same order."""
    import numpy as np
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from ros_helpers import spin_until

    from mpc_privacy_attack.eavesdropper_node import EavesdropperNode
    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_cloud.ros.msg_convert import matrix_to_msg
    from mpc_privacy_msgs.msg import QPStructure
    from mpc_privacy_plant.mechanisms import make_mechanism
    from mpc_privacy_plant.models import load_model

    model = load_model()
    queued = EavesdropperNode("queued_spy", context=ros_context)
    inline = EavesdropperNode("inline_spy", context=ros_context,
                              parameter_overrides=[Parameter("attack_queue", value=0)])
    assert queued.worker is not None and inline.worker is None
    src = Node("structure_burst", context=ros_context)
    pub = src.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.structure_qos())
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (queued, inline, src):
        executor.add_node(node)
    keys = list(range(501, 507))
    try:
        assert spin_until(executor, lambda: pub.get_subscription_count() >= 2, timeout=10.0)
        for j, key_id in enumerate(keys):
            st = make_mechanism("dense_full", model, 6, seed=10 + j).structure()
            pub.publish(QPStructure(key_epoch=0, key_id=key_id, mechanism="dense_full", horizon=6,
                                    n_vars=st.H.shape[0], n_constraints=st.G.shape[0], h=matrix_to_msg(st.H),
                                    g=matrix_to_msg(st.G), f=matrix_to_msg(st.F), o=matrix_to_msg(st.O),
                                    w=st.W.tolist()))
        assert spin_until(executor, lambda: len(queued.published) >= len(keys) and len(inline.published) >= len(keys)
                          and not queued.busy, timeout=20.0)
    finally:
        executor.shutdown()
        for node in (queued, inline, src):
            node.destroy_node()
    assert [e.key_id for e in queued.published] == [e.key_id for e in inline.published] == keys
    for a, b in zip(queued.published, inline.published, strict=True):
        assert a.attack == b.attack == "theorem2"
        # the same computation on the same data: equal to the last bit
        assert np.array_equal(a.A_hat, b.A_hat) and np.array_equal(a.B_hat, b.B_hat)
    assert queued.skipped == {} and inline.skipped == {}
