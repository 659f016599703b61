"""The ``proxy`` node: the only holder of the key (a lifecycle node; the key lives from
*configure* to *cleanup*).

On ``/plant/state`` it issues the transformed instance on ``/cloud/qp_instance`` (and, when the key
epoch is new, the structure on ``/cloud/qp_structure``, reliable + transient_local); on
``/cloud/qp_solution`` it maps the answer back, checks it, and publishes ``/plant/control``. A
missing answer (``solution_timeout``), a failed or malformed one, or one that fails a check gives
the fallback input. All the logic is in :class:`mpc_privacy_plant.proxy_core.ProxyCore`.

The key seed, when a reproducible experiment needs one, is read from the file named by the
``seed_file`` parameter (or given to the constructor in-process): never a ROS parameter, which
any node on the network could read.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.lifecycle import LifecycleNode, State, TransitionCallbackReturn

from mpc_privacy_cloud import topics
from mpc_privacy_cloud.msg_convert import MessageError, handshake_to_msg, matrix_to_msg, vector_from_msg
from mpc_privacy_cloud.ros_main import guarded, run_node
from mpc_privacy_cloud.ros_params import DYNAMIC, ParameterSet, non_negative, one_of, positive
from mpc_privacy_cloud.separate_mpc import SeparateHandshake
from mpc_privacy_msgs.msg import QPSolution as _Solution
from mpc_privacy_plant.mechanisms import MECHANISMS
from mpc_privacy_plant.mechanisms.dense import QPInstance, QPStructure
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.proxy_core import SOURCE_MPC, Decision, ProxyCore

_SOLVED_CODES = (_Solution.STATUS_SOLVED, _Solution.STATUS_ALMOST_SOLVED)


def structure_to_msg(structure: QPStructure, horizon: int):
    """``QPStructure`` message of what the cloud may see (no key material exists in it)."""
    from mpc_privacy_msgs.msg import QPStructure as Msg

    return Msg(key_epoch=int(structure.epoch), mechanism=structure.mechanism, horizon=int(horizon),
               n_vars=structure.n_variables, n_constraints=structure.n_constraints,
               h=matrix_to_msg(structure.H), g=matrix_to_msg(structure.G),
               f=matrix_to_msg(structure.F), o=matrix_to_msg(structure.O),
               w=[] if structure.W is None else structure.W)


def instance_to_msg(instance):
    """``QPInstance`` message of one cloud-visible instance (dense QPInstance, or a separate-form
    SeparateInstance whose transformed state x̃_k travels in ``x0``)."""
    from mpc_privacy_msgs.msg import QPInstance as Msg

    msg = Msg(instance=int(instance.index), key_epoch=int(instance.epoch))
    if not isinstance(instance, QPInstance):
        msg.x0 = instance.x_tilde
        return msg
    for name in ("f", "e", "x0"):
        value = getattr(instance, name)
        if value is not None:
            setattr(msg, name, value)
    return msg


def read_seed(path: str) -> int | None:
    """The integer seed stored in ``path`` ('' → None: keys from OS entropy)."""
    if not path:
        return None
    text = Path(path).read_text().strip()
    try:
        return int(text, 0)
    except ValueError:
        raise ValueError(f"seed file {path} does not hold an integer") from None


class ProxyNode(LifecycleNode):
    """Key-holding privacy proxy between the plant and the cloud."""

    def __init__(self, name: str = "proxy", *, model=None, seed: int | None = None,
                 autostart: bool = True, **kwargs) -> None:
        super().__init__(name, **kwargs)
        self.params = ParameterSet(self, {
            "model_file": ("", "YAML model file ('' = the built-in quadruple tank)", None),
            "scenario": ("", "authors | paper ('' = the model file's own)", one_of("", "authors", "paper")),
            "horizon": (20, "prediction horizon N", positive),
            "mechanism": ("affine_permuted", "privacy mechanism", one_of(*MECHANISMS)),
            "key_distribution": ("paper", "paper (uniform ±1e3) | orthogonal", one_of("paper", "orthogonal")),
            "rekey_every": (0, "renew the key every this many instances (0 = never)", non_negative),
            "refine": (True, "polish answers on the plain problem (exact in floating point)", None),
            "solution_timeout": (1.0, "seconds to wait for the cloud before the fallback", positive, DYNAMIC),
            "seed_file": ("", "file holding the key seed ('' = OS entropy); never published", None),
            "wait_for_cloud": (True, "hold a state until a cloud publishes solutions (no early step is lost)",
                               None),
        })
        self._model = model
        self._seed = seed
        self.core: ProxyCore | None = None
        self._active = False
        self._waiting: dict[int, float] = {}
        self.decisions: list[Decision] = []
        self.solve_times: list[float] = []
        if autostart and self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    # -- life cycle: the key exists between configure and cleanup ---------------------
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Load the model, create the key (ProxyCore) and the publishers and subscriptions."""
        from mpc_privacy_msgs.msg import (
            ControlInput,
            PlantState,
            QPInstance,
            QPSolution,
            QPStructure,
            SeparateHandshake,
        )

        try:
            model = self._model or load_model(self.params["model_file"] or None,
                                              scenario=self.params["scenario"] or None)
            seed = self._seed if self._seed is not None else read_seed(self.params["seed_file"])
            rekey = self.params["rekey_every"] or None
            self.core = ProxyCore(model, self.params["horizon"], self.params["mechanism"],
                                  distribution=self.params["key_distribution"], seed=seed,
                                  rekey_every=rekey, refine=self.params["refine"])
        except (OSError, ValueError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._structure_pub = self.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.structure_qos())
        self._handshake_pub = self.create_publisher(SeparateHandshake, topics.SEPARATE_HANDSHAKE,
                                                    topics.structure_qos())
        self._instance_pub = self.create_publisher(QPInstance, topics.QP_INSTANCE, topics.stream_qos())
        self._control_pub = self.create_publisher(ControlInput, topics.PLANT_CONTROL, topics.stream_qos())
        self._solution_sub = self.create_subscription(
            QPSolution, topics.QP_SOLUTION, guarded(self, topics.QP_SOLUTION, self._on_solution),
            topics.stream_qos())
        self._subs = [
            self._solution_sub,
            self.create_subscription(PlantState, topics.PLANT_STATE, guarded(self, topics.PLANT_STATE, self._on_state),
                                     topics.stream_qos()),
        ]
        self._deferred_state = None
        self._cloud_seen = False
        self._timer = self.create_timer(0.01, self._check_deadlines)
        self.get_logger().info(
            f"proxy configured: {self.params['mechanism']}, N={self.params['horizon']}, "
            f"keys {self.params['key_distribution']} from {'a seed' if seed is not None else 'OS entropy'}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start serving: publish the structure of the current key epoch."""
        self._active = True
        self._publish_structure(self.core.publish_initial_structure())
        return TransitionCallbackReturn.SUCCESS

    def _cloud_present(self) -> bool:
        """At start-up: has a cloud matched? (Later outages are handled by the fallback, not by waiting.)"""
        if self._cloud_seen or not self.params["wait_for_cloud"]:
            return True
        self._cloud_seen = self._solution_sub.get_publisher_count() > 0
        return self._cloud_seen

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop serving (the key is kept until cleanup); pending instances are forgotten."""
        self._active = False
        self._waiting.clear()
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Drop the key and everything created on configure."""
        self._drop()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Drop the key on the way out."""
        self._drop()
        return TransitionCallbackReturn.SUCCESS

    def _drop(self) -> None:
        """Forget the key (and the seed that would make it again) and every entity created on configure."""
        self._active = False
        self.core = None
        self._seed = None
        self._waiting.clear()
        for entity in getattr(self, "_subs", []):
            self.destroy_subscription(entity)
        for attr in ("_structure_pub", "_handshake_pub", "_instance_pub", "_control_pub"):
            if hasattr(self, attr):
                self.destroy_publisher(getattr(self, attr))
                delattr(self, attr)
        if hasattr(self, "_timer"):
            self.destroy_timer(self._timer)
            del self._timer
        self._subs = []
        self._deferred_state = None

    # -- traffic --------------------------------------------------------------------
    def _on_state(self, msg) -> None:
        if not self._active or self.core is None:
            return
        if not self._cloud_present():  # no cloud matched yet: answer this state once one is
            self._deferred_state = msg
            return
        k = int(msg.step)
        if k in self._waiting:
            return  # a repeated state of a step already sent to the cloud
        try:
            x = vector_from_msg(msg.x, "x", size=self.core.model.n)
        except MessageError as exc:
            self.get_logger().warning(f"state of step {k} refused: {exc}", throttle_duration_sec=2.0)
            self._decide(self.core.fallback(k, f"invalid state: {exc}"))
            return
        try:
            structure, instance = self.core.request(k, x)
        except ValueError as exc:  # e.g. a state the mechanism refuses
            self._decide(self.core.fallback(k, f"cannot issue the instance: {exc}"))
            return
        if structure is not None:
            self._publish_structure(structure)
        self._waiting[k] = time.perf_counter()
        self._instance_pub.publish(instance_to_msg(instance))

    def _on_solution(self, msg) -> None:
        if not self._active or self.core is None:
            return
        k = int(msg.instance)
        if k not in self._waiting:
            self.get_logger().warning(f"solution for instance {k} ignored (not awaited)",
                                      throttle_duration_sec=2.0)
            self.core.counters.rejections["unexpected solution"] += 1
            return
        if int(msg.status) == _Solution.STATUS_NO_STRUCTURE:  # a (re)started cloud missed the structure
            self._publish_structure(self.core.current_structure())
        ok = int(msg.status) in _SOLVED_CODES
        zeta = states = None
        # The rejection is counted by status code, never by the cloud's free text.
        reason = f"cloud status {int(msg.status)}"
        if ok:
            try:
                zeta = vector_from_msg(msg.zeta, "zeta")
                states = vector_from_msg(msg.states, "states") if len(msg.states) else None
            except MessageError as exc:
                ok, reason = False, f"malformed solution: {exc}"
        self.solve_times.append(float(msg.solve_time))
        del self._waiting[k]
        decision = self.core.answer(k, zeta, ok=ok, reason=reason, states=states)
        if decision.source != SOURCE_MPC:
            self.get_logger().warning(f"instance {k}: fallback ({decision.reason})", throttle_duration_sec=2.0)
        self._decide(decision)

    def _publish_structure(self, structure: QPStructure | SeparateHandshake) -> None:
        if isinstance(structure, SeparateHandshake):
            self._handshake_pub.publish(handshake_to_msg(structure, self.core.N))
        else:
            self._structure_pub.publish(structure_to_msg(structure, self.core.N))

    def _check_deadlines(self) -> None:
        if not self._active or self.core is None:
            return
        if self._deferred_state is not None and self._cloud_present():
            msg, self._deferred_state = self._deferred_state, None
            self._on_state(msg)
        now = time.perf_counter()
        for k, since in list(self._waiting.items()):
            if now - since > self.params["solution_timeout"]:
                del self._waiting[k]
                self.get_logger().warning(f"instance {k}: no answer in time, fallback", throttle_duration_sec=2.0)
                self._decide(self.core.fallback(k))

    def _decide(self, decision: Decision) -> None:
        from mpc_privacy_msgs.msg import ControlInput

        self.decisions.append(decision)
        msg = ControlInput(step=decision.step, source=0 if decision.source == SOURCE_MPC else 1)
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.u = decision.u
        self._control_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_plant proxy``."""
    return run_node(ProxyNode, args)


if __name__ == "__main__":
    sys.exit(main())
