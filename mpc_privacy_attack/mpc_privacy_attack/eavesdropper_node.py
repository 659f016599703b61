"""The ``eavesdropper`` node (placeholder until the ROS-system issue fills it)."""

from __future__ import annotations

import sys

from rclpy.node import Node

from mpc_privacy_cloud.ros_main import run_node


class EavesdropperNode(Node):
    """Declares its parameters, logs them, and spins."""

    def __init__(self) -> None:
        super().__init__("eavesdropper")
        self.get_logger().info("eavesdropper node up")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_attack eavesdropper``."""
    return run_node(EavesdropperNode, args)


if __name__ == "__main__":
    sys.exit(main())
