"""The plant host of a two-host deployment (issue 14): plant, proxy (the gateway) and the plant-side recorder.

    ros2 launch mpc_privacy_attack plant_host.launch.py cloud_domain_id:=22 cloud_static_peers:=10.0.0.2

The plant domain (``plant_domain_id``) never leaves this host (``LOCALHOST``, no static peer); the
proxy's cloud-facing side joins the cloud domain (``cloud_domain_id``, the same as on the cloud
host) with ``cloud_discovery_range`` (default LOCALHOST) and ``cloud_static_peers`` (the cloud
host's address). The cloud host runs ``cloud_host.launch.py`` with ``cloud_static_peers`` = this
host's address. The recorder writes ``<bag_path>/plant`` (states and inputs: the ground truth).
Every piece is that of ``session.launch.py`` (loaded from this directory).
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any

from launch import LaunchDescription


def _session() -> Any:
    """``session.launch.py`` of this directory, as a module (its pieces: arguments, nodes, handlers)."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "session.launch.py")
    spec = importlib.util.spec_from_file_location("mpc_privacy_session_launch", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: The launch arguments of the plant host.
PLANT_HOST_ARGUMENTS = ("model_file", "scenario", "mechanism", "horizon", "steps", "rekey_every", "bag_path",
                        "record", "plant_domain_id", "cloud_domain_id", "cloud_discovery_range",
                        "cloud_static_peers")


def generate_launch_description() -> LaunchDescription:
    """Plant, proxy and plant-side recorder; the launch ends after the plant's last step."""
    session = _session()
    return LaunchDescription([*session.declare_arguments(PLANT_HOST_ARGUMENTS), *session.plant_side(),
                              session.stop_on_failure()])
