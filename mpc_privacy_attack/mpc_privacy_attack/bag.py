"""rosbag2 recordings of a session with ``rosbags`` (MCAP, message definitions embedded).

:class:`SessionBagWriter` writes raw CDR bytes as they come off the wire; :func:`read_session`
decodes a bag back into the arrays of what the cloud saw (structure, instances, solutions) and
what the plant did (states, inputs), using only the definitions embedded in the bag
(``AnyReader``). A missing, truncated or corrupt bag raises :class:`BagError` naming the problem.
No rclpy import.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from struct import error as struct_error
from typing import Any

import numpy as np

from mpc_privacy_attack.cloud_view import handshake_view, instance_view, solution_view, structure_view
from mpc_privacy_cloud import topics

__all__ = ["BagError", "Recovery", "SessionBagWriter", "SessionData", "read_session", "recover_bag",
           "session_typestore"]


class BagError(RuntimeError):
    """A bag cannot be written or read; the text says which bag and why."""


def _msg_dir() -> Path:
    """The installed ``.msg`` files of mpc_privacy_msgs (share/mpc_privacy_msgs/msg)."""
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("mpc_privacy_msgs")) / "msg"


def session_typestore():
    """A Jazzy typestore with the mpc_privacy_msgs types registered from their ``.msg`` files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for path in sorted(_msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"mpc_privacy_msgs/msg/{path.stem}"))
    store.register(types)
    return store


def _qos(latched: bool):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, 1 if latched else 100, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)


class SessionBagWriter:
    """Write every session topic to an MCAP rosbag2 bag at ``path`` (which must not exist)."""

    def __init__(self, path: Path | str, *, topic_types: dict[str, str] | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path} exists already; a bag is never overwritten")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        store = session_typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {
            topic: self._writer.add_connection(topic, msgtype, typestore=store,
                                               offered_qos_profiles=[_qos(topic in topics.LATCHED_TOPICS)])
            for topic, msgtype in (topic_types or topics.SESSION_TOPICS).items()
        }
        self.counts: Counter[str] = Counter()
        self.topics = frozenset(self._connections)
        self.closed = False

    def write(self, topic: str, timestamp_ns: int, data: bytes | memoryview) -> None:
        """Append one serialised (CDR) message of ``topic``."""
        if self.closed:
            return
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the bag (writes metadata.yaml); safe to call twice."""
        if not self.closed:
            self.closed = True
            self._writer.close()


def _arr(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


@dataclass
class SessionData:
    """What a recorded session holds, as arrays (per topic in arrival order)."""

    counts: dict[str, int] = field(default_factory=dict)
    structures: list[dict[str, Any]] = field(default_factory=list)  # epoch, mechanism, horizon, H, G, F, O, W
    instances: list[dict[str, Any]] = field(default_factory=list)  # instance, epoch, f, e, x0
    solutions: list[dict[str, Any]] = field(default_factory=list)  # instance, epoch, zeta, status, solve_time
    states: list[dict[str, Any]] = field(default_factory=list)  # step, x, y
    inputs: list[dict[str, Any]] = field(default_factory=list)  # step, u, source
    estimates: list[dict[str, Any]] = field(default_factory=list)  # attack, instances_used, eig
    handshakes: list[dict[str, Any]] = field(default_factory=list)  # separate-form handshake views
    #: (topic, index into that topic's list) in arrival order, to replay the session as it happened
    order: list[tuple[str, int]] = field(default_factory=list)

    def cloud_stream(self) -> list[tuple[str, dict[str, Any]]]:
        """What the cloud received and sent, in recorded order: (topic, view) pairs."""
        lists = {topics.QP_STRUCTURE: self.structures, topics.QP_INSTANCE: self.instances,
                 topics.QP_SOLUTION: self.solutions, topics.SEPARATE_HANDSHAKE: self.handshakes}
        return [(t, lists[t][i]) for t, i in self.order if t in lists]


_LISTS = {topics.QP_STRUCTURE: "structures", topics.QP_INSTANCE: "instances", topics.QP_SOLUTION: "solutions",
          topics.PLANT_STATE: "states", topics.PLANT_CONTROL: "inputs", topics.ATTACK_ESTIMATE: "estimates",
          topics.SEPARATE_HANDSHAKE: "handshakes"}


@dataclass(frozen=True)
class Recovery:
    """What :func:`recover_bag` salvaged from a bag whose writer never closed it."""

    source: Path
    bag: Path
    messages: dict[str, int]
    file_bytes: int
    readable_bytes: int  # offset of the end of the last complete record
    lost_bytes: int  # the unfinished tail (the chunk the writer still held in memory, and beyond)
    last_timestamp_ns: int | None


def needs_recovery(path: Path | str) -> bool:
    """True for a bag directory with an MCAP file but no ``metadata.yaml`` (a killed writer)."""
    path = Path(path)
    return path.is_dir() and not (path / "metadata.yaml").exists() and any(path.glob("*.mcap"))


def recover_bag(path: Path | str, out: Path | str) -> Recovery:
    """Rewrite the complete records of an unclosed MCAP bag as a proper bag at ``out``.

    A writer killed with SIGKILL leaves the MCAP file without its summary and footer and without
    ``metadata.yaml``; the chunks it finished are intact. They are read sequentially with the
    ``mcap`` library's stream reader up to the first incomplete record, and written again with
    :class:`SessionBagWriter`. The returned :class:`Recovery` says exactly how many messages per
    topic survived and how many bytes at the end of the file were lost.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    path, out = Path(path), Path(out)
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no MCAP file to recover")
    source = files[0]
    size = source.stat().st_size
    channels: dict[int, str] = {}
    counts: Counter[str] = Counter()
    last_t: int | None = None
    writer = SessionBagWriter(out)
    readable = 0
    try:
        with source.open("rb") as f:
            reader = StreamReader(f, skip_magic=False)
            try:
                for record in reader.records:
                    if isinstance(record, Channel):
                        channels[record.id] = record.topic
                    elif isinstance(record, Message) and channels.get(record.channel_id) in writer.topics:
                        topic = channels[record.channel_id]
                        writer.write(topic, record.log_time, record.data)
                        counts[topic] += 1
                        last_t = record.log_time
                    readable = f.tell()
            except (McapError, EOFError, ValueError, struct_error):
                pass  # the unfinished tail
    finally:
        writer.close()
    return Recovery(source=source, bag=out, messages=dict(counts), file_bytes=size, readable_bytes=readable,
                    lost_bytes=size - readable, last_timestamp_ns=last_t)


def read_session(path: Path | str) -> SessionData:
    """Decode a session bag with the definitions embedded in it (``AnyReader``)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if needs_recovery(path):
        raise BagError(f"{path}: the bag was not closed (no metadata.yaml); recover it with recover_bag() "
                       "(mpc-privacy analyze does so automatically)")
    data = SessionData()
    try:
        with AnyReader([path]) as reader:
            counts: Counter[str] = Counter()
            for conn, _t, raw in reader.messages(connections=reader.connections):
                msg = reader.deserialize(raw, conn.msgtype)
                counts[conn.topic] += 1
                _collect(data, conn.topic, msg)
            data.counts = dict(counts)
    except BagError:
        raise
    except Exception as exc:  # rosbags raises several unrelated types for damaged files
        raise BagError(f"{path}: cannot read the bag ({type(exc).__name__}: {exc})") from None
    return data


def _collect(data: SessionData, topic: str, msg: Any) -> None:
    data.order.append((topic, len(getattr(data, _LISTS.get(topic, "estimates")))))
    if topic == topics.QP_STRUCTURE:
        data.structures.append(structure_view(msg))
    elif topic == topics.QP_INSTANCE:
        data.instances.append(instance_view(msg))
    elif topic == topics.QP_SOLUTION:
        data.solutions.append(solution_view(msg))
    elif topic == topics.PLANT_STATE:
        data.states.append({"step": int(msg.step), "x": _arr(msg.x), "y": _arr(msg.y)})
    elif topic == topics.PLANT_CONTROL:
        data.inputs.append({"step": int(msg.step), "u": _arr(msg.u), "source": int(msg.source)})
    elif topic == topics.SEPARATE_HANDSHAKE:
        data.handshakes.append(handshake_view(msg))
    elif topic == topics.ATTACK_ESTIMATE:
        data.estimates.append({"attack": msg.attack, "instances_used": int(msg.instances_used),
                               "eig": _arr(msg.eig_real) + 1j * _arr(msg.eig_imag),
                               "eig_rel_error": float(msg.eig_rel_error)})
