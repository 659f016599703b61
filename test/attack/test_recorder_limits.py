"""The recorder process: limits, refusal to overwrite, readiness, and no loss under a burst (issue 12).

Before the fix the recorder subscribed with the stream profile's keep-last-100 history and wrote
on the executor thread: a burst of 2,000 ``/plant/state`` messages left 364 of them in the bag
(the DDS reader cache replaced the oldest samples while the executor was behind), and the
publishers' own keep-last-100 lost more under load (a sample the shared-memory transport dropped
was overwritten before the reliable protocol could resend it). It had no size or duration limit.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
from conftest import TEST_DOMAIN_ID
from process_helpers import stop_process
from ros_helpers import spin_until

pytestmark = pytest.mark.ros


def _recorder(bag: Path, log: Path, *overrides: str) -> subprocess.Popen:
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix("mpc_privacy_attack")) / "lib" / "mpc_privacy_attack" / "recorder"
    cmd = [str(exe), "--ros-args", "-p", f"bag_path:={bag}"]
    for o in overrides:
        cmd += ["-p", o]
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(TEST_DOMAIN_ID))
    with log.open("wb") as out:
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def _state(k: int):
    from mpc_privacy_msgs.msg import PlantState

    msg = PlantState(step=k)
    msg.x = [float(k), 1.0, 2.0, 3.0]
    msg.y = [0.5, 0.25]
    return msg


def _control(k: int):
    from mpc_privacy_msgs.msg import ControlInput

    msg = ControlInput(step=k, source=ControlInput.SOURCE_MPC)
    msg.u = [0.1, -0.1]
    return msg


class _Publisher:
    """A test node publishing on session topics with the session's own QoS."""

    def __init__(self, ctx, names: tuple[str, ...]) -> None:
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from mpc_privacy_cloud.ros import topics
        from mpc_privacy_msgs.msg import ControlInput, PlantState

        types = {topics.PLANT_STATE: PlantState, topics.PLANT_CONTROL: ControlInput}
        self.node = Node("limits_publisher", context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.pubs = {t: self.node.create_publisher(types[t], t, topics.qos_for(t)) for t in names}

    def wait_matched(self, timeout: float = 60.0) -> bool:
        return spin_until(self.executor, lambda: all(p.get_subscription_count() > 0 for p in self.pubs.values()),
                          timeout=timeout)

    def all_acked(self, seconds: float = 30.0) -> bool:
        from rclpy.duration import Duration

        return all(p.wait_for_all_acked(Duration(seconds=seconds)) for p in self.pubs.values())

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def _stamps(bag: Path) -> dict[str, list[int]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[int]] = {}
    with AnyReader([bag]) as reader:
        for conn, t, _raw in reader.messages(connections=reader.connections):
            out.setdefault(conn.topic, []).append(int(t))
    return out


def test_a_burst_of_2000_messages_on_two_topics_is_recorded_whole(ros_context, tmp_path):
    from mpc_privacy_attack.bag import read_session
    from mpc_privacy_cloud.ros import topics

    bag, log = tmp_path / "bag", tmp_path / "recorder.log"
    proc = _recorder(bag, log)
    pub = _Publisher(ros_context, (topics.PLANT_STATE, topics.PLANT_CONTROL))
    try:
        assert pub.wait_matched(), log.read_text()
        # The publishers' matched count is their own (writer side): what they publish now reaches
        # the recorder. As fast as Python publishes, interleaved as the loop does, 2,000 of each.
        for k in range(2000):
            pub.pubs[topics.PLANT_STATE].publish(_state(k))
            pub.pubs[topics.PLANT_CONTROL].publish(_control(k))
        # Acknowledged = in the recorder's reader cache (a transport drop is resent first).
        assert pub.all_acked()
        code = stop_process(proc)
    finally:
        stop_process(proc)
        pub.close()
    text = log.read_text()
    assert code == 0, text
    data = read_session(bag)
    assert [s["step"] for s in data.states] == list(range(2000)), data.counts
    assert [u["step"] for u in data.inputs] == list(range(2000)), data.counts


def test_size_limit_closes_the_bag_at_the_limit_and_ends_the_process(ros_context, tmp_path):
    from rclpy.serialization import serialize_message

    from mpc_privacy_attack.bag import SessionBagWriter, read_session
    from mpc_privacy_attack.recorder_node import MCAP_RECORD_OVERHEAD
    from mpc_privacy_cloud.ros import topics

    limit = 20_000
    bag, log = tmp_path / "bag", tmp_path / "recorder.log"
    proc = _recorder(bag, log, f"max_bag_size:={limit}")
    pub = _Publisher(ros_context, (topics.PLANT_STATE,))
    try:
        assert pub.wait_matched(), log.read_text()
        for k in range(400):  # 400 × (92 + 47) bytes ≈ 56 kB: well past the limit
            pub.pubs[topics.PLANT_STATE].publish(_state(k))
        code = proc.wait(timeout=30)  # ends by itself
    finally:
        stop_process(proc)
        pub.close()
    text = log.read_text()
    assert code == 0, text
    assert text.count("bag limit reached") == 1 and "max_bag_size = 20000 bytes" in text, text
    record = len(serialize_message(_state(0))) + MCAP_RECORD_OVERHEAD
    steps = [s["step"] for s in read_session(bag).states]
    assert steps == list(range(limit // record))  # the prefix that fits, nothing after it
    # The file: those records, plus what an empty bag holds (header, the schemas, summary) and
    # one chunk's header and index (a few dozen bytes).
    empty = SessionBagWriter(tmp_path / "empty")
    empty.close()
    empty_size = sum(f.stat().st_size for f in (tmp_path / "empty").glob("*.mcap"))
    size = sum(f.stat().st_size for f in bag.glob("*.mcap"))
    assert size <= limit + empty_size + 256, (size, empty_size)


def test_duration_limit_closes_the_bag_after_max_duration(ros_context, tmp_path):
    from mpc_privacy_attack.bag import read_session
    from mpc_privacy_cloud.ros import topics

    bag, log = tmp_path / "bag", tmp_path / "recorder.log"
    proc = _recorder(bag, log, "max_duration:=1.0")
    pub = _Publisher(ros_context, (topics.PLANT_STATE,))
    try:
        assert pub.wait_matched(), log.read_text()
        began = time.monotonic()
        k = 0
        while proc.poll() is None and time.monotonic() - began < 20.0:
            pub.pubs[topics.PLANT_STATE].publish(_state(k))
            k += 1
            time.sleep(0.02)
        ended = time.monotonic() - began
        code = proc.wait(timeout=10)
    finally:
        stop_process(proc)
        pub.close()
    text = log.read_text()
    assert code == 0, text
    assert text.count("bag limit reached") == 1 and "max_duration = 1 s" in text, text
    # The recorder stops within its 0.1 s tick (plus process exit) of the limit, not at 20 s.
    assert 1.0 <= ended < 5.0, ended
    stamps = _stamps(bag)[topics.PLANT_STATE]
    assert (max(stamps) - min(stamps)) <= 1_000_000_000
    steps = [s["step"] for s in read_session(bag).states]
    assert steps == list(range(len(steps))) and len(steps) >= 20, steps  # a prefix, ~50 at 20 ms


def test_an_existing_bag_path_is_refused_with_one_error_line(tmp_path):
    bag, log = tmp_path / "bag", tmp_path / "recorder.log"
    bag.mkdir()
    (bag / "keep.txt").write_text("not to be overwritten")
    proc = _recorder(bag, log)
    code = proc.wait(timeout=60)
    text = log.read_text()
    assert code != 0, text
    errors = [line for line in text.splitlines() if "[ERROR]" in line]
    assert len(errors) == 1 and str(bag) in errors[0] and "bag_path" in errors[0], text
    assert "Traceback" not in text, text
    assert sorted(p.name for p in bag.iterdir()) == ["keep.txt"]
    assert (bag / "keep.txt").read_text() == "not to be overwritten"


def test_recorder_reports_ready_only_once_every_session_publisher_matched(ros_context, tmp_path):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Bool

    from mpc_privacy_attack.recorder_node import message_class
    from mpc_privacy_cloud.ros import topics

    bag, log = tmp_path / "bag", tmp_path / "recorder.log"
    node = Node("ready_watcher", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    seen: list[bool] = []
    status = node.create_subscription(Bool, topics.RECORDER_READY, lambda m: seen.append(bool(m.data)),
                                      topics.status_qos())
    proc = _recorder(bag, log)
    try:
        assert spin_until(executor, lambda: status.get_publisher_count() > 0, timeout=60.0), log.read_text()
        # Every start topic but the solutions has a publisher: not ready.
        pubs = [node.create_publisher(message_class(topics.SESSION_TOPICS[t]), t, topics.qos_for(t))
                for t in topics.START_TOPICS if t != topics.QP_SOLUTION]
        assert spin_until(executor, lambda: all(p.get_subscription_count() > 0 for p in pubs), timeout=60.0)
        spin_until(executor, lambda: bool(seen), timeout=2.0)
        assert seen == []
        pubs.append(node.create_publisher(message_class(topics.SESSION_TOPICS[topics.QP_SOLUTION]),
                                          topics.QP_SOLUTION, topics.stream_qos()))
        assert spin_until(executor, lambda: seen == [True], timeout=30.0), (seen, log.read_text())
        code = stop_process(proc)
    finally:
        stop_process(proc)
        executor.shutdown()
        node.destroy_node()
    assert code == 0
