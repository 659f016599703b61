"""Per-step records stay bounded over a long run (issue 17): the plant's log and the proxy's
decisions are :class:`~mpc_privacy_plant.ring.BoundedList` s (lengths asserted, never timings)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_plant.ring import TRIM_FRACTION, BoundedList


def test_bounded_list_keeps_the_newest_entries_and_counts_the_dropped():
    bl: BoundedList[int] = BoundedList(8)
    cap = bl.capacity
    assert cap == 8 + int(np.ceil(TRIM_FRACTION * 8))
    lengths = []
    for i in range(1000):
        bl.append(i)
        lengths.append(len(bl))
    assert max(lengths) == cap  # never more than the capacity
    assert bl.total() == 1000
    assert list(bl) == list(range(bl.dropped, 1000))  # the newest, in order: entry i is step dropped + i
    assert bl[-1] == 999 and bl[:2] == [bl.dropped, bl.dropped + 1]  # still a list (slicing works)
    bl.extend(range(1000, 1100))
    assert len(bl) <= cap and bl[-1] == 1099 and bl.total() == 1100


def test_bounded_list_zero_is_unbounded_and_negative_is_refused():
    bl: BoundedList[int] = BoundedList(0)
    bl.extend(range(10_000))
    assert len(bl) == 10_000 and bl.dropped == 0 and bl.capacity is None
    with pytest.raises(ValueError, match="limit must be >= 0"):
        BoundedList(-1)


def test_history_limit_defaults():
    from mpc_privacy_plant.plant_node import DEFAULT_HISTORY, history_limit

    assert history_limit(-1, 500) == 0  # a finite run keeps all its steps (the summary needs them)
    assert history_limit(-1, 0) == DEFAULT_HISTORY  # a run without end stays bounded
    assert history_limit(7, 0) == 7 and history_limit(7, 500) == 7 and history_limit(0, 0) == 0


@pytest.mark.ros
def test_a_plant_with_history_keeps_only_its_newest_steps(ros_context):
    """A plant with ``history = 5`` run for 60 lockstep steps by a stub controller: its log holds
    at most the capacity of each record, the newest steps, and the counts of the whole run."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from ros_helpers import spin_until

    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_msgs.msg import ControlInput, PlantState
    from mpc_privacy_plant.plant_node import PlantNode

    plant = PlantNode(context=ros_context, autostart=True, parameter_overrides=[
        Parameter("wait_for_peers", value=False), Parameter("history", value=5), Parameter("steps", value=60)])
    ctrl = Node("stub_controller", context=ros_context)
    pub = ctrl.create_publisher(ControlInput, topics.PLANT_CONTROL, topics.stream_qos())
    m = plant.model.m

    def answer(msg: PlantState) -> None:
        pub.publish(ControlInput(step=msg.step, source=ControlInput.SOURCE_MPC, u=[0.01 * (msg.step % 7)] * m))

    ctrl.create_subscription(PlantState, topics.PLANT_STATE, answer, topics.stream_qos())
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (plant, ctrl):
        executor.add_node(node)
    lengths: list[int] = []
    try:
        assert spin_until(executor, lambda: (lengths.append(len(plant.log.u)) or plant.done), timeout=60.0)
    finally:
        executor.shutdown()
        for node in (plant, ctrl):
            node.destroy_node()
    log = plant.log
    assert plant.sim.k == 60
    assert log.capacity is not None and log.capacity < 60
    assert max(lengths) <= log.capacity and len(log.u) <= log.capacity
    assert log.u.total() == 60 and log.x.total() == 61  # x holds the state after the last step too
    # the records are trimmed together: entry i of each is the same step
    assert log.x.dropped == log.y.dropped == log.u.dropped == log.source.dropped == log.latency.dropped > 0
    assert len(log.x) == len(log.y) == len(log.u) + 1 and len(log.latency) == len(log.u)
    # the kept inputs are the newest ones, in step order
    steps = range(log.u.dropped, 60)
    assert [float(u[0]) for u in log.u] == pytest.approx([0.01 * (k % 7) for k in steps])
    assert log.holds == 0


@pytest.mark.ros
def test_a_session_with_bounded_decisions_still_summarises(tmp_path, monkeypatch):
    """The proxy keeps its newest ``decisions_kept`` decisions; a session longer than that still
    writes its summary (the kept decisions carry their steps, matched to the plant's full log)."""
    from mpc_privacy_attack.system.session import SessionConfig, run_session
    from mpc_privacy_plant.proxy_node import ProxyNode

    monkeypatch.setattr(ProxyNode, "decisions_kept", 8)
    kept = {}

    def look(nodes: dict) -> None:
        kept["decisions"] = list(nodes["proxy"].decisions)
        kept["capacity"] = nodes["proxy"].decisions.capacity
        kept["plant_u"] = len(nodes["plant"].log.u)

    summary = run_session(SessionConfig(horizon=5, steps=40, seed=4, record=False, eavesdrop=False,
                                        domain_id=TEST_DOMAIN_ID, progress=False, cloud_solver="daqp"),
                          tmp_path, observer=look)
    assert summary["steps"] == 40 and summary["fallbacks"] == 0
    assert len(kept["decisions"]) <= kept["capacity"] < 40
    assert [d.step for d in kept["decisions"]] == list(range(40 - len(kept["decisions"]), 40))
    assert kept["plant_u"] == 40  # a finite run: the plant keeps every step
    # the kept decisions are checked against the reference of their own steps: certified plans
    # (1e-8, as test_system_session asserts); a mismatched step would be off by far more
    assert summary["solution_error"] is not None and summary["solution_error"] <= 1e-8
