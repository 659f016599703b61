"""rosbag2 recordings of a session with ``rosbags`` (MCAP, message definitions embedded).

:class:`SessionBagWriter` writes raw CDR bytes as they come off the wire; :func:`read_session`
decodes a bag back into the arrays of what the cloud saw (structure, instances, solutions) and
what the plant did (states, inputs), using only the definitions embedded in the bag
(``AnyReader``). A message that cannot be decoded or is malformed (NaN/Inf, wrong lengths, a
matrix whose rows × cols disagrees with its data, a foreign type on a session topic) is left out
and counted by topic and reason (:attr:`SessionData.skipped`); a missing bag, or one that cannot
be read at all (truncated or corrupt file), raises :class:`BagError` naming the problem.

A two-domain session (issue 14) records into a *session bag directory* holding two bags,
``plant/`` (the plant-side recorder: states and inputs, the ground truth) and ``cloud/`` (the
cloud-side recorder: exactly what the cloud saw). Every reader here takes such a directory, one
bag, or a list of bags (:func:`bag_parts`), and merges them in time order.
No rclpy import.
"""

from __future__ import annotations

import shutil
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from struct import error as struct_error
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from mpc_privacy_attack.errors import BagError  # defined with the project's other errors
from mpc_privacy_cloud.protocol import CloudAnswer, CloudView, QPInstance, QPStructure, SeparateHandshake
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.msg_convert import (
    MessageError,
    answer_from_msg,
    handshake_from_msg,
    instance_from_msg,
    structure_from_msg,
    vector_from_msg,
)

__all__ = ["SIDE_BAGS", "BagError", "Recovery", "SessionBagWriter", "SessionData", "bag_parts", "read_session",
           "recover_bag", "session_typestore"]

#: The bags of a two-domain session's bag directory, by side (issue 14).
SIDE_BAGS = ("plant", "cloud")


def _is_bag(path: Path) -> bool:
    return path.is_dir() and ((path / "metadata.yaml").exists() or any(path.glob("*.mcap")))


def bag_parts(path: Path | str | Sequence[Path | str]) -> list[Path]:
    """The bags behind ``path``: a bag itself, the ``plant/`` and ``cloud/`` bags of a session bag
    directory (those that exist), or every such part of a list of paths, in that order."""
    if not isinstance(path, str | Path):
        return [part for p in path for part in bag_parts(p)]
    path = Path(path)
    if _is_bag(path):
        return [path]
    sides = [path / side for side in SIDE_BAGS if _is_bag(path / side)]
    return sides or [path]


def _msg_dir() -> Path:
    """The installed ``.msg`` files of mpc_privacy_msgs (share/mpc_privacy_msgs/msg)."""
    from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415 -- ament_index_python only where the installed .msg files are needed (bags read offline without ROS)

    return Path(get_package_share_directory("mpc_privacy_msgs")) / "msg"


def session_typestore() -> Any:
    """A Jazzy typestore with the mpc_privacy_msgs types registered from their ``.msg`` files."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for path in sorted(_msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"mpc_privacy_msgs/msg/{path.stem}"))
    store.register(types)
    return store


def _qos(latched: bool) -> Any:
    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, 1 if latched else 100, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)


class SessionBagWriter:
    """Write every session topic to an MCAP rosbag2 bag at ``path`` (which must not exist)."""

    def __init__(self, path: Path | str, *, topic_types: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path} exists already; a bag is never overwritten")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        store = self._store = session_typestore()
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

    def write(self, topic: str, timestamp_ns: int, data: bytes | memoryview, *, msgtype: str | None = None) -> None:
        """Append one serialised (CDR) message of ``topic``.

        ``msgtype`` (``package/msg/Type``) records a message of another type than the topic's
        session type on a connection of its own (what ``ros2 bag record`` does when two
        publishers disagree); the type must be in the Jazzy typestore or mpc_privacy_msgs.
        """
        if self.closed:
            return
        key = topic if msgtype is None or msgtype == (topics.SESSION_TOPICS.get(topic)) else f"{topic}#{msgtype}"
        if key not in self._connections:
            if msgtype is None:
                raise BagError(f"{topic}: not a topic of this bag")
            self._connections[key] = self._writer.add_connection(
                topic, msgtype, typestore=self._store,
                offered_qos_profiles=[_qos(topic in topics.LATCHED_TOPICS)])
        self._writer.write(self._connections[key], int(timestamp_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the bag (writes metadata.yaml); safe to call twice."""
        if not self.closed:
            self.closed = True
            self._writer.close()


@dataclass
class SessionData:
    """What a recorded session holds (per topic in arrival order): what the cloud saw and answered as
    the protocol's dataclasses (:mod:`mpc_privacy_cloud.protocol`), the plant side as arrays."""

    counts: dict[str, int] = field(default_factory=dict)
    structures: list[QPStructure] = field(default_factory=list)
    instances: list[QPInstance] = field(default_factory=list)  # separate form: x̃_k in x0
    solutions: list[CloudAnswer] = field(default_factory=list)
    states: list[dict[str, Any]] = field(default_factory=list)  # step, x, y
    inputs: list[dict[str, Any]] = field(default_factory=list)  # step, u, source
    estimates: list[dict[str, Any]] = field(default_factory=list)  # attack, instances_used, eig, status
    handshakes: list[SeparateHandshake] = field(default_factory=list)
    #: (topic, index into that topic's list) in arrival order, to replay the session as it happened
    order: list[tuple[str, int]] = field(default_factory=list)
    #: messages left out, {topic: {reason: count}} (see :func:`read_session`)
    skipped: dict[str, dict[str, int]] = field(default_factory=dict)

    def skip(self, topic: str, reason: str) -> None:
        """Count one message of ``topic`` left out for ``reason``."""
        per_topic = self.skipped.setdefault(topic, {})
        per_topic[reason] = per_topic.get(reason, 0) + 1

    @property
    def skipped_total(self) -> int:
        """How many messages were left out, over all topics and reasons."""
        return sum(sum(r.values()) for r in self.skipped.values())

    def cloud_stream(self) -> list[tuple[str, CloudView]]:
        """What the cloud received and sent, in recorded order: (topic, protocol object) pairs."""
        lists: dict[str, Sequence[CloudView]] = {
            topics.QP_STRUCTURE: self.structures, topics.QP_INSTANCE: self.instances,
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


def needs_recovery(path: Path | str | Sequence[Path | str]) -> bool:
    """True for a bag directory with an MCAP file but no ``metadata.yaml`` (a killed writer), or a
    session bag directory / list with such a part (:func:`bag_parts`)."""
    return any(p.is_dir() and not (p / "metadata.yaml").exists() and any(p.glob("*.mcap")) for p in bag_parts(path))


def recover_bag(path: Path | str, out: Path | str) -> Recovery:
    """Rewrite the complete records of an unclosed MCAP bag as a proper bag at ``out``.

    A writer killed with SIGKILL leaves the MCAP file without its summary and footer and without
    ``metadata.yaml``; the chunks it finished are intact. They are read sequentially with the
    ``mcap`` library's stream reader up to the first incomplete record, and written again with
    :class:`SessionBagWriter`. The returned :class:`Recovery` says exactly how many messages per
    topic survived and how many bytes at the end of the file were lost.
    """
    path, out = Path(path), Path(out)
    parts = bag_parts(path)
    if parts != [path]:  # a session bag directory: each side into out/<side>, the figures added up
        done = [recover_bag(p, out / p.name) if needs_recovery(p) else _copy_bag(p, out / p.name) for p in parts]
        messages: Counter[str] = Counter()
        for r in done:
            messages.update(r.messages)
        stamps = [r.last_timestamp_ns for r in done if r.last_timestamp_ns is not None]
        return Recovery(source=path, bag=out, messages=dict(messages), file_bytes=sum(r.file_bytes for r in done),
                        readable_bytes=sum(r.readable_bytes for r in done), lost_bytes=sum(r.lost_bytes for r in done),
                        last_timestamp_ns=max(stamps) if stamps else None)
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


def _copy_bag(path: Path, out: Path) -> Recovery:
    """A closed part of a session bag directory, copied as it is (nothing lost) next to recovered ones."""
    shutil.copytree(path, out)
    size = sum(f.stat().st_size for f in path.glob("*.mcap"))
    return Recovery(source=path, bag=out, messages={}, file_bytes=size, readable_bytes=size, lost_bytes=0,
                    last_timestamp_ns=None)


#: One recorded message as read: a protocol object (cloud topics) or a dict of arrays (plant side, estimates).
Record = CloudView | dict[str, Any]

#: Why a message was left out of the analysis (the prefix of every reason of that kind).
UNDECODABLE = "undecodable CDR"
UNEXPECTED_TYPE = "unexpected type"
NOT_A_SESSION_TOPIC = "not a session topic"


def read_session(path: Path | str | Sequence[Path | str]) -> SessionData:
    """Decode a session bag with the definitions embedded in it (``AnyReader``).

    ``path`` is one bag, a two-domain session's bag directory (its ``plant/`` and ``cloud/`` bags),
    or a list of bags (e.g. the cloud-side bag and the plant-side bag, recorded on two hosts):
    their messages are merged in recorded-time order (:func:`bag_parts`).

    A bag is evidence: every message that can be decoded and is well formed is kept, in arrival
    order; every other one is left out and counted in :attr:`SessionData.skipped` by topic and
    reason (undecodable CDR, a type the topic does not carry, NaN/Inf, a matrix whose
    ``rows × cols`` disagrees with its data, a vector whose length disagrees with the session's
    dimensions, see :func:`_view` and :func:`_consistent`). Only a bag that cannot be opened or
    read at all raises :class:`BagError`.
    """
    parts = bag_parts(path)
    for part in parts:
        if not part.exists():
            raise BagError(f"{part}: no such bag")
        if needs_recovery(part):
            raise BagError(f"{part}: the bag was not closed (no metadata.yaml); recover it with recover_bag() "
                           "(mpc-privacy analyze does so automatically)")
    named = " + ".join(map(str, parts))  # what the errors name
    data = SessionData()
    records: list[tuple[str, Record]] = []
    try:
        with AnyReader(parts) as reader:
            counts: Counter[str] = Counter()
            for conn, _t, raw in reader.messages(connections=reader.connections):
                counts[conn.topic] += 1
                view = _decode(data, reader, conn.topic, conn.msgtype, raw)
                if view is not None:
                    records.append((conn.topic, view))
            data.counts = dict(counts)
    except BagError:
        raise
    except Exception as exc:  # rosbags raises several unrelated types for damaged files
        raise BagError(f"{named}: cannot read the bag ({type(exc).__name__}: {exc})") from None
    for topic, view in _consistent(data, records):
        lst = getattr(data, _LISTS[topic])
        data.order.append((topic, len(lst)))
        lst.append(view)
    return data


def _decode(data: SessionData, reader: Any, topic: str, msgtype: str, raw: bytes) -> Record | None:
    """The validated content of one recorded message, or ``None`` (then counted in ``data.skipped``)."""
    expected = topics.SESSION_TOPICS.get(topic)
    if expected is None:
        data.skip(topic, NOT_A_SESSION_TOPIC)
        return None
    if msgtype != expected:
        data.skip(topic, f"{UNEXPECTED_TYPE} {msgtype} (the topic carries {expected})")
        return None
    try:
        msg = reader.deserialize(raw, msgtype)
    except Exception as exc:  # truncated or garbled CDR: rosbags raises struct.error, IndexError, ...
        data.skip(topic, f"{UNDECODABLE} ({type(exc).__name__})")
        return None
    try:
        return _view(topic, msg)
    except (MessageError, ValueError, TypeError, AttributeError, OverflowError) as exc:
        data.skip(topic, str(exc) if isinstance(exc, MessageError) else f"{type(exc).__name__}: {exc}")
        return None


def _view(topic: str, msg: Any) -> Record:
    """What one decoded message of ``topic`` says: a protocol object for the cloud topics
    (converted by ``msg_convert``, the receivers' own checks), arrays for the plant side.

    The checks are the receivers': finite vectors (a constraint bound may be ±Inf), matrices whose
    ``rows × cols`` matches their data, a structure whose blocks fit together (H square of ``N·m``
    rows, G and F with as many columns, W and O with G's rows), a known answer status.

    Raises
    ------
    MessageError
        The message is malformed.
    """
    if topic == topics.PLANT_STATE:
        x, y = vector_from_msg(msg.x, "x"), vector_from_msg(msg.y, "y")
        if not x.size or not y.size:
            raise MessageError(f"x, y: empty ({x.size} and {y.size} entries)")
        return {"step": int(msg.step), "x": x, "y": y}
    if topic == topics.PLANT_CONTROL:
        u = vector_from_msg(msg.u, "u")
        if not u.size:
            raise MessageError("u: empty")
        return {"step": int(msg.step), "u": u, "source": int(msg.source)}
    if topic == topics.QP_STRUCTURE:
        return structure_from_msg(msg)
    if topic == topics.QP_INSTANCE:
        return instance_from_msg(msg)
    if topic == topics.QP_SOLUTION:
        return answer_from_msg(msg)
    if topic == topics.SEPARATE_HANDSHAKE:
        return handshake_from_msg(msg)
    if topic == topics.ATTACK_ESTIMATE:
        re, im = vector_from_msg(msg.eig_real, "eig_real"), vector_from_msg(msg.eig_imag, "eig_imag")
        if re.size != im.size:
            raise MessageError(f"eig_real, eig_imag: {re.size} and {im.size} entries")
        return {"attack": str(msg.attack), "instances_used": int(msg.instances_used), "eig": re + 1j * im,
                "eig_rel_error": float(msg.eig_rel_error), "status": int(getattr(msg, "status", 0))}
    raise MessageError(f"{topic}: {NOT_A_SESSION_TOPIC}")  # pragma: no cover (filtered in _decode)


def _mode(sizes: list[tuple[int, ...]]) -> tuple[int, ...] | None:
    """The most frequent entry (the first seen among equals), ``None`` for an empty list."""
    return Counter(sizes).most_common(1)[0][0] if sizes else None


def _consistent(data: SessionData, records: list[tuple[str, Record]]) -> list[tuple[str, Record]]:
    """The records whose dimensions agree with the session's, in order; the others are counted as skipped.

    A session has one state, output and input dimension: a state or input of another size (a
    foreign publisher) is skipped against the size most messages have. An instance or answer
    must fit a structure (or handshake) of its epoch when the bag holds one: ``f`` with ``N·m``
    entries (or, not sent, ``x0`` with the rows of a structure's ``F``), ``e`` with G̃'s rows (or,
    not sent, ``x0`` with the columns of its ``O``), ``ζ*`` (solved) with ``N·m`` (separate form:
    ``N·m̃``) entries.
    """
    by_topic: dict[str, list[Any]] = {}
    for topic, view in records:
        by_topic.setdefault(topic, []).append(view)
    state_size = _mode([(v["x"].size, v["y"].size) for v in by_topic.get(topics.PLANT_STATE, [])])
    input_size = _mode([(v["u"].size,) for v in by_topic.get(topics.PLANT_CONTROL, [])])
    dense: dict[int, list[QPStructure]] = {}  # epoch -> its structures
    for st in by_topic.get(topics.QP_STRUCTURE, []):
        dense.setdefault(st.epoch, []).append(st)
    separate: dict[int, set[tuple[int, int]]] = {}  # epoch -> {(ñ, N·m̃)}
    for hs in by_topic.get(topics.SEPARATE_HANDSHAKE, []):
        separate.setdefault(hs.epoch, set()).add((hs.n, hs.horizon * hs.m))

    def size(value: Any) -> int:
        return 0 if value is None else int(value.size)  # a field not sent has no entries

    def fits(st: QPStructure, inst: QPInstance) -> bool:
        """The instance carries what the structure needs (eq:comp_trans, or eq:LQ_merged with x0)."""
        x0 = size(inst.x0)
        f_ok = size(inst.f) == st.n_variables or (inst.f is None and st.F is not None and x0 == st.F.shape[0])
        e_ok = size(inst.e) == st.n_constraints or (inst.e is None and st.O is not None and x0 == st.O.shape[1])
        return f_ok and e_ok

    def problem(topic: str, v: Any) -> str | None:
        if topic == topics.PLANT_STATE and state_size is not None and (v["x"].size, v["y"].size) != state_size:
            return f"x, y: {v['x'].size} and {v['y'].size} entries, the session's states have {state_size[0]} " \
                   f"and {state_size[1]}"
        if topic == topics.PLANT_CONTROL and input_size is not None and (v["u"].size,) != input_size:
            return f"u: {v['u'].size} entries, the session's inputs have {input_size[0]}"
        if isinstance(v, QPInstance):
            epoch = v.epoch
            if epoch in dense and not any(fits(st, v) for st in dense[epoch]):
                return f"f, e: {size(v.f)} and {size(v.e)} entries, the structure of epoch {epoch} has " \
                       + " or ".join(f"{nv} and {c}" for nv, c in sorted({(st.n_variables, st.n_constraints)
                                                                          for st in dense[epoch]}))
            if epoch in separate and epoch not in dense and size(v.x0) not in {n for n, _ in separate[epoch]}:
                return f"x0: {size(v.x0)} entries, the handshake of epoch {epoch} has " \
                       + " or ".join(str(n) for n, _ in sorted(separate[epoch]))
        if isinstance(v, CloudAnswer) and v.ok:
            epoch, z = v.key_epoch, v.zeta.size
            if epoch in dense and z not in {st.n_variables for st in dense[epoch]}:
                return f"zeta: {z} entries, the structure of epoch {epoch} has " \
                       + " or ".join(str(nv) for nv in sorted({st.n_variables for st in dense[epoch]}))
            if epoch in separate and epoch not in dense and z not in {k for _, k in separate[epoch]}:
                return f"zeta: {z} entries, the handshake of epoch {epoch} has " \
                       + " or ".join(str(k) for _, k in sorted(separate[epoch]))
        return None

    kept = []
    for topic, view in records:
        reason = problem(topic, view)
        if reason is None:
            kept.append((topic, view))
        else:
            data.skip(topic, reason)
    return kept
