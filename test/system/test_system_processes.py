"""Plant, proxy and cloud as three processes from their installed executables and YAML files."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pytest
from conftest import TEST_DOMAIN_ID
from ros_helpers import spin_until

pytestmark = pytest.mark.ros


def _start(pkg: str, exe: str, *overrides: str) -> subprocess.Popen:
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    cmd = [str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe), "--ros-args",
           "--params-file", str(Path(get_package_share_directory(pkg)) / "config" / f"{exe}.yaml")]
    for o in overrides:
        cmd += ["-p", o]
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(TEST_DOMAIN_ID))
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)


def test_three_processes_close_the_loop(ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_msgs.msg import ControlInput, QPStructure

    node = Node("watcher", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    inputs: list[ControlInput] = []
    structures: list[QPStructure] = []
    watch = node.create_subscription(ControlInput, topics.PLANT_CONTROL, inputs.append, topics.stream_qos())
    node.create_subscription(QPStructure, topics.QP_STRUCTURE, structures.append, topics.structure_qos())
    procs = [_start("mpc_privacy_cloud", "cloud"), _start("mpc_privacy_plant", "proxy", "horizon:=10")]
    try:
        # The watcher must see the proxy's inputs from step 0: start the plant once it has matched.
        assert spin_until(executor, lambda: watch.get_publisher_count() > 0, timeout=60.0)
        procs.append(_start("mpc_privacy_plant", "plant", "steps:=40"))
        assert spin_until(executor, lambda: len(inputs) >= 40, timeout=90.0), (
            f"{len(inputs)} inputs; stderr: " + " | ".join(
                p.stderr.read1(4000).decode(errors="replace") if p.poll() is not None else "" for p in procs))
        assert [m.step for m in inputs[:40]] == list(range(40))
        assert [m.source for m in inputs[:40]] == [ControlInput.SOURCE_MPC] * 40
        assert structures and structures[0].mechanism == "affine_permuted" and structures[0].horizon == 10
        assert [p.poll() for p in procs] == [None, None, None]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        codes = [p.wait(timeout=20) for p in procs]
        executor.shutdown()
        node.destroy_node()
    assert codes == [0, 0, 0]
