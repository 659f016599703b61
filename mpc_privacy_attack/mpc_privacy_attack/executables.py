"""Console entry points of the package's executables (``ros2 run mpc_privacy_attack <name>``).

Each handles stop signals before it imports its node module and rclpy
(:func:`mpc_privacy_cloud.ros.main.run_executable`).
"""

from __future__ import annotations

from mpc_privacy_cloud.ros.main import run_executable


def eavesdropper() -> int:
    """``eavesdropper``: :func:`mpc_privacy_attack.eavesdropper_node.main`."""
    return run_executable("mpc_privacy_attack.eavesdropper_node")


def recorder() -> int:
    """``recorder``: :func:`mpc_privacy_attack.recorder_node.main`."""
    return run_executable("mpc_privacy_attack.recorder_node")
