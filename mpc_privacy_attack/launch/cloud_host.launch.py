"""The cloud host of a two-host deployment (issue 14): cloud, eavesdropper and the cloud-side recorder.

    ros2 launch mpc_privacy_attack cloud_host.launch.py cloud_domain_id:=22 cloud_static_peers:=10.0.0.1

Every node here is on the cloud domain (``cloud_domain_id``, the same as on the plant host; default
``ROS_DOMAIN_ID``, else a free one), with ``cloud_discovery_range`` (default LOCALHOST) and
``cloud_static_peers`` (the plant host's address). Only the cloud topics exist there. The recorder
writes ``<bag_path>/cloud``: exactly what the cloud saw (the eavesdropper's evidence;
``mpc-privacy analyze`` reads it alone, or with the plant host's ``<bag_path>/plant``). Runs until
Ctrl-C (the session's length is the plant host's). Every piece is that of ``session.launch.py``.
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any

from launch import LaunchDescription

from mpc_privacy_cloud.ros.domains import resolve_domain_id


def _session() -> Any:
    """``session.launch.py`` of this directory, as a module (its pieces: arguments, nodes, handlers)."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "session.launch.py")
    spec = importlib.util.spec_from_file_location("mpc_privacy_session_launch", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: The launch arguments of the cloud host.
CLOUD_HOST_ARGUMENTS = ("solver", "bag_path", "record", "eavesdrop", "cloud_domain_id", "cloud_discovery_range",
                        "cloud_static_peers")


def generate_launch_description() -> LaunchDescription:
    """Cloud, eavesdropper and cloud-side recorder on the cloud domain."""
    session = _session()
    domains = {"cloud_domain_id": str(resolve_domain_id())}  # ROS_DOMAIN_ID, else a free one
    return LaunchDescription([*session.declare_arguments(CLOUD_HOST_ARGUMENTS, domains=domains),
                              *session.cloud_side(), session.stop_on_failure()])
