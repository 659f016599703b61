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
from typing import Any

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
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: PLC0415 -- ros.topics stays rclpy-free (bag.py's offline readers use the names)

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


#: History depth of the stream profile. A reliable writer can repair a lost sample only while the
#: sample is still in its history: with 100, a burst of 2,000 small messages on one host lost
#: 261 to 791 of them under load (Fast DDS's shared-memory port queue holds 512 samples; what
#: overflows it is lost and must be resent, and the writer had already overwritten it). 5,000
#: covers such a burst with margin, for about 2 MB per process (measured).
STREAM_DEPTH = 5000


@cache
def stream_qos():
    """Reliable, volatile, keep last :data:`STREAM_DEPTH`."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: PLC0415 -- ros.topics stays rclpy-free (bag.py's offline readers use the names)

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=STREAM_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def qos_for(topic: str):
    """The QoS profile of a session topic."""
    return structure_qos() if topic in LATCHED_TOPICS else stream_qos()


# -- start-up readiness (issue 12) ------------------------------------------------------------
# DDS matches the two ends of a topic independently: a subscription may have matched a publisher
# (``get_publisher_count() > 0``) while that publisher has not matched it yet, and a sample
# written in between is lost for it (volatile). Only the writer's own count says that it will
# deliver. So every node reports what it can observe, on a latched status topic, and the plant
# (the only node that starts anything) waits for the reports, then a short settle time for the
# matches nobody can observe (the cloud's solution writer towards the proxy, and the writers
# towards the recorder).

#: ``std_msgs/msg/Bool`` on the plant's side, latched: true while the proxy is active and a cloud
#: has matched it (see :func:`cloud_matched`); false when it deactivates.
PROXY_READY = "/proxy/ready"
#: ``std_msgs/msg/Bool``, latched: true once a recorder has matched a publisher on every topic of
#: :data:`START_TOPICS` (and every publisher the graph knows on its topics).
RECORDER_READY = "/recorder/ready"
#: The status topics and their type (not recorded: they describe the start-up, not the session).
STATUS_TOPICS: dict[str, str] = {PROXY_READY: "std_msgs/msg/Bool", RECORDER_READY: "std_msgs/msg/Bool"}
#: Topics with a publisher before step 0 in every session (plant, proxy, cloud): what a recorder
#: must have matched before it reports ready. (``/attack/estimate`` has one only if an
#: eavesdropper runs; its estimates are not part of a session's record of steps.)
START_TOPICS = (PLANT_STATE, PLANT_CONTROL, QP_STRUCTURE, SEPARATE_HANDSHAKE, QP_INSTANCE, QP_SOLUTION)


def status_qos() -> Any:
    """Reliable, transient_local, keep last 1: a status read by a node that starts later."""
    return structure_qos()


@cache
def _keep_all(latched: bool) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: PLC0415 -- ros.topics stays rclpy-free (bag.py's offline readers use the names)

    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def recorder_qos(topic: str) -> Any:
    """The recorder's subscription profile of a session topic: :func:`qos_for` with KEEP_ALL history.

    With the stream profile's keep-last-100, a subscription whose executor falls more than 100
    messages behind (a burst, a busy or descheduled process) has its oldest samples replaced in
    the DDS reader cache: measured, a burst of 2,000 ``/plant/state`` left 364 to 553 in the bag.
    KEEP_ALL keeps every received sample until the executor takes it (the history is compatible
    with any publisher's; it is not part of DDS request/offer matching).
    """
    return _keep_all(topic in LATCHED_TOPICS)


def _compatible(publisher_qos: Any, subscription_qos: Any) -> bool:
    from rclpy.qos import QoSCompatibility, qos_check_compatible  # noqa: PLC0415 -- ros.topics stays rclpy-free (bag.py's offline readers use the names)

    return qos_check_compatible(publisher_qos, subscription_qos)[0] != QoSCompatibility.ERROR


def peers_matched(node: Any, endpoint: Any, topic: str, *, publisher: bool, minimum: int = 1) -> bool:
    """Has ``endpoint`` matched at least ``minimum`` peers, and every QoS-compatible peer the graph knows?

    ``endpoint`` is a publisher (``publisher=True``) or a subscription of ``node`` on ``topic``.
    The matched count is DDS's own for this endpoint (``get_subscription_count`` /
    ``get_publisher_count``); the graph (``get_*_info_by_topic``) lists the peers announced so
    far, so a peer that the graph knows and DDS has not matched yet makes this false.
    """
    if publisher:
        matched = endpoint.get_subscription_count()
        known = sum(_compatible(endpoint.qos_profile, info.qos_profile)
                    for info in node.get_subscriptions_info_by_topic(topic))
    else:
        matched = endpoint.get_publisher_count()
        known = sum(_compatible(info.qos_profile, endpoint.qos_profile)
                    for info in node.get_publishers_info_by_topic(topic))
    return matched >= max(minimum, known)


def endpoint_nodes(node: Any, topic: str, *, publishers: bool) -> set[tuple[str, str]]:
    """(namespace, name) of the nodes the graph knows as publishers (or subscribers) of ``topic``."""
    infos = node.get_publishers_info_by_topic(topic) if publishers else node.get_subscriptions_info_by_topic(topic)
    return {(info.node_namespace, info.node_name) for info in infos}


def cloud_matched(node: Any, *, solution_sub: Any, instance_pub: Any, structure_pubs: dict[str, Any]) -> bool:
    """Has a cloud matched the proxy ``node`` both ways?

    True when one node of the graph both publishes ``/cloud/qp_solution`` and subscribes
    ``/cloud/qp_instance`` (an eavesdropper or a recorder subscribes the instances too, but
    answers nothing), and the proxy's solution subscription, instance publisher and structure
    publishers have each matched every compatible peer the graph knows (:func:`peers_matched`).
    """
    solvers = endpoint_nodes(node, QP_SOLUTION, publishers=True) & endpoint_nodes(node, QP_INSTANCE, publishers=False)
    return bool(solvers) and peers_matched(node, solution_sub, QP_SOLUTION, publisher=False) \
        and peers_matched(node, instance_pub, QP_INSTANCE, publisher=True) \
        and all(peers_matched(node, pub, topic, publisher=True) for topic, pub in structure_pubs.items())
