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


def guarded(node, topic: str, callback: Callable[[object], None]) -> Callable[[object], None]:
    """Wrap a subscription callback so that no message can stop the node.

    An exception a message provokes (a case the validation did not foresee) is counted in
    ``node.callback_errors[topic]`` and logged, throttled, with its type and text (the texts of
    this workspace never contain key material); it is never propagated to the executor, where it
    would end the node — and, in ``mpc-privacy session``, every node on that executor.
    """
    from collections import Counter

    if not hasattr(node, "callback_errors"):
        node.callback_errors = Counter()

    def run(msg: object) -> None:
        try:
            callback(msg)
        except Exception as exc:  # the safety net itself: everything is caught on purpose
            node.callback_errors[topic] += 1
            node.get_logger().error(f"{topic}: message dropped ({type(exc).__name__}: {exc})",
                                    throttle_duration_sec=2.0)

    return run
