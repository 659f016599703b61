"""The ``proxy`` node (placeholder until the ROS-system issue fills it)."""

from __future__ import annotations

import sys

from rclpy.node import Node

from mpc_privacy_cloud.ros_main import run_node


class ProxyNode(Node):
    """Declares its parameters, logs them, and spins."""

    def __init__(self) -> None:
        super().__init__("proxy")
        self.get_logger().info("proxy node up")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_plant proxy``."""
    return run_node(ProxyNode, args)


if __name__ == "__main__":
    sys.exit(main())
