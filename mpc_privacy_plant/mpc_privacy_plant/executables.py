"""Console entry points of the package's executables (``ros2 run mpc_privacy_plant <name>``).

Each handles stop signals before it imports its node module and rclpy
(:func:`mpc_privacy_cloud.ros.main.run_executable`).
"""

from __future__ import annotations

from mpc_privacy_cloud.ros.main import run_executable


def plant() -> int:
    """``plant``: :func:`mpc_privacy_plant.plant_node.main`."""
    return run_executable("mpc_privacy_plant.plant_node")


def proxy() -> int:
    """``proxy``: :func:`mpc_privacy_plant.proxy_node.main`."""
    return run_executable("mpc_privacy_plant.proxy_node")
