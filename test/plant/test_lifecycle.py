"""The proxy is a managed node (issue 12): its transitions, driven through the lifecycle services.

A client node calls ``/proxy/change_state``, ``/proxy/get_state`` and ``/proxy/set_parameters``
as ``ros2 lifecycle set`` / ``ros2 param set`` or launch_ros' ``LifecycleNode(autostart=True)`` do,
and watches every topic the proxy publishes on: nothing while unconfigured or inactive; the key
parameters change while unconfigured only and take effect on configure; the key object is gone
after cleanup, after the shutdown transition, and after Ctrl-C of a process; the process exits
after a shutdown transition requested through the service.
"""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import textwrap
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ros_helpers import spin_until

pytestmark = pytest.mark.ros

HORIZON = 5


def _call(executor: Any, client: Any, request: Any, timeout: float = 10.0, *, retry: bool = False) -> Any:
    """Call a service from the client node and spin until the answer arrives.

    ``retry`` (idempotent requests only) asks again every second: a request sent just after
    ``wait_for_service`` turned true can lose its response while the server's response writer
    has not matched the client's reader yet (DDS discovery is per endpoint).
    """
    assert client.wait_for_service(timeout_sec=timeout), f"{client.srv_name} not available"
    deadline = time.monotonic() + timeout
    while True:
        future = client.call_async(request)
        executor.spin_until_future_complete(future, timeout_sec=1.0 if retry else timeout)
        if future.done() or not retry or time.monotonic() > deadline:
            break
        client.remove_pending_request(future)
    assert future.done(), f"{client.srv_name}: no answer in {timeout} s"
    return future.result()


class LifecycleClient:
    """A client node that drives ``/proxy`` through its services and records its topics."""

    def __init__(self, ctx: Any, executor: Any, target: str = "proxy") -> None:
        from lifecycle_msgs.srv import ChangeState, GetState
        from rcl_interfaces.srv import SetParameters
        from rclpy.node import Node

        from mpc_privacy_cloud.ros import topics
        from mpc_privacy_msgs.msg import ControlInput, PlantState, QPInstance, QPStructure, SeparateHandshake

        self.executor = executor
        self.node = Node("lifecycle_client", context=ctx)
        executor.add_node(self.node)
        self.change = self.node.create_client(ChangeState, f"/{target}/change_state")
        self.get = self.node.create_client(GetState, f"/{target}/get_state")
        self.set_params = self.node.create_client(SetParameters, f"/{target}/set_parameters")
        self.seen: dict[str, list[Any]] = {t: [] for t in (topics.QP_STRUCTURE, topics.SEPARATE_HANDSHAKE,
                                                           topics.QP_INSTANCE, topics.PLANT_CONTROL)}
        for msg_type, topic in ((QPStructure, topics.QP_STRUCTURE), (SeparateHandshake, topics.SEPARATE_HANDSHAKE),
                                (QPInstance, topics.QP_INSTANCE), (ControlInput, topics.PLANT_CONTROL)):
            self.node.create_subscription(msg_type, topic, self.seen[topic].append, topics.qos_for(topic))
        self.state_pub = self.node.create_publisher(PlantState, topics.PLANT_STATE, topics.stream_qos())
        self._state_msg = PlantState
        self.step = 0

    def transition(self, transition_id: int, goal: str | None = None) -> bool:
        """``ros2 lifecycle set``: the ChangeState service's success flag.

        With ``goal`` (the state label the transition leads to), a response lost to discovery
        (see :func:`_call`) is recovered by asking the state instead of repeating the transition.
        """
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        request = ChangeState.Request(transition=Transition(id=transition_id))
        if goal is None:
            return bool(_call(self.executor, self.change, request).success)
        assert self.change.wait_for_service(timeout_sec=10.0)
        future = self.change.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=3.0)
        if future.done():
            return bool(future.result().success)
        self.change.remove_pending_request(future)
        return self.state() == goal

    def state(self) -> str:
        """``ros2 lifecycle get``: the current state's label."""
        from lifecycle_msgs.srv import GetState

        return str(_call(self.executor, self.get, GetState.Request(), retry=True).current_state.label)

    def set_parameter(self, name: str, value: Any) -> tuple[bool, str]:
        """``ros2 param set``: (successful, reason)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        result = _call(self.executor, self.set_params,
                       SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()]))
        return bool(result.results[0].successful), str(result.results[0].reason)

    def publish_states(self, count: int, n: int, p: int) -> None:
        """Publish ``count`` plant states (zero state, the next step numbers) and spin meanwhile."""
        for _ in range(count):
            msg = self._state_msg(step=self.step)
            msg.x = np.zeros(n)
            msg.y = np.zeros(p)
            self.state_pub.publish(msg)
            self.step += 1
            spin_until(self.executor, lambda: False, timeout=0.1)

    def counts(self) -> dict[str, int]:
        return {topic: len(msgs) for topic, msgs in self.seen.items()}

    def destroy(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()


@pytest.fixture
def proxy_and_client(ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from mpc_privacy_plant.proxy_node import ProxyNode

    executor = SingleThreadedExecutor(context=ros_context)
    proxy = ProxyNode(context=ros_context, autostart=False, parameter_overrides=[
        Parameter("horizon", value=HORIZON), Parameter("wait_for_cloud", value=False),
        Parameter("solution_timeout", value=0.2)])
    executor.add_node(proxy)
    client = LifecycleClient(ros_context, executor)
    try:
        yield proxy, client
    finally:
        client.destroy()
        executor.shutdown()
        proxy.destroy_node()


def test_transitions_through_the_services(proxy_and_client):
    from lifecycle_msgs.msg import Transition

    from mpc_privacy_cloud.ros import topics

    proxy, client = proxy_and_client
    cloud_topics = (topics.QP_STRUCTURE, topics.SEPARATE_HANDSHAKE, topics.QP_INSTANCE)
    assert client.state() == "unconfigured"
    assert proxy.core is None  # no key before configure

    # Key parameters: writable while unconfigured, applied on configure.
    assert client.set_parameter("horizon", 4) == (True, "")
    ok, reason = client.set_parameter("horizon", 0)
    assert not ok and "horizon" in reason  # the rule still applies
    assert client.transition(Transition.TRANSITION_CONFIGURE)
    assert client.state() == "inactive"
    assert proxy.core is not None and proxy.core.N == 4
    ok, reason = client.set_parameter("horizon", 6)
    assert not ok and "unconfigured" in reason  # a configured key keeps its parameters

    # Inactive: states arrive, but nothing is published anywhere.
    n, p = proxy.core.model.n, proxy.core.model.p
    client.publish_states(5, n, p)
    assert client.counts() == {t: 0 for t in client.seen}, client.counts()

    # Active: the structure, then an instance per state, and (no cloud here) the fallback input.
    assert client.transition(Transition.TRANSITION_ACTIVATE)
    assert client.state() == "active"
    client.publish_states(3, n, p)
    assert spin_until(client.executor, lambda: len(client.seen[topics.PLANT_CONTROL]) >= 3, timeout=10.0)
    active = client.counts()
    assert active[topics.QP_STRUCTURE] == 1 and active[topics.QP_INSTANCE] >= 3, active

    # Inactive again: nothing more on /cloud/* or /plant/control, the key is kept.
    assert client.transition(Transition.TRANSITION_DEACTIVATE)
    assert client.state() == "inactive"
    key = proxy.core
    client.publish_states(5, n, p)
    spin_until(client.executor, lambda: False, timeout=0.5)  # past solution_timeout: no late fallback either
    assert client.counts() == active, (client.counts(), active)
    assert proxy.core is key

    # Cleanup: the key object is gone (not only unreferenced by the node).
    core_ref, mechanism_ref = weakref.ref(proxy.core), weakref.ref(proxy.core.mechanism)
    del key
    assert client.transition(Transition.TRANSITION_CLEANUP)
    assert client.state() == "unconfigured"
    gc.collect()
    assert proxy.core is None and core_ref() is None and mechanism_ref() is None

    # cleanup -> configure with changed key parameters: a new mechanism and horizon.
    assert client.set_parameter("mechanism", "affine") == (True, "")
    assert client.set_parameter("horizon", 3) == (True, "")
    assert client.transition(Transition.TRANSITION_CONFIGURE)
    assert proxy.core.N == 3 and proxy.core.mechanism is not None
    assert client.transition(Transition.TRANSITION_ACTIVATE)
    assert spin_until(client.executor, lambda: len(client.seen[topics.QP_STRUCTURE]) == 2, timeout=10.0)
    assert client.seen[topics.QP_STRUCTURE][-1].mechanism == "affine"
    assert client.seen[topics.QP_STRUCTURE][-1].horizon == 3
    assert all(client.counts()[t] == active[t] for t in cloud_topics if t != topics.QP_STRUCTURE)

    # Shutdown from active: key dropped, finalized, and the node says it has finished.
    core_ref = weakref.ref(proxy.core)
    assert client.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
    assert client.state() == "finalized"
    gc.collect()
    assert proxy.core is None and core_ref() is None and proxy.finished
    assert not proxy.transition_errors


def test_a_refused_transition_keeps_the_state(proxy_and_client):
    from lifecycle_msgs.msg import Transition

    proxy, client = proxy_and_client
    assert not client.transition(Transition.TRANSITION_ACTIVATE)  # not configured yet: refused, counted,
    assert client.state() == "unconfigured" and proxy.core is None  # and the node still serves its services
    assert proxy.refused_transitions == 1
    assert client.set_parameter("model_file", "/nonexistent/model.yaml") == (True, "")
    assert not client.transition(Transition.TRANSITION_CONFIGURE)  # unreadable model: failure, no key
    assert client.state() == "unconfigured" and proxy.core is None
    assert client.set_parameter("model_file", "") == (True, "")
    assert client.transition(Transition.TRANSITION_CONFIGURE)
    assert client.state() == "inactive" and proxy.core is not None


def _proxy_executable() -> Path:
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix("mpc_privacy_plant")) / "lib" / "mpc_privacy_plant" / "proxy"


def test_the_process_exits_after_a_shutdown_transition(ros_context):
    from lifecycle_msgs.msg import Transition
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=ros_context)
    client = LifecycleClient(ros_context, executor)
    proc = subprocess.Popen([str(_proxy_executable()), "--ros-args", "-p", "autostart:=false",
                             "-p", f"horizon:={HORIZON}"], env=dict(os.environ), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        assert client.state() == "unconfigured"  # autostart:=false: launch_ros drives it
        assert client.transition(Transition.TRANSITION_CONFIGURE, "inactive")
        assert client.transition(Transition.TRANSITION_ACTIVATE, "active")
        assert spin_until(executor, lambda: len(client.seen["/cloud/qp_structure"]) == 1, timeout=10.0)
        from lifecycle_msgs.srv import ChangeState

        shutdown = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_ACTIVE_SHUTDOWN))
        for _ in range(3):  # the answer may race the exit; ask again only if the process is still there
            future = client.change.call_async(shutdown)
            executor.spin_until_future_complete(future, timeout_sec=3.0)
            if future.done() or proc.poll() is not None:
                break
            client.change.remove_pending_request(future)
        assert not future.done() or future.result().success
        assert proc.wait(timeout=15) == 0
        out = proc.stdout.read() if proc.stdout else ""
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        client.destroy()
        executor.shutdown()
    for label in ("configured", "activated", "shut down from active: key dropped"):
        assert label in out, out
    assert "ERROR" not in out and "Traceback" not in out, out


_CTRL_C_SCRIPT = textwrap.dedent("""
    import gc, sys, weakref
    from mpc_privacy_cloud.ros.main import run_node
    from mpc_privacy_plant.proxy_node import ProxyNode

    held = {}

    def factory():
        node = ProxyNode()
        held["node"] = node  # the node object outlives run_node: only the key must be gone
        held["core"] = weakref.ref(node.core)
        held["mechanism"] = weakref.ref(node.core.mechanism)
        print("READY", flush=True)
        return node

    code = run_node(factory, sys.argv)
    gc.collect()
    gone = held["core"]() is None and held["mechanism"]() is None and held["node"].core is None
    print(f"FINISHED={held['node'].finished} KEY_GONE={gone}", flush=True)
    sys.exit(code)
""")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_runs_the_shutdown_transition_and_drops_the_key(sig):
    proc = subprocess.Popen([sys.executable, "-c", _CTRL_C_SCRIPT, "--ros-args", "-p", f"horizon:={HORIZON}"],
                            env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        lines: list[str] = []
        while time.monotonic() < deadline and not any("READY" in line for line in lines):
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            lines.append(line)
        assert any("READY" in line for line in lines), "".join(lines)
        os.killpg(proc.pid, sig)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "shut down from active: key dropped" in text, text
    assert "FINISHED=True KEY_GONE=True" in text, text
    assert "ERROR" not in text and "Traceback" not in text, text
