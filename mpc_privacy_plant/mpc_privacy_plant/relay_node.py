"""``relay``: the plant host's end of the encrypted cloud link (issue 14); never holds the key.

The cloud domain between the plant host and the cloud host runs over Fast DDS TCP + TLS
(:mod:`mpc_privacy_cloud.ros.transport`). That transport comes from Fast DDS's default XML
profile, which is read once per *process* and applies to every rclpy context in it (proved in
test/system/test_cloud_link_tls.py), so the proxy process, whose plant context must stay on
loopback, cannot carry it. The relay bridges instead:

* the **loop side** (this process): one node on a loopback-only domain, the proxy's cloud-facing
  domain (``--loop-domain``), on 127.0.0.1 only (:func:`mpc_privacy_cloud.ros.transport.loopback_profile_xml`;
  ``--loop-confinement rmw`` uses ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` instead, whose UDP
  transport listens on every interface);
* the **link side** (a child process it starts, with the link's profile in its environment and
  the discovery range ``SYSTEM_DEFAULT``): one node on the TLS cloud domain (``--link-domain``)
  whose only transport is the profile's TCP + TLS.

The two sides exchange the serialized messages of the cloud topics over a Unix socket pair
(``[topic index: u8][length: u32 LE][CDR bytes]``); nothing is deserialized, so the relay sees
no more than the cloud does. Uplink (proxy to cloud): ``/cloud/qp_structure`` and
``/cloud/separate_handshake`` (transient_local, so a cloud that joins late still gets the
structure of the current epoch) and ``/cloud/qp_instance``; downlink: ``/cloud/qp_solution``.

Readiness: the proxy counts a cloud as matched when one node both publishes solutions and
subscribes instances (``topics.cloud_matched``). The loop side creates its solution publisher
and instance subscription only after the link side has matched a real cloud (the same test on
the link domain: frame :data:`CLOUD_MATCHED`), so the proxy's readiness means a cloud is
reachable through the link, not merely that the relay runs.

The relay is the link's TLS *client*: it connects to the cloud host's listeners (initial peers of
its profile) and verifies each one's certificate against the project's CA (Fast DDS 2.14 verifies
the peer on the connecting side only; see the README's note on the link).
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mpc_privacy_cloud.ros.topics as topics
from mpc_privacy_cloud.ros.domains import LARGEST_VALID_DOMAIN
from mpc_privacy_cloud.ros.main import EXIT_BAD_PARAMETER, POLL_SECONDS, confine_discovery, handle_stop_signals
from mpc_privacy_cloud.ros.transport import (
    PROFILE_ENV_VARS,
    ProfileError,
    check_profile,
    cloud_link_env,
    guard_environment,
    loopback_env,
)

#: Topics the relay carries, proxy to cloud and cloud to proxy (their index is the frame's tag).
UPLINK = (topics.QP_STRUCTURE, topics.SEPARATE_HANDSHAKE, topics.QP_INSTANCE)
DOWNLINK = (topics.QP_SOLUTION,)
RELAYED = UPLINK + DOWNLINK
#: Frame tag from the link side: a cloud has matched the link side's endpoints.
CLOUD_MATCHED = 255
_HEADER = struct.Struct("<BI")
#: Largest frame accepted (a QP structure of a long horizon is a few MB at most).
MAX_FRAME = 256 * 1024 * 1024


def _msg_class(topic: str) -> Any:
    package, _, name = topics.SESSION_TOPICS[topic].partition("/msg/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


class FrameChannel:
    """Length-prefixed frames over a connected stream socket (one writer thread, one reader thread)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._lock = threading.Lock()
        self.sent = 0
        self.received = 0

    def send(self, tag: int, payload: bytes) -> None:
        """Send one frame; raises :class:`OSError` once the other side is gone."""
        with self._lock:
            self.sock.sendall(_HEADER.pack(tag, len(payload)) + payload)
            self.sent += 1

    def _read_exact(self, n: int) -> bytes | None:
        chunks, got = [], 0
        while got < n:
            chunk = self.sock.recv(min(n - got, 1 << 20))
            if not chunk:
                return None
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def receive(self) -> tuple[int, bytes] | None:
        """The next frame, or None at end of stream (the other side closed)."""
        header = self._read_exact(_HEADER.size)
        if header is None:
            return None
        tag, length = _HEADER.unpack(header)
        if length > MAX_FRAME:
            raise ValueError(f"frame of {length} bytes: larger than {MAX_FRAME}")
        payload = self._read_exact(length) if length else b""
        if payload is None:
            return None
        self.received += 1
        return tag, payload


class RelaySide:
    """One side's node: raw subscriptions that forward, publishers that replay what arrives.

    ``outgoing`` are the topics read on this side and sent to the other, ``incoming`` the topics
    published here. ``gate_incoming`` defers the endpoints of :data:`DOWNLINK` publishing and
    of ``/cloud/qp_instance`` reading until :meth:`open_gate` (the loop side, see the module
    docstring).
    """

    def __init__(self, node: Any, channel: FrameChannel, outgoing: tuple[str, ...], incoming: tuple[str, ...],
                 *, gated: frozenset[str] = frozenset()) -> None:
        self.node = node
        self.channel = channel
        self.outgoing, self.incoming, self.gated = outgoing, incoming, gated
        self.publishers: dict[str, Any] = {}
        self.subscriptions: dict[str, Any] = {}
        self.forward_errors = 0  # frames that could not be sent (the other side gone): counted
        self.gate_open = threading.Event()
        for topic in outgoing:
            if topic not in gated:
                self._subscribe(topic)
        for topic in incoming:
            if topic not in gated:
                self._advertise(topic)

    def _subscribe(self, topic: str) -> None:
        tag = RELAYED.index(topic)

        def forward(raw: bytes) -> None:
            try:
                self.channel.send(tag, raw)
            except OSError:
                self.forward_errors += 1

        self.subscriptions[topic] = self.node.create_subscription(
            _msg_class(topic), topic, forward, topics.qos_for(topic), raw=True)

    def _advertise(self, topic: str) -> None:
        self.publishers[topic] = self.node.create_publisher(_msg_class(topic), topic, topics.qos_for(topic))

    def open_gate(self) -> None:
        """Create the gated endpoints (once)."""
        if self.gate_open.is_set():
            return
        for topic in self.outgoing:
            if topic in self.gated:
                self._subscribe(topic)
        for topic in self.incoming:
            if topic in self.gated:
                self._advertise(topic)
        self.gate_open.set()

    def publish(self, tag: int, payload: bytes) -> None:
        """Publish a frame from the other side on its topic (serialized bytes, as received)."""
        topic = RELAYED[tag]
        pub = self.publishers.get(topic)
        if pub is None:
            raise KeyError(f"frame for {topic}, which this side does not publish (yet)")
        pub.publish(payload)

    def cloud_matched(self) -> bool:
        """Has a cloud (a node publishing solutions and reading instances) matched this side's endpoints?"""
        solution_sub = self.subscriptions.get(topics.QP_SOLUTION)
        instance_pub = self.publishers.get(topics.QP_INSTANCE)
        if solution_sub is None or instance_pub is None:
            return False
        structure_pubs = {t: self.publishers[t] for t in (topics.QP_STRUCTURE, topics.SEPARATE_HANDSHAKE)}
        return topics.cloud_matched(self.node, solution_sub=solution_sub, instance_pub=instance_pub,
                                    structure_pubs=structure_pubs)


def _reader(channel: FrameChannel, side: RelaySide, on_status: Callable[[], None], done: threading.Event,
            errors: list[str]) -> None:
    """Replay every frame from the other side until end of stream (then set ``done``)."""
    try:
        while (frame := channel.receive()) is not None:
            tag, payload = frame
            if tag == CLOUD_MATCHED:
                on_status()
            else:
                side.publish(tag, payload)
    except (OSError, ValueError, KeyError) as exc:  # counted and reported; the relay then stops
        errors.append(f"{type(exc).__name__}: {exc}")
    finally:
        done.set()


def _spin(node: Any, context: Any, stop: Callable[[], bool], done: threading.Event) -> None:
    from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415 -- rclpy only after main() installed the stop-signal handlers

    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        while not stop() and not done.is_set() and context.ok():
            executor.spin_once(timeout_sec=POLL_SECONDS)
    finally:
        executor.shutdown()


def run_side(side_name: str, domain: int, sock: socket.socket, stop: Callable[[], bool]) -> dict[str, Any]:
    """Run one side (``loop`` or ``link``) on ``domain`` until ``stop()`` or the other side closes.

    Returns counters: frames sent and received, forward errors, reader errors.
    """
    import rclpy  # noqa: PLC0415 -- rclpy only after main() installed the stop-signal handlers
    from rclpy.context import Context  # noqa: PLC0415 -- rclpy only after main() installed the stop-signal handlers
    from rclpy.signals import SignalHandlerOptions  # noqa: PLC0415 -- rclpy only after main() installed the stop-signal handlers

    context = Context()
    rclpy.init(context=context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    channel = FrameChannel(sock)
    done = threading.Event()
    errors: list[str] = []
    from rclpy.node import Node  # noqa: PLC0415 -- rclpy only after main() installed the stop-signal handlers

    node = Node(f"cloud_link_relay_{side_name}", context=context)
    try:
        if side_name == "loop":
            side = RelaySide(node, channel, UPLINK, DOWNLINK,
                             gated=frozenset({topics.QP_INSTANCE, topics.QP_SOLUTION}))
            matched = threading.Event()
            node.create_timer(0.02, lambda: side.open_gate() if matched.is_set() else None)
            on_status: Callable[[], None] = matched.set
        else:
            side = RelaySide(node, channel, DOWNLINK, UPLINK)
            reported = threading.Event()

            def report() -> None:
                if not reported.is_set() and side.cloud_matched():
                    reported.set()
                    try:
                        channel.send(CLOUD_MATCHED, b"")
                    except OSError:
                        side.forward_errors += 1
                    node.get_logger().info("a cloud matched the link")

            node.create_timer(0.05, report)
            on_status = lambda: None  # noqa: E731 (the link side gets no status frame)
        thread = threading.Thread(target=_reader, args=(channel, side, on_status, done, errors), daemon=True)
        thread.start()
        node.get_logger().info(f"relay {side_name} side up on domain {domain}")
        _spin(node, context, stop, done)
        return {"sent": channel.sent, "received": channel.received, "forward_errors": side.forward_errors,
                "reader_errors": errors}
    finally:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass  # already closed by the other side: nothing to count
        node.destroy_node()
        rclpy.shutdown(context=context)


def build_parser() -> argparse.ArgumentParser:
    """The relay's flags."""
    p = argparse.ArgumentParser(prog="relay", description=__doc__.split("\n\n")[0])
    p.add_argument("--loop-domain", type=int, help="the proxy's cloud-facing domain (loopback only)")
    p.add_argument("--link-domain", type=int, help="the TLS cloud domain (the cloud host's domain id)")
    p.add_argument("--link-profile", type=Path,
                   help="the link's Fast DDS XML profile (mpc_privacy_cloud.ros.transport, TLS client)")
    p.add_argument("--loop-confinement", choices=("profile", "rmw"), default="profile",
                   help="profile (default): the loop side's participant on 127.0.0.1 only (a loopback Fast DDS "
                        "profile); rmw: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, whose UDP listens on every "
                        "interface (reachable by a remote peer that names this host as a static peer)")
    p.add_argument("--side", choices=("loop", "link"), default="loop", help=argparse.SUPPRESS)
    p.add_argument("--fd", type=int, default=-1, help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point: the loop side, which starts the link side as a child process."""
    if argv is None:
        from rclpy.utilities import remove_ros_args  # noqa: PLC0415 -- rclpy only after main() installed the stop-signal handlers

        argv = remove_ros_args(sys.argv)[1:]  # launch_ros appends --ros-args ...
    args = build_parser().parse_args(argv)
    request = handle_stop_signals()
    if args.side == "link":  # the child: environment already set by the parent
        sock = socket.socket(fileno=args.fd)
        try:  # Fast DDS would run with its defaults (UDP multicast) on a bad profile: never start then
            guard_environment()
        except ProfileError as exc:
            print(f"relay link side: {exc}", file=sys.stderr)
            sock.close()
            return EXIT_BAD_PARAMETER
        counts = run_side("link", args.link_domain, sock, lambda: request.requested)
        print(f"relay link side: {counts}", file=sys.stderr)
        return 0 if not counts["reader_errors"] else 1
    try:
        for name in ("loop_domain", "link_domain"):
            if getattr(args, name) is None:
                raise ValueError(f"--{name.replace('_', '-')} is required")
            if not 0 <= getattr(args, name) <= LARGEST_VALID_DOMAIN:
                raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)}: not in 0-{LARGEST_VALID_DOMAIN}")
        if args.loop_domain == args.link_domain:
            raise ValueError("--loop-domain and --link-domain must differ")
        if args.link_profile is None or not args.link_profile.is_file():
            raise ValueError(f"--link-profile {args.link_profile}: no such file")
        check_profile(args.link_profile, require_tls=os.environ.get("MPC_PRIVACY_LINK_PLAIN") != "1")
    except ValueError as exc:  # ProfileError too
        print(f"relay: {exc}", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    link_env = cloud_link_env(args.link_profile)  # before this process's own variables change
    os.environ.pop("ROS_STATIC_PEERS", None)  # the loop side is loopback only, whatever the caller set
    scratch = Path(tempfile.mkdtemp(prefix="mpc-privacy-relay-"))
    if args.loop_confinement == "profile":
        os.environ.update(loopback_env(scratch / "loopback.xml", {}))
    else:
        for var in PROFILE_ENV_VARS:
            os.environ.pop(var, None)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    confine_discovery()
    ours, theirs = socket.socketpair()
    child = subprocess.Popen(
        [sys.executable, "-m", "mpc_privacy_plant.relay_node", "--side", "link", "--link-domain",
         str(args.link_domain), "--fd", str(theirs.fileno())],
        pass_fds=(theirs.fileno(),), env=link_env)
    theirs.close()
    try:
        counts = run_side("loop", args.loop_domain, ours, lambda: request.requested or child.poll() is not None)
        print(f"relay loop side: {counts}", file=sys.stderr)
    finally:
        ours.close()
        try:
            code = child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.terminate()
            code = child.wait(timeout=10)
        shutil.rmtree(scratch, ignore_errors=True)
    return 0 if code == 0 and not counts["reader_errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
