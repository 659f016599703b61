"""The ``plant`` node: simulates the model file's plant and applies the inputs it receives.

Publishes ``/plant/state`` (x_k, y_k) and subscribes ``/plant/control``. Two modes:

* ``lockstep`` — publish x_k, wait for the input of step k or the ``deadline``, then advance
  (deterministic and as fast as the loop allows);
* ``realtime`` — a timer at Ts / ``time_scale`` advances with the input of step k if it arrived.

An input that is missing by the deadline, not finite, of the wrong size or outside the bounds is
never applied: the plant holds its safe input (:meth:`PlantSimulator.hold_input`) and counts it.

Start (issue 12): step 0 is published only when (``wait_for_peers``) the state publisher has
matched every subscriber the graph knows (at least the proxy, and a recorder with
``wait_for_recorder``), the control subscription has matched the proxy, the proxy reports on
``/proxy/ready`` that a cloud has matched it, a recorder (``wait_for_recorder``) reports on
``/recorder/ready`` that it has matched every session publisher, and all of this has held for
``start_settle`` seconds (DDS matches the two ends of a topic independently; the settle covers
the ends no node can observe, see :mod:`mpc_privacy_cloud.ros.topics`). After ``start_timeout``
seconds the plant starts anyway and says once, in a WARN line, what it did not get. The plant
exits after ``steps`` steps (``ros2 run``, ``ros2 launch``), 0 = run until shut down.

Memory (issue 17): the log of what the plant applied (:class:`PlantLog`) keeps the newest
``history`` steps (:class:`~mpc_privacy_plant.ring.BoundedList`); by default (``history = -1``) a
run of ``steps`` steps keeps them all (its summary needs them) and a run without end
(``steps = 0``) keeps :data:`DEFAULT_HISTORY`, so a plant that runs for days stays bounded.

The state message's ``float64[]`` fields are filled with ``array.array('d')`` built from the
bytes of the numpy vector (:func:`_wire`): rclpy's generated setter converts a numpy array
element by element, an ``array.array`` it takes as it is.
"""

from __future__ import annotations

import array
import math
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import Bool

from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.main import guarded, run_node
from mpc_privacy_cloud.ros.params import DYNAMIC, ParameterSet, in_range, non_negative, one_of, positive
from mpc_privacy_msgs.msg import ControlInput, PlantState
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.plant_sim import PlantSimulator
from mpc_privacy_plant.ring import TRIM_FRACTION, BoundedList

#: Steps a plant without an end (``steps = 0``) keeps in its log unless ``history`` says otherwise.
DEFAULT_HISTORY = 10_000


@dataclass
class PlantLog:
    """What the plant applied, for the session summary: the newest ``limit`` steps (0 = all) of
    each record, and the counts of the whole run.

    The records are :class:`~mpc_privacy_plant.ring.BoundedList` s trimmed *together* by
    :meth:`trim` (entry ``i`` of ``x``, ``y``, ``u``, ``source`` and ``latency`` is the same step,
    ``u.dropped + i``); ``x`` and ``y`` hold one entry more, the state after the last step.
    """

    limit: int = 0
    x: BoundedList[np.ndarray] = field(default_factory=BoundedList)
    y: BoundedList[np.ndarray] = field(default_factory=BoundedList)
    u: BoundedList[np.ndarray] = field(default_factory=BoundedList)
    source: BoundedList[int] = field(default_factory=BoundedList)
    latency: BoundedList[float] = field(default_factory=BoundedList)  # state published → input applied, seconds
    holds: int = 0
    rejected_inputs: int = 0

    @property
    def capacity(self) -> int | None:
        """Most steps of ``u`` ever held (``None``: unbounded); trimmed back to ``limit`` beyond it."""
        return self.limit + math.ceil(TRIM_FRACTION * self.limit) if self.limit else None

    def trim(self) -> None:
        """Drop the oldest steps of every record at once when ``u`` holds more than :attr:`capacity`."""
        cap = self.capacity
        if cap is None or len(self.u) <= cap:
            return
        excess = len(self.u) - self.limit
        for record in (self.x, self.y, self.u, self.source, self.latency):
            n = min(excess, len(record))
            del record[:n]
            record.dropped += n


def _wire(values: np.ndarray) -> array.array:
    """A ``float64[]`` field value: ``values`` as ``array.array('d')`` (a copy, made from its bytes)."""
    return array.array("d", np.ascontiguousarray(values, dtype=np.float64).reshape(-1).tobytes())


def history_limit(history: int, steps: int) -> int:
    """Steps a plant's log keeps (0 = all): ``history`` if it is ``>= 0``, else all of a run of
    ``steps > 0`` steps and :data:`DEFAULT_HISTORY` of a run without end (``steps = 0``)."""
    if history >= 0:
        return history
    return 0 if steps > 0 else DEFAULT_HISTORY


class PlantNode(Node):
    """Simulated LTI plant (eq:lin_sys with the scenario's input disturbance)."""

    def __init__(self, name: str = "plant", *, model=None, autostart: bool = True, **kwargs) -> None:
        super().__init__(name, **kwargs)
        self.params = ParameterSet(self, {
            "model_file": ("", "YAML model file ('' = the built-in quadruple tank)", None),
            "scenario": ("", "authors | paper ('' = the model file's own)", one_of("", "authors", "paper")),
            "mode": ("lockstep", "lockstep | realtime", one_of("lockstep", "realtime")),
            "deadline": (2.0, "lockstep: seconds to wait for the input of a step", positive, DYNAMIC),
            "time_scale": (1.0, "realtime: speed-up over the model's Ts", positive),
            "steps": (500, "stop after this many steps, then exit (0 = run until shut down)", non_negative, DYNAMIC),
            "wait_for_peers": (True, "start only once the proxy subscribes and publishes and reports a cloud "
                                     "(/proxy/ready)", None, DYNAMIC),
            "wait_for_recorder": (False, "also wait for a recorder's /recorder/ready before step 0", None, DYNAMIC),
            "start_timeout": (60.0, "seconds to wait for the start conditions; then step 0 anyway, with one "
                                    "WARN (0 = wait forever)", non_negative, DYNAMIC),
            "start_settle": (0.5, "seconds the start conditions must hold before step 0 (covers the matches "
                                  "no node can observe)", non_negative, DYNAMIC),
            "history": (-1, "steps of x, y, u kept in memory (0 = all; -1 = all of a finite run, "
                            f"{DEFAULT_HISTORY} without end)", in_range(-1)),
        })
        if model is None:
            model = load_model(self.params["model_file"] or None, scenario=self.params["scenario"] or None)
        self.model = model
        self.sim = PlantSimulator(model)
        self.log = PlantLog(limit=history_limit(int(self.params["history"]), int(self.params["steps"])))
        self._state_msg = PlantState
        self._source_hold = ControlInput.SOURCE_HOLD
        self._pub = self.create_publisher(PlantState, topics.PLANT_STATE, topics.stream_qos())
        self._sub = self.create_subscription(ControlInput, topics.PLANT_CONTROL,
                                             guarded(self, topics.PLANT_CONTROL, self._on_control),
                                             topics.stream_qos())
        self._inputs: dict[int, tuple[np.ndarray, int]] = {}
        self._published_at: float | None = None
        self._started = False
        self._may_start = autostart
        self._driven = False  # start() was called: the in-process driver vouches for discovery
        self.done = False
        self.finished = False  # run_node exits once this is true (after the last step)
        self._status: dict[str, bool] = {}  # latest /proxy/ready and /recorder/ready
        self._status_subs = [
            self.create_subscription(Bool, topic, partial(self._on_status, topic), topics.status_qos())
            for topic in (topics.PROXY_READY, topics.RECORDER_READY)]
        self._waiting_since: float | None = None  # first start attempt
        self._ready_since: float | None = None  # the start conditions hold continuously since
        self.start_blockers: list[str] = []  # what step 0 waited for at the last attempt
        mode = self.params["mode"]
        period = model.Ts / self.params["time_scale"] if mode == "realtime" else 0.005
        self._timer = self.create_timer(period, self._tick)
        self._start_timer = self.create_timer(0.02, self._try_start)
        self.get_logger().info(f"plant node up: {model.name}, n={model.n} m={model.m} p={model.p}, {mode}")

    # -- inputs ---------------------------------------------------------------------
    def _on_control(self, msg) -> None:
        step = int(msg.step)
        if step != self.sim.k or self.done:
            self.log.rejected_inputs += 1
            self.get_logger().warning(f"input for step {step} ignored (plant at step {self.sim.k})",
                                      throttle_duration_sec=2.0)
            return
        u, reason = self.sim.admissible(msg.u)
        if u is None:
            self.log.rejected_inputs += 1
            self.get_logger().warning(f"input for step {step} refused: {reason}", throttle_duration_sec=2.0)
            return
        self._inputs[step] = (u, int(msg.source))
        if self.params["mode"] == "lockstep":
            self._advance()

    # -- stepping -------------------------------------------------------------------
    def _publish_state(self) -> None:
        msg = self._state_msg(step=self.sim.k)
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.x = _wire(self.sim.x)
        msg.y = _wire(self.sim.y)
        self._published_at = time.perf_counter()
        self._pub.publish(msg)

    def _advance(self) -> None:
        k = self.sim.k
        entry = self._inputs.pop(k, None)
        if entry is None:
            u, source = self.sim.hold_input(), self._source_hold
            self.log.holds += 1
        else:
            u, source = entry
        self.log.x.append(self.sim.x.copy())
        self.log.y.append(self.sim.y.copy())
        self.log.u.append(u.copy())
        self.log.source.append(source)
        if self._published_at is not None:
            self.log.latency.append(time.perf_counter() - self._published_at)
        self.log.trim()
        self.sim.step(u)
        steps = self.params["steps"]
        if steps and self.sim.k >= steps:
            self.done = True
            self.log.x.append(self.sim.x.copy())
            self.log.y.append(self.sim.y.copy())
            self.get_logger().info(f"plant finished {steps} steps ({self.log.holds} held inputs)")
            # The last state reached the proxy (its input came back); let every other subscriber
            # (a recorder) acknowledge it too before the process ends (finished → run_node exits).
            self._pub.wait_for_all_acked(Duration(seconds=2.0))
            self.finished = True
            return
        self._publish_state()

    def start(self) -> None:
        """Allow a plant created with ``autostart=False`` to publish its first state.

        The caller (``mpc-privacy session``, one process) has waited for the discovery of every
        subscription itself, so no ``start_settle`` is added; the other start conditions still apply.
        """
        self._may_start = True
        self._driven = True

    def _on_status(self, topic: str, msg: Any) -> None:
        self._status[topic] = bool(msg.data)

    def _start_conditions(self) -> list[str]:
        """What step 0 still waits for (empty: it may start); see the module docstring."""
        recorder = bool(self.params["wait_for_recorder"])
        missing = []
        if not topics.peers_matched(self, self._pub, topics.PLANT_STATE, publisher=True, minimum=1 + recorder):
            missing.append(f"{topics.PLANT_STATE} matched by the proxy{' and a recorder' if recorder else ''}")
        if not topics.peers_matched(self, self._sub, topics.PLANT_CONTROL, publisher=False):
            missing.append(f"a {topics.PLANT_CONTROL} publisher (the proxy)")
        if not self._status.get(topics.PROXY_READY):
            missing.append(f"{topics.PROXY_READY} (a cloud matched to the proxy)")
        if recorder and not self._status.get(topics.RECORDER_READY):
            missing.append(f"{topics.RECORDER_READY}")
        return missing

    def _try_start(self) -> None:
        """Publish the state of step 0 once the start conditions hold (or ``start_timeout`` passed)."""
        if self._started or not self._may_start:
            return
        now = time.monotonic()
        if self._waiting_since is None:
            self._waiting_since = now
        if self.params["wait_for_peers"]:
            self.start_blockers = self._start_conditions()
            timeout = float(self.params["start_timeout"])
            if self.start_blockers:
                self._ready_since = None
                if not (timeout > 0 and now - self._waiting_since >= timeout):
                    return
                self.get_logger().warning(f"start_timeout = {timeout:g} s passed: starting step 0 without "
                                          + "; ".join(self.start_blockers))
            else:
                if self._ready_since is None:
                    self._ready_since = now
                settle = 0.0 if self._driven else float(self.params["start_settle"])
                if now - self._ready_since < settle:
                    return
                self.get_logger().info(f"starting step 0 after {now - self._waiting_since:.2f} s: proxy and cloud "
                                       f"matched{', recorder ready' if self.params['wait_for_recorder'] else ''}")
        self._started = True
        self.destroy_timer(self._start_timer)
        self._publish_state()
        self._timer.reset()  # realtime: a full period for the input of step 0

    def _tick(self) -> None:
        if self.done or not self._started:
            return
        if self.params["mode"] == "realtime":
            self._advance()
        elif self._published_at is not None and (
            time.perf_counter() - self._published_at > self.params["deadline"]
        ):
            self.get_logger().warning(f"no input for step {self.sim.k} within the deadline: holding",
                                      throttle_duration_sec=2.0)
            self._advance()


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_plant plant``."""
    return run_node(PlantNode, args)


if __name__ == "__main__":
    sys.exit(main())
