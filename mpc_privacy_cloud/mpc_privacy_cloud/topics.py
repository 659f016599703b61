"""Topic names and the QoS profile of each, chosen explicitly and named (one place for both).

* :func:`structure_qos` — the one-off QP structure and the separate-form handshake: reliable and
  transient_local with depth 1, so a cloud, eavesdropper or recorder that (re)joins late still
  receives the structure of the current key epoch.
* :func:`stream_qos` — per-step traffic (state, input, instance, solution): reliable, volatile, a
  history deep enough that a burst is never dropped by the middleware itself.
  The eavesdropper's estimates use the stream profile too.

No rclpy import at module level for the names; the profiles are built on first use.
"""

from __future__ import annotations

from functools import cache

PLANT_STATE = "/plant/state"
PLANT_CONTROL = "/plant/control"
QP_STRUCTURE = "/cloud/qp_structure"
QP_INSTANCE = "/cloud/qp_instance"
QP_SOLUTION = "/cloud/qp_solution"
SEPARATE_HANDSHAKE = "/cloud/separate_handshake"
ATTACK_ESTIMATE = "/attack/estimate"

#: Every topic of a session and its message type (``package/msg/Type``).
SESSION_TOPICS: dict[str, str] = {
    PLANT_STATE: "mpc_privacy_msgs/msg/PlantState",
    PLANT_CONTROL: "mpc_privacy_msgs/msg/ControlInput",
    QP_STRUCTURE: "mpc_privacy_msgs/msg/QPStructure",
    QP_INSTANCE: "mpc_privacy_msgs/msg/QPInstance",
    QP_SOLUTION: "mpc_privacy_msgs/msg/QPSolution",
    SEPARATE_HANDSHAKE: "mpc_privacy_msgs/msg/SeparateHandshake",
    ATTACK_ESTIMATE: "mpc_privacy_msgs/msg/AttackEstimate",
}
#: The topics whose publisher is transient_local.
LATCHED_TOPICS = frozenset({QP_STRUCTURE, SEPARATE_HANDSHAKE})
#: What the cloud receives and sends (all an eavesdropper sees).
CLOUD_TOPICS = (QP_STRUCTURE, QP_INSTANCE, QP_SOLUTION, SEPARATE_HANDSHAKE)


@cache
def structure_qos():
    """Reliable, transient_local, keep last 1 (see the module docstring)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


@cache
def stream_qos():
    """Reliable, volatile, keep last 100."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def qos_for(topic: str):
    """The QoS profile of a session topic."""
    return structure_qos() if topic in LATCHED_TOPICS else stream_qos()
