"""The ``recorder`` node: every session topic into a rosbag2 bag (MCAP) written with rosbags.

Subscriptions are raw (the CDR bytes are written as received, no decode/encode) and use each
topic's own durability, transient_local for the structure topics, so a recorder started late still
records the structure of the current key epoch. The bag is closed cleanly on shutdown (SIGINT or
SIGTERM, through :meth:`close`).

No message of a matched topic is lost while the recorder runs (issue 12):

* the subscriptions keep every sample (:func:`~mpc_privacy_cloud.ros.topics.recorder_qos`, KEEP_ALL):
  with the stream profile's keep-last-100 the DDS reader cache replaced the oldest samples
  whenever the executor fell more than 100 messages behind, which is where the missing
  ``/plant/state`` messages went (a 2,000-message burst left 364–553 in the bag);
* a subscription callback only stamps the message and puts it on a queue; a writer thread of
  its own writes the MCAP file, so a slow disk or a large structure message never stalls the
  executor (the queue is unbounded; its high-water mark is logged when the bag closes);
* on shutdown, what DDS has already delivered and the executor has not taken yet is taken and
  written before the bag is closed.

Limits: ``max_bag_size`` (bytes of message records, see :data:`MCAP_RECORD_OVERHEAD`) and
``max_duration`` (seconds from the first recorded message); on reaching one the recorder
closes the bag cleanly, logs it once, stops recording and the process exits (code 0). An
existing ``bag_path`` is never overwritten: one ERROR line naming it, exit code 2.

Start-up: once every subscription on :data:`~mpc_privacy_cloud.ros.topics.START_TOPICS` has
matched a publisher (and every publisher the graph knows), the recorder publishes ``True`` on
``/recorder/ready`` (latched); a plant started with ``wait_for_recorder`` waits for it.

Sides (issue 14, parameter ``side``): ``plant`` records the private loop on the plant domain
(:data:`PLANT_SIDE_TOPICS`: the ground truth), ``cloud`` exactly what the cloud sees on the cloud
domain (:data:`CLOUD_SIDE_TOPICS`: the eavesdropper's evidence), ``all`` every session topic (one
domain, the layout before issue 14). A cloud-side recorder publishes no ``/recorder/ready`` (only
the cloud topics exist on the cloud domain; the plant waits for the plant-side recorder).
"""

from __future__ import annotations

import importlib
import queue
import sys
import threading
from collections import Counter
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any

from rclpy.exceptions import InvalidHandle
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from std_msgs.msg import Bool

from mpc_privacy_attack.bag import BagError, SessionBagWriter
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.main import guarded, run_node
from mpc_privacy_cloud.ros.params import ParameterError, ParameterSet, absent_path, non_negative, one_of

#: Bytes an MCAP file spends on one message besides its payload: the message record's opcode,
#: length, channel id, sequence, log and publish times (1 + 8 + 2 + 4 + 8 + 8 = 31) and its
#: entry in the chunk's message index (16). ``max_bag_size`` counts payload + this per message.
MCAP_RECORD_OVERHEAD = 47
#: Period of the node's timer (readiness, duration limit, writer-thread errors), seconds.
TICK_SECONDS = 0.1
#: At most this many messages are taken from the subscriptions when the bag closes.
MAX_DRAIN = 100_000
#: What the plant-side recorder records: the private loop (states and inputs), the ground truth.
PLANT_SIDE_TOPICS = (topics.PLANT_STATE, topics.PLANT_CONTROL)
#: What the cloud-side recorder records: everything on the cloud domain a session publishes
#: (the cloud topics, and the estimates of an eavesdropper there).
CLOUD_SIDE_TOPICS = (*topics.CLOUD_TOPICS, topics.ATTACK_ESTIMATE)
#: The recorder's ``side`` parameter: the topics of each side.
SIDES: dict[str, tuple[str, ...]] = {"all": tuple(topics.SESSION_TOPICS), "plant": PLANT_SIDE_TOPICS,
                                     "cloud": CLOUD_SIDE_TOPICS}


def message_class(msgtype: str) -> Any:
    """The Python class of ``package/msg/Type``."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


class RecorderNode(Node):
    """Records the session topics to ``bag_path`` (parameter ``bag_path``; '' = ./runs/bag-<time>)."""

    def __init__(self, name: str = "recorder", *, bag_path: Path | str | None = None, side: str | None = None,
                 **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self.params = ParameterSet(self, {
            "bag_path": ("", "output bag directory ('' = runs/bag-<timestamp>); with side plant or cloud the "
                             "session's bag directory, written to <bag_path>/<side>; never overwritten", None),
            "max_bag_size": (1 << 30, "stop recording before the bag's message records exceed this many "
                                      "bytes (0 = no limit)", non_negative),
            "max_duration": (0.0, "stop recording this many seconds after the first recorded message "
                                  "(0 = no limit)", non_negative),
            "side": ("all", "what to record: plant (states, inputs: the ground truth, plant domain), cloud "
                            "(what the cloud sees, cloud domain) or all (one domain)", one_of(*SIDES)),
        })
        self.side = side or self.params["side"]
        if self.side not in SIDES:
            raise ParameterError("side", self.side, "one of " + ", ".join(map(repr, SIDES)), node_name=self.get_name())
        path = Path(bag_path or self.params["bag_path"] or f"runs/bag-{datetime.now():%Y%m%d-%H%M%S}")
        if self.side != "all":  # the two recorders of a session share its bag directory (issue 14)
            path = path / self.side
        rule = absent_path()
        if rule(str(path)):  # an existing bag is never overwritten
            raise ParameterError("bag_path", str(path), rule.allowed, node_name=self.get_name())
        try:
            self.writer = SessionBagWriter(path, topic_types={t: topics.SESSION_TOPICS[t] for t in SIDES[self.side]})
        except (BagError, OSError) as exc:  # e.g. the default runs/bag-<time> of another recorder
            raise ParameterError("bag_path", str(path), f"'' or a path that does not exist yet and can be "
                                 f"created ({exc})", node_name=self.get_name()) from None
        self.path = path
        self.max_bag_size = int(self.params["max_bag_size"])
        self.max_duration_ns = int(float(self.params["max_duration"]) * 1e9)
        self._duration_text = f"max_duration = {self.params['max_duration']:g} s"
        self.finished = False  # set once a limit stopped the recording: run_node then exits
        self.limit_reason: str | None = None  # what stopped the recording, if a limit did
        self.record_bytes = 0  # payload + MCAP_RECORD_OVERHEAD of every message written
        self.discarded = 0  # messages received after a limit was reached (not recorded)
        self.drained = 0  # messages taken from the subscriptions at close
        self.queue_high_water = 0
        self.write_errors: Counter[str] = Counter()  # exceptions of the writer thread, by type
        self._reported_errors = 0
        self._first_ns: int | None = None
        self._queued = 0
        self._written = 0
        self._queue: queue.SimpleQueue[tuple[str, int, bytes] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write_loop, name="bag-writer", daemon=True)
        self._thread.start()
        self._subs = [
            self.create_subscription(message_class(msgtype), topic,
                                     guarded(self, topic, partial(self._on_message, topic)),
                                     topics.recorder_qos(topic), raw=True)
            for topic, msgtype in topics.SESSION_TOPICS.items() if topic in SIDES[self.side]]
        self._by_topic = {sub.topic_name: sub for sub in self._subs}
        self._ready_msg = Bool
        # The plant waits for /recorder/ready on its own domain; on the cloud domain no status topic exists.
        self._ready_pub = (None if self.side == "cloud"
                           else self.create_publisher(Bool, topics.RECORDER_READY, topics.status_qos()))
        self.ready = False
        self._timer = self.create_timer(TICK_SECONDS, self._tick)
        limits = [f"{self.max_bag_size} bytes" if self.max_bag_size else "",
                  f"{self.params['max_duration']:g} s" if self.max_duration_ns else ""]
        limit_text = " or ".join(t for t in limits if t) or "no limit"
        self.get_logger().info(f"recorder node up: writing {path} ({limit_text})")

    # -- executor thread ---------------------------------------------------------------
    def _on_message(self, topic: str, data: bytes) -> None:
        """Stamp a received message and hand it to the writer thread (nothing else on the executor)."""
        self._queue.put((topic, self.get_clock().now().nanoseconds, data))
        self._queued += 1
        self.queue_high_water = max(self.queue_high_water, self._queued - self._written)

    def _matched_all(self) -> bool:
        return all(topics.peers_matched(self, self._by_topic[t], t, publisher=False)
                   for t in topics.START_TOPICS if t in self._by_topic)

    def _tick(self) -> None:
        """Report readiness once, enforce the duration limit while idle, report writer-thread errors."""
        if not self.ready and self._subs and self._matched_all():
            self.ready = True
            if self._ready_pub is not None:
                self._ready_pub.publish(self._ready_msg(data=True))
            self.get_logger().info("recorder ready: every session publisher matched")
        errors = sum(self.write_errors.values())
        if errors > self._reported_errors:
            self._reported_errors = errors
            self.get_logger().error(f"bag writer: {errors} messages not written ({dict(self.write_errors)})",
                                    throttle_duration_sec=2.0)
        first = self._first_ns
        if self.limit_reason is None and self.max_duration_ns and first is not None \
                and self.get_clock().now().nanoseconds - first > self.max_duration_ns:
            self.limit_reason = self._duration_text
        if self.limit_reason is not None and not self.finished:
            self._stop()

    def _stop(self) -> None:
        """A limit was reached: stop the subscriptions, finish the bag, say so once, let the process end."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        self._finish_writer()
        self.finished = True
        self.get_logger().warning(
            f"bag limit reached ({self.limit_reason}): {self.path} closed with {sum(self.writer.counts.values())} "
            f"messages ({self.record_bytes} bytes of records); recording stopped")

    def _drain(self) -> None:
        """Take what DDS delivered and the executor has not taken yet (at close), and queue it."""
        for sub in self._subs:
            while self.drained < MAX_DRAIN:
                try:
                    with sub.handle:
                        taken = sub.handle.take_message(sub.msg_type, sub.raw)
                except (InvalidHandle, _rclpy.RCLError) as exc:
                    self.write_errors[f"drain {type(exc).__name__}"] += 1
                    break
                if taken is None:
                    break
                self._on_message(sub.topic_name, taken[0])
                self.drained += 1

    def _finish_writer(self) -> None:
        """Let the writer thread write everything queued, then close the bag."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self.writer.close()

    def close(self) -> None:
        """Write what is still pending and close the bag (idempotent)."""
        if getattr(self, "writer", None) is None or self.writer.closed:  # (no bag if the start was refused)
            return
        if self.context.ok():
            self._drain()
        self._finish_writer()
        extra = f", {self.discarded} after the limit not recorded" if self.discarded else ""
        text = (f"bag closed: {self.path}: {dict(self.writer.counts)} (queue high-water "
                f"{self.queue_high_water}, {self.drained} taken at close{extra})")
        if self.write_errors:
            text += f"; NOT written: {dict(self.write_errors)}"
        if self.context.ok():
            self.get_logger().info(text)
        else:  # after a signal the context is gone, and so is /rosout
            print(f"[recorder] {text}", file=sys.stderr)

    def destroy_node(self) -> None:
        """Close the bag first (also when the node is destroyed without :meth:`close`)."""
        self.close()
        super().destroy_node()

    # -- writer thread -----------------------------------------------------------------
    def _write_loop(self) -> None:
        """Write queued messages in arrival order until the sentinel; apply the limits per message.

        Once a limit is reached every later message is discarded (counted), so the bag holds
        exactly the prefix of the session received before the limit.
        """
        while True:
            item = self._queue.get()
            if item is None:
                return
            topic, stamp, data = item
            self._written += 1
            size = len(data) + MCAP_RECORD_OVERHEAD
            if self.limit_reason is None:
                if self.max_bag_size and self.record_bytes + size > self.max_bag_size:
                    self.limit_reason = f"max_bag_size = {self.max_bag_size} bytes"
                elif self.max_duration_ns and self._first_ns is not None \
                        and stamp - self._first_ns > self.max_duration_ns:
                    self.limit_reason = self._duration_text
            if self.limit_reason is not None:
                self.discarded += 1
                continue
            try:
                self.writer.write(topic, stamp, data)
            except Exception as exc:  # counted by type and reported by _tick and close(); the loop goes on
                self.write_errors[type(exc).__name__] += 1
                continue
            self.record_bytes += size
            if self._first_ns is None:
                self._first_ns = stamp


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_attack recorder``."""
    return run_node(RecorderNode, args)


if __name__ == "__main__":
    sys.exit(main())
