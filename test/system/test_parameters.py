"""Parameters as ``ros2 param`` users see them (issue 12).

* Every rule with bounds is published in the descriptor (``IntegerRange`` / ``FloatingPointRange``),
  the choices of a ``one_of`` in the description, ``read_only`` as the node treats the parameter —
  read through the ``describe_parameters`` service, as ``ros2 param describe`` does.
* A refused value at start (``-p mode:=fast``, a wrong type, an out-of-range number, a recorder bag
  path that exists) prints exactly one ERROR line naming the parameter, the value and what is
  allowed, no traceback, and the process exits non-zero.
"""

from __future__ import annotations

import math
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest
from ros_helpers import spin_until

from mpc_privacy_cloud.ros.main import EXIT_BAD_PARAMETER
from mpc_privacy_cloud.ros.params import Rule, fraction, in_range, one_of, positive

pytestmark = pytest.mark.ros


# -- the rules themselves (no ROS) --------------------------------------------------
def test_rules_check_and_word_what_they_allow():
    assert positive(1e-300) is None and positive(0) == "must be > 0" and positive(True) is not None
    assert fraction(0.0) is None and fraction(1.0) == "must be in [0, 1)" and fraction(float("nan")) is not None
    assert in_range(1, 5)(5) is None and in_range(1, 5, high_open=True)(5) is not None
    assert one_of("a", "b")("c") == "must be one of 'a', 'b'" and one_of("a", "b")("a") is None


def test_rules_fill_the_descriptor():
    from rcl_interfaces.msg import ParameterDescriptor

    d = ParameterDescriptor(description="horizon")
    positive.describe(d, 20)  # an integer > 0: [1, int64 max]
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (1, 2**63 - 1)
    assert not d.floating_point_range and d.additional_constraints == "must be > 0"
    d = ParameterDescriptor(description="fraction")
    fraction.describe(d, 0.0)  # rclpy's ranges are closed: the open end is in additional_constraints
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.0, 1.0)
    assert d.additional_constraints == "must be in [0, 1)"
    d = ParameterDescriptor(description="mode")
    one_of("lockstep", "realtime").describe(d, "lockstep")
    assert d.description == "mode (one of: 'lockstep', 'realtime')"


# -- descriptors through the describe_parameters service ----------------------------
def _nodes(ctx: Any, tmp_path: Path) -> list[Any]:
    from mpc_privacy_attack.eavesdropper_node import EavesdropperNode
    from mpc_privacy_attack.recorder_node import RecorderNode
    from mpc_privacy_cloud.cloud_node import CloudNode
    from mpc_privacy_plant.plant_node import PlantNode
    from mpc_privacy_plant.proxy_node import ProxyNode

    return [CloudNode(context=ctx), PlantNode(context=ctx, autostart=False), ProxyNode(context=ctx, autostart=False),
            EavesdropperNode(context=ctx), RecorderNode(context=ctx, bag_path=tmp_path / "bag")]


def _describe(executor: Any, client_node: Any, node_name: str, names: list[str]) -> list[Any]:
    from rcl_interfaces.srv import DescribeParameters

    client = client_node.create_client(DescribeParameters, f"/{node_name}/describe_parameters")
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(DescribeParameters.Request(names=names))
    assert spin_until(executor, future.done, timeout=10.0), node_name
    return list(future.result().descriptors)


def test_descriptors_publish_ranges_choices_and_read_only(ros_context, tmp_path):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    executor = SingleThreadedExecutor(context=ros_context)
    nodes = _nodes(ros_context, tmp_path)
    client = Node("describer", context=ros_context)
    for n in [*nodes, client]:
        executor.add_node(n)
    try:
        checked = 0
        for node in nodes:
            rules = node.params._rules
            names = sorted(rules)
            for name, d in zip(names, _describe(executor, client, node.get_name(), names), strict=True):
                rule = rules[name]
                assert d.name == name and d.description, (node.get_name(), name)
                if not isinstance(rule, Rule):
                    continue
                assert d.additional_constraints == f"must be {rule.allowed}", (node.get_name(), name)
                for choice in rule.choices:
                    assert repr(choice) in d.description, (node.get_name(), name, d.description)
                if rule.low is None and rule.high is None:
                    continue
                value = node.get_parameter(name).value
                ranges = d.integer_range if isinstance(value, int) else d.floating_point_range
                assert len(ranges) == 1, (node.get_name(), name, d)
                lo, hi = ranges[0].from_value, ranges[0].to_value
                assert rule(lo) is None or rule.low_open, (node.get_name(), name, lo)  # the ends are the rule's
                assert math.isinf(hi) or hi == 2**63 - 1 or rule(hi) is None or rule.high_open
                assert rule(value) is None  # the default lies in the published range
                checked += 1
        assert checked >= 10  # every node's bounded numbers: eps, max_iter, deadline, horizon, …

        # read_only as the nodes treat them, spot-checked per kind.
        def flag(node_name: str, name: str) -> bool:
            return bool(_describe(executor, client, node_name, [name])[0].read_only)

        assert flag("plant", "mode") and not flag("plant", "deadline")  # read once / DYNAMIC
        assert not flag("proxy", "horizon") and not flag("proxy", "mechanism")  # CONFIGURABLE
        assert flag("proxy", "autostart") and not flag("proxy", "solution_timeout")
        assert flag("cloud", "solver") and not flag("cloud", "drop_fraction")
    finally:
        executor.shutdown()
        for n in [*nodes, client]:
            n.destroy_node()


def test_runtime_changes_are_refused_with_a_reason(ros_context, tmp_path):
    from rclpy.parameter import Parameter

    nodes = {n.get_name(): n for n in _nodes(ros_context, tmp_path)}
    try:
        cloud, plant = nodes["cloud"], nodes["plant"]
        result = cloud.set_parameters([Parameter("drop_fraction", value=1.0)])[0]  # in the closed range,
        assert not result.successful and "[0, 1)" in result.reason  # refused by the rule's open end
        assert cloud.set_parameters([Parameter("drop_fraction", value=0.5)])[0].successful
        result = plant.set_parameters([Parameter("deadline", value=-1.0)])[0]
        assert not result.successful
        result = plant.set_parameters([Parameter("mode", value="realtime")])[0]
        assert not result.successful and "read-only" in result.reason
    finally:
        for n in nodes.values():
            n.destroy_node()


# -- a refused value at start: one ERROR line, no traceback, exit non-zero ------------
def _run(pkg: str, exe: str, *params: str) -> subprocess.CompletedProcess[str]:
    from ament_index_python.packages import get_package_prefix

    cmd = [str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe), "--ros-args"]
    for p in params:
        cmd += ["-p", p]
    return subprocess.run(cmd, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=60)


@pytest.mark.parametrize(("pkg", "exe", "param", "value", "allowed"), [
    ("mpc_privacy_plant", "plant", "mode", "fast", ("'lockstep'", "'realtime'")),
    ("mpc_privacy_cloud", "cloud", "solver", "gurobi", ("'clarabel'", "'daqp'")),
    ("mpc_privacy_plant", "proxy", "horizon", "0", ("> 0",)),          # rclpy's range check refuses it
    ("mpc_privacy_plant", "proxy", "horizon", "abc", ("an integer", "> 0")),  # a wrong type
    ("mpc_privacy_cloud", "cloud", "drop_fraction", "1.0", ("[0, 1)",)),  # the rule's open end
    ("mpc_privacy_attack", "eavesdropper", "state_dimension", "-1", (">= 0",)),
])
def test_a_bad_parameter_at_start_is_one_error_line(pkg, exe, param, value, allowed):
    result = _run(pkg, exe, f"{param}:={value}")
    errors = [line for line in result.stdout.splitlines() if "ERROR" in line]
    assert result.returncode == EXIT_BAD_PARAMETER, result.stdout
    assert "Traceback" not in result.stdout, result.stdout
    assert len(errors) == 1, result.stdout
    assert f"'{param}'" in errors[0] and value in errors[0], errors[0]
    assert all(a in errors[0] for a in allowed), errors[0]


def test_a_recorder_bag_path_that_exists_is_one_error_line(tmp_path):
    existing = tmp_path / "bag"
    existing.mkdir()
    (existing / "keep.txt").write_text("not overwritten")
    result = _run("mpc_privacy_attack", "recorder", f"bag_path:={existing}")
    errors = [line for line in result.stdout.splitlines() if "ERROR" in line]
    assert result.returncode == EXIT_BAD_PARAMETER and "Traceback" not in result.stdout, result.stdout
    assert len(errors) == 1 and "'bag_path'" in errors[0] and str(existing) in errors[0], result.stdout
    assert "does not exist yet" in errors[0]
    assert sorted(p.name for p in existing.iterdir()) == ["keep.txt"]


def test_a_proxy_model_file_that_cannot_be_read_is_one_error_line(tmp_path):
    missing = tmp_path / "missing.yaml"
    result = _run("mpc_privacy_plant", "proxy", f"model_file:={missing}")
    errors = [line for line in result.stdout.splitlines() if "ERROR" in line]
    assert result.returncode != 0 and "Traceback" not in result.stdout, result.stdout
    assert len(errors) == 1 and "'model_file'" in errors[0] and str(missing) in errors[0], result.stdout
    assert "readable model file" in errors[0]
