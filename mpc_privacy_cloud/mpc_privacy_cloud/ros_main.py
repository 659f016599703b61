"""The one entry-point pattern every executable of the workspace uses (rclpy, Jazzy).

``run_node`` confines DDS discovery to this host unless the caller chose otherwise
(``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to ``LOCALHOST``), creates the node, spins it, and
shuts down cleanly on Ctrl-C / SIGINT / SIGTERM / external shutdown with exit code 0, following
the Jazzy shutdown pattern of ros2/examples.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

DISCOVERY_RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"


def confine_discovery() -> None:
    """Default DDS discovery to the loopback interface (never multicast onto the network)."""
    os.environ.setdefault(DISCOVERY_RANGE_ENV, "LOCALHOST")


def run_node(factory: Callable[[], object], args: Sequence[str] | None = None) -> int:
    """Create the node from ``factory`` and spin it until shutdown; return the exit code."""
    confine_discovery()
    import rclpy
    from rclpy.executors import ExternalShutdownException

    # rclpy's own handlers (SignalHandlerOptions.ALL) turn SIGINT and SIGTERM into a clean shutdown:
    # spin() ends, and the finally below closes what the node holds (the recorder's bag).
    rclpy.init(args=list(args) if args is not None else None)
    node = None
    try:
        node = factory()
        rclpy.spin(node)  # type: ignore[arg-type]
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()  # type: ignore[attr-defined]
        rclpy.try_shutdown()
    return 0
