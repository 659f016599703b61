"""Console entry points of the package's executables (``ros2 run mpc_privacy_plant <name>``).

Each handles stop signals before it imports its node module and rclpy
(:func:`mpc_privacy_cloud.ros.main.run_executable`). The plant and the proxy are the plant side of
the boundary (issue 14): their process gets the loopback-only Fast DDS profile
(:func:`mpc_privacy_cloud.ros.domains.confine_transport`; a profiles file the caller named stands).
"""

from __future__ import annotations

from mpc_privacy_cloud.ros.domains import confine_transport
from mpc_privacy_cloud.ros.main import handle_stop_signals, run_executable


def plant() -> int:
    """``plant``: :func:`mpc_privacy_plant.plant_node.main`, on this host only."""
    handle_stop_signals()  # first, as run_executable does: a Ctrl-C from here on is a clean stop
    confine_transport()
    return run_executable("mpc_privacy_plant.plant_node")


def proxy() -> int:
    """``proxy``: :func:`mpc_privacy_plant.proxy_node.main`, on this host only (both of its domains)."""
    handle_stop_signals()  # first, as run_executable does: a Ctrl-C from here on is a clean stop
    confine_transport()
    return run_executable("mpc_privacy_plant.proxy_node")


def relay() -> int:
    """``relay``: :func:`mpc_privacy_plant.relay_node.main`, the key-free bridge of the cloud topics to the TLS link."""
    return run_executable("mpc_privacy_plant.relay_node")
