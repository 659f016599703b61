"""The ``plant`` node: simulates the model file's plant and applies the inputs it receives.

Publishes ``/plant/state`` (x_k, y_k) and subscribes ``/plant/control``. Two modes:

* ``lockstep`` — publish x_k, wait for the input of step k or the ``deadline``, then advance
  (deterministic and as fast as the loop allows);
* ``realtime`` — a timer at Ts / ``time_scale`` advances with the input of step k if it arrived.

An input that is missing by the deadline, not finite, of the wrong size or outside the bounds is
never applied: the plant holds its safe input (:meth:`PlantSimulator.hold_input`) and counts it.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np
from rclpy.node import Node

from mpc_privacy_cloud import topics
from mpc_privacy_cloud.ros_main import guarded, run_node
from mpc_privacy_cloud.ros_params import DYNAMIC, ParameterSet, non_negative, one_of, positive
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.plant_sim import PlantSimulator


@dataclass
class PlantLog:
    """Everything the plant applied, for the session summary."""

    x: list[np.ndarray] = field(default_factory=list)
    y: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray] = field(default_factory=list)
    source: list[int] = field(default_factory=list)
    latency: list[float] = field(default_factory=list)  # state published → input applied, seconds
    holds: int = 0
    rejected_inputs: int = 0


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
            "steps": (0, "stop after this many steps (0 = run until shut down)", non_negative, DYNAMIC),
            "wait_for_peers": (True, "start only once the proxy subscribes and publishes", None, DYNAMIC),
        })
        if model is None:
            model = load_model(self.params["model_file"] or None, scenario=self.params["scenario"] or None)
        self.model = model
        self.sim = PlantSimulator(model)
        self.log = PlantLog()
        from mpc_privacy_msgs.msg import ControlInput, PlantState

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
        self.done = False
        mode = self.params["mode"]
        period = model.Ts / self.params["time_scale"] if mode == "realtime" else 0.005
        self._timer = self.create_timer(period, self._tick)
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
        msg.x = self.sim.x.copy()
        msg.y = self.sim.y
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
        self.sim.step(u)
        steps = self.params["steps"]
        if steps and self.sim.k >= steps:
            self.done = True
            self.log.x.append(self.sim.x.copy())
            self.log.y.append(self.sim.y.copy())
            self.get_logger().info(f"plant finished {steps} steps ({self.log.holds} held inputs)")
            return
        self._publish_state()

    def start(self) -> None:
        """Allow a plant created with ``autostart=False`` to publish its first state."""
        self._may_start = True

    def _peers_ready(self) -> bool:
        return self._pub.get_subscription_count() > 0 and self._sub.get_publisher_count() > 0

    def _tick(self) -> None:
        if self.done:
            return
        if not self._started:
            if not self._may_start or (self.params["wait_for_peers"] and not self._peers_ready()):
                return
            self._started = True
            self._publish_state()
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
