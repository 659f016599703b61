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

**The gateway between two DDS domains (issue 14).** The proxy process holds two rclpy contexts.
The *plant domain* (``plant_domain_id``; the node itself, its lifecycle and parameter services,
``/plant/state``, ``/plant/control``, ``/proxy/ready``) is always confined to this host
(``LOCALHOST``, no static peer). The *cloud domain* (``cloud_domain_id``, with its own
``cloud_discovery_range`` and ``cloud_static_peers``) holds only the cloud-facing node, of the same
name, which has just the cloud topics (structure, handshake, instance, solution), no parameter
services and no ``/rosout``: the key, the states and the inputs never reach it. ``ros2 lifecycle``
and ``ros2 param`` talk to the proxy on the plant domain (the cloud cannot drive the key holder's
life cycle). ``cloud_domain_id = -1`` keeps the old single-domain layout (a warning says so).
Discovery settings are per context (rcl reads them in ``rclpy.init``), but LOCALHOST only stops a
participant from *looking* beyond this host: its sockets listen on every interface. So the proxy
executable also runs with a loopback-only Fast DDS transport (``executables.proxy``,
:func:`mpc_privacy_cloud.ros.domains.loopback_profile`); Fast DDS reads that profile once per
process, for both contexts, so on two hosts the cloud side reaches the cloud host through the
relay (:mod:`mpc_privacy_plant.relay_node`, which never holds the key), not directly.
"""

from __future__ import annotations

import os
import sys
import time
from collections import Counter
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import Any

import rclpy
import yaml
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecyclePublisher, State, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Bool

from mpc_privacy_cloud.errors import MpcPrivacyError
from mpc_privacy_cloud.protocol import QPStructure, SeparateHandshake
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.domains import (
    DISCOVERY_RANGES,
    DOMAIN_ID_ENV,
    LARGEST_VALID_DOMAIN,
    PEERS_ENV,
    RANGE_ENV,
    init_context,
)
from mpc_privacy_cloud.ros.main import guarded, run_node
from mpc_privacy_cloud.ros.msg_convert import (
    MessageError,
    answer_from_msg,
    handshake_to_msg,
    instance_to_msg,
    structure_to_msg,
    vector_from_msg,
)
from mpc_privacy_cloud.ros.params import (
    CONFIGURABLE,
    DYNAMIC,
    ParameterError,
    ParameterSet,
    in_range,
    non_negative,
    one_of,
    positive,
)
from mpc_privacy_msgs.msg import (
    ControlInput,
    PlantState,
    QPInstance,
    QPSolution,
)
from mpc_privacy_msgs.msg import QPSolution as _Solution
from mpc_privacy_msgs.msg import QPStructure as QPStructureMsg
from mpc_privacy_msgs.msg import SeparateHandshake as SeparateHandshakeMsg
from mpc_privacy_plant.mechanisms import MECHANISMS
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.proxy_core import (
    FOREIGN_KEY,
    SCREEN_IGNORE,
    SCREEN_RESEND,
    SOURCE_MPC,
    UNEXPECTED,
    Decision,
    ProxyCore,
)
from mpc_privacy_plant.ring import BoundedList

_SOLVED_CODES = (_Solution.STATUS_SOLVED, _Solution.STATUS_ALMOST_SOLVED)
#: Statuses that say the cloud lacks, or holds a wrong, structure for our instance: publish it again.
_MISMATCH_CODES = (_Solution.STATUS_NO_STRUCTURE, _Solution.STATUS_INVALID_INPUT)


def read_seed(path: str) -> int | None:
    """The integer seed stored in ``path`` ('' → None: keys from OS entropy)."""
    if not path:
        return None
    text = Path(path).read_text().strip()
    try:
        return int(text, 0)
    except ValueError:
        raise ValueError(f"seed file {path} does not hold an integer") from None


def _transition(label: str) -> Callable[[Callable[..., TransitionCallbackReturn]],
                                         Callable[..., TransitionCallbackReturn]]:
    """Decorate a transition callback so that an exception in it is logged and counted.

    rclpy turns an exception in a transition callback into ``ERROR`` without a word; here it is
    logged once (type and text: the texts of this workspace carry no key material), counted in
    ``node.transition_errors[label]``, and the callback returns ``ERROR`` (→ ``on_error``).
    """
    def decorate(method: Callable[..., TransitionCallbackReturn]) -> Callable[..., TransitionCallbackReturn]:
        @wraps(method)
        def run(self: ProxyNode, state: State) -> TransitionCallbackReturn:
            try:
                return method(self, state)
            except Exception as exc:  # counted and logged; the state machine goes to errorprocessing
                self.transition_errors[label] += 1
                self.get_logger().error(f"{label} failed ({type(exc).__name__}: {exc})")
                return TransitionCallbackReturn.ERROR
        return run
    return decorate


class ProxyNode(LifecycleNode):

    """Key-holding privacy proxy between the plant and the cloud (a managed node, ros2/demos ``lifecycle_py``).

    * *configure* reads the key parameters (writable while unconfigured), loads the model, creates
      the key (:class:`ProxyCore`), the lifecycle publishers, the subscriptions and the deadline timer;
    * *activate* enables the publishers and publishes the structure of the current key epoch;
    * *deactivate* disables them: nothing is published on ``/cloud/*`` or ``/plant/control`` and
      arriving states are ignored (the key is kept);
    * *cleanup*, *shutdown* and error processing drop the key and everything *configure* created;
      after *shutdown* (asked through ``/proxy/change_state`` or by Ctrl-C in ``run_node``)
      :attr:`finished` is true and the process exits.

    ``autostart`` (constructor; ``None`` = the ``autostart`` parameter, default true) configures and
    activates at once, as ``ros2 run`` users and in-process sessions expect; under ``ros2 launch``
    the parameter is false and ``launch_ros``' ``LifecycleNode(autostart=True)`` drives the same
    transitions through the lifecycle services.
    """

    #: Decisions (and solve times) kept in :attr:`decisions`, the newest (a session's summary reads
    #: them; each decision carries its step, so the kept ones still match the plant's log).
    decisions_kept = 10_000

    def __init__(self, name: str = "proxy", *, model: Any = None, seed: int | None = None,
                 autostart: bool | None = None, cloud_context: Any = None, **kwargs: Any) -> None:
        # Everything the transitions create or drop exists from here on (None while unconfigured).
        self._model = model
        self._seed = seed
        self.core: ProxyCore | None = None
        self.finished = False  # true after the shutdown transition: run_node then exits
        self.exit_code = 0
        self.transition_errors: Counter[str] = Counter()
        self.refused_transitions = 0  # ChangeState requests the current state has no transition for
        # LifecyclePublisher between configure and cleanup, else None (typed Any: the traffic
        # handlers run only while serving, which mypy cannot see).
        self._structure_pub: Any = None
        self._handshake_pub: Any = None
        self._instance_pub: Any = None
        self._control_pub: Any = None
        self._ready_pub: Any = None  # /proxy/ready (std_msgs/Bool, latched), see _update_ready
        self._ready_state: bool | None = None  # last value published on /proxy/ready
        self._ready_checked = 0.0  # time.monotonic() of the last evaluation
        self._ever_ready = False  # a cloud matched since configure (then only its presence is checked)
        self._solution_sub: Any = None
        self._state_sub: Any = None
        self._timer: Any = None
        self._deferred_state: Any = None
        self._cloud_seen = False
        # the newest decisions_kept decisions and cloud solve times (issue 17: bounded memory)
        self.decisions: BoundedList[Decision] = BoundedList(self.decisions_kept)
        self.solve_times: BoundedList[float] = BoundedList(self.decisions_kept)
        # The cloud-facing side (issue 14): this node itself on one domain, else a node of the same
        # name in the cloud domain's context (``_owned_cloud_context``: made here, shut down here).
        self.cloud_node: Any = None
        self._owned_cloud_context: Any = None
        super().__init__(name, **kwargs)
        self.cloud_node = self
        self.params = ParameterSet(self, {
            "model_file": ("", "YAML model file ('' = the built-in quadruple tank)", None, CONFIGURABLE),
            "scenario": ("", "disturbance scenario ('' = the model file's own)", one_of("", "authors", "paper"),
                         CONFIGURABLE),
            "horizon": (20, "prediction horizon N", positive, CONFIGURABLE),
            "mechanism": ("affine_permuted", "privacy mechanism", one_of(*MECHANISMS), CONFIGURABLE),
            "key_distribution": ("paper", "key distribution: paper (uniform ±1e3) | orthogonal",
                                 one_of("paper", "orthogonal"), CONFIGURABLE),
            "rekey_every": (0, "renew the key every this many instances (0 = never)", non_negative, CONFIGURABLE),
            "local_polish": (False, "re-solve locally: polish each answer on the plain problem (active set) "
                                    "instead of verifying the cloud's KKT certificate; its time is local "
                                    "computation (always on for the lifted separate forms)", None, CONFIGURABLE),
            "solution_timeout": (1.0, "seconds to wait for the cloud before the fallback", positive, DYNAMIC),
            "seed_file": ("", "file holding the key seed ('' = OS entropy); never published", None, CONFIGURABLE),
            "wait_for_cloud": (True, "hold a state until a cloud publishes solutions (no early step is lost)",
                               None),
            "autostart": (True, "configure and activate on start (false: wait for the lifecycle services, "
                                "e.g. launch_ros LifecycleNode(autostart=True))", None),
            "plant_domain_id": (-1, "DDS domain of the plant side (-1 = ROS_DOMAIN_ID); discovery LOCALHOST, "
                                    "no static peers", in_range(-1, LARGEST_VALID_DOMAIN)),
            "cloud_domain_id": (-1, "DDS domain of the cloud side, only the cloud topics (-1 = the plant "
                                    "domain: no boundary)", in_range(-1, LARGEST_VALID_DOMAIN)),
            "cloud_discovery_range": ("LOCALHOST", "ROS_AUTOMATIC_DISCOVERY_RANGE of the cloud side",
                                      one_of(*DISCOVERY_RANGES)),
            "cloud_static_peers": ("", "ROS_STATIC_PEERS of the cloud side (';'-separated hosts, e.g. the cloud "
                                       "host's address)", None),
        }, configurable=self._unconfigured)
        self._open_cloud_side(cloud_context)
        self._guard_change_state()
        if autostart is None:
            autostart = bool(self.params["autostart"])
        if autostart:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()
            else:  # nothing to serve with: run_node ends the process with this code
                self.finished, self.exit_code = True, 1

    def _open_cloud_side(self, cloud_context: Any) -> None:
        """Create the cloud-facing node (issue 14): in ``cloud_context`` when given (in-process),
        else, with ``cloud_domain_id`` set, in a context of that domain made here with the
        ``cloud_discovery_range`` / ``cloud_static_peers`` of the parameters.

        Raises :class:`~mpc_privacy_cloud.ros.params.ParameterError` when ``plant_domain_id`` is not
        this node's domain or ``cloud_domain_id`` equals it.
        """
        plant = self.context.get_domain_id()
        wanted_plant, cloud = int(self.params["plant_domain_id"]), int(self.params["cloud_domain_id"])
        if wanted_plant >= 0 and wanted_plant != plant:
            raise ParameterError("plant_domain_id", wanted_plant, f"-1 or the domain of the proxy's context ({plant})",
                                 node_name=self.get_name())
        if cloud_context is None and cloud >= 0:
            if cloud == plant:
                raise ParameterError("cloud_domain_id", cloud, f"-1 or a domain other than the plant's ({plant})",
                                     node_name=self.get_name())
            self._owned_cloud_context = cloud_context = init_context(
                cloud, discovery_range=self.params["cloud_discovery_range"],
                static_peers=self.params["cloud_static_peers"])
        if cloud_context is None or cloud_context is self.context:
            self.get_logger().warning("one DDS domain for plant and cloud: every node on it reads the plant's states "
                                      "and inputs (set cloud_domain_id for the two-domain gateway)")
            return
        # No service at all on the cloud domain: no parameters, no type descriptions (rcl's
        # ~/get_type_description, on unless this parameter says otherwise), no /rosout.
        self.cloud_node = Node(self.get_name(), namespace=self.get_namespace(), context=cloud_context,
                               use_global_arguments=False, enable_rosout=False, start_parameter_services=False,
                               parameter_overrides=[Parameter("start_type_description_service", value=False)])
        self.get_logger().info(f"gateway: plant domain {plant} (this host only), cloud domain "
                               f"{cloud_context.get_domain_id()} (cloud topics only)")

    @property
    def gateway_nodes(self) -> list[Any]:
        """This node and, with two domains, its cloud-facing node (what an executor must spin)."""
        return [self] if self.cloud_node is self or self.cloud_node is None else [self, self.cloud_node]

    @property
    def executor(self) -> Any:
        """The executor of this node (rclpy's ``Node.executor``)."""
        return LifecycleNode.executor.fget(self)  # type: ignore[attr-defined]  # rclpy's property, seen as overloaded

    @executor.setter
    def executor(self, new_executor: Any) -> None:
        """Join ``new_executor`` with the cloud-facing node too (so ``executor.add_node(proxy)`` spins both)."""
        LifecycleNode.executor.fset(self, new_executor)  # type: ignore[attr-defined]
        if self.cloud_node is not None and self.cloud_node is not self:
            if new_executor is None:
                current = self.cloud_node.executor
                if current is not None:
                    current.remove_node(self.cloud_node)
            self.cloud_node.executor = new_executor

    def _cloud_publisher(self, msg_type: Any, topic: str, qos: Any) -> Any:
        """A lifecycle publisher of the cloud-facing node (managed by this node's transitions)."""
        if self.cloud_node is self:
            return self.create_lifecycle_publisher(msg_type, topic, qos)
        pub = self.cloud_node.create_publisher(msg_type, topic, qos, publisher_class=LifecyclePublisher)
        self.add_managed_entity(pub)
        return pub

    def _guard_change_state(self) -> None:
        """Answer ``success=False`` to a transition the current state does not have.

        rclpy 7.1 raises ``RCLError`` ("Transition is not registered") out of its ChangeState
        service callback for such a request (``ros2 lifecycle set /proxy activate`` while
        unconfigured), which ends the executor's spin and so the process. The request is refused
        and counted in :attr:`refused_transitions` instead (rcl_lifecycle logs the warning itself).
        """
        service = self._service_change_state
        serve = service.callback

        def change_state(request: Any, response: Any) -> Any:
            try:
                return serve(request, response)
            except _rclpy.RCLError:
                self.refused_transitions += 1
                response.success = False
                return response

        service.callback = change_state

    def _unconfigured(self) -> bool:
        """May the key parameters change now (no key exists: unconfigured)?"""
        return self.core is None

    def _serving(self) -> bool:
        """Active: a key exists and the lifecycle publishers are enabled."""
        return self.core is not None and self._control_pub is not None and self._control_pub.is_activated

    # -- life cycle: the key exists between configure and cleanup ---------------------
    @_transition("configure")
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Load the model, create the key (ProxyCore), the lifecycle publishers and the subscriptions."""
        # A file parameter that cannot be used is named with its value, as a refused parameter is.
        try:
            model = self._model or load_model(self.params["model_file"] or None,
                                              scenario=self.params["scenario"] or None)
        except (OSError, ValueError) as exc:
            return self._file_refused("model_file", "model", exc)
        try:
            seed = self._seed if self._seed is not None else read_seed(self.params["seed_file"])
        except (OSError, ValueError) as exc:
            return self._file_refused("seed_file", "seed", exc)
        try:
            rekey = self.params["rekey_every"] or None
            core = ProxyCore(model, self.params["horizon"], self.params["mechanism"],
                             distribution=self.params["key_distribution"], seed=seed,
                             rekey_every=rekey, local_polish=self.params["local_polish"])
        except MpcPrivacyError as exc:  # the project's refusal (mechanism, key); a numpy error is a bug: counted
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._structure_pub = self._cloud_publisher(QPStructureMsg, topics.QP_STRUCTURE, topics.structure_qos())
        self._handshake_pub = self._cloud_publisher(SeparateHandshakeMsg, topics.SEPARATE_HANDSHAKE,
                                                    topics.structure_qos())
        self._instance_pub = self._cloud_publisher(QPInstance, topics.QP_INSTANCE, topics.stream_qos())
        self._control_pub = self.create_lifecycle_publisher(ControlInput, topics.PLANT_CONTROL, topics.stream_qos())
        self._ready_pub = self.create_lifecycle_publisher(Bool, topics.PROXY_READY, topics.status_qos())
        self._ready_state = None
        self._ever_ready = False
        self._solution_sub = self.cloud_node.create_subscription(
            QPSolution, topics.QP_SOLUTION, guarded(self, topics.QP_SOLUTION, self._on_solution),
            topics.stream_qos())
        self._state_sub = self.create_subscription(
            PlantState, topics.PLANT_STATE, guarded(self, topics.PLANT_STATE, self._on_state), topics.stream_qos())
        self._deferred_state = None
        self._cloud_seen = False
        self._timer = self.create_timer(0.01, self._check_deadlines)
        self.core = core
        self.get_logger().info(
            f"configured: {self.params['mechanism']}, N={self.params['horizon']}, "
            f"keys {self.params['key_distribution']} from {'a seed' if seed is not None else 'OS entropy'}")
        return super().on_configure(state)

    def _file_refused(self, name: str, what: str, exc: Exception) -> TransitionCallbackReturn:
        """Log why the file named by parameter ``name`` cannot be used (one ERROR line); FAILURE."""
        self.get_logger().error(f"configure failed: parameter {name!r} = {self.params[name]!r} is invalid: "
                                f"must be '' or a readable {what} file ({exc})")
        return TransitionCallbackReturn.FAILURE

    @_transition("activate")
    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Enable the lifecycle publishers, then publish the structure of the current key epoch."""
        result = super().on_activate(state)
        if result != TransitionCallbackReturn.SUCCESS:
            return result
        assert self.core is not None  # activate comes from inactive, which configure reached with a key
        self._publish_structure(self.core.publish_initial_structure())
        self.get_logger().info("activated: serving the plant")
        return result

    def _cloud_present(self) -> bool:
        """At start-up: has a cloud matched? (Later outages are handled by the fallback, not by waiting.)"""
        if self._cloud_seen or not self.params["wait_for_cloud"]:
            return True
        self._update_ready()
        self._cloud_seen = bool(self._ready_state)
        return self._cloud_seen

    def _update_ready(self) -> None:
        """Publish on ``/proxy/ready`` (latched) whether a cloud has matched, when that changes.

        Until the first ``True``: :func:`mpc_privacy_cloud.ros.topics.cloud_matched` (a node that
        answers, and every known peer of the solution subscription, instance and structure
        publishers matched by DDS: an instance published then reaches the cloud). Afterwards only
        whether a cloud is there at all, so that a late eavesdropper or recorder, briefly known to
        the graph before DDS matched it, does not flip the status. Evaluated at most every 0.1 s.
        """
        now = time.monotonic()
        if self._ready_pub is None or not self._ready_pub.is_activated or now - self._ready_checked < 0.1:
            return
        self._ready_checked = now
        if not self._ever_ready:
            ready = topics.cloud_matched(self.cloud_node, solution_sub=self._solution_sub,
                                         instance_pub=self._instance_pub,
                                         structure_pubs={topics.QP_STRUCTURE: self._structure_pub,
                                                         topics.SEPARATE_HANDSHAKE: self._handshake_pub})
        else:
            ready = self._solution_sub.get_publisher_count() > 0 and self._instance_pub.get_subscription_count() > 0
        if ready != self._ready_state:
            if ready or self._ready_state is not None:
                self.get_logger().info(f"{topics.PROXY_READY}: {'a cloud has matched' if ready else 'no cloud'}")
            self._ready_state = ready
            self._ever_ready = self._ever_ready or ready
            self._ready_pub.publish(Bool(data=ready))

    @_transition("deactivate")
    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop serving (the key is kept until cleanup); pending instances are forgotten."""
        if self.core is not None:
            self.core.forget_waiting()
        self._deferred_state = None
        if self._ready_pub is not None and self._ready_pub.is_activated:  # latched: a late plant reads it
            self._ready_pub.publish(Bool(data=False))
        self._ready_state = None
        self.get_logger().info("deactivated: nothing is published until activate (the key is kept)")
        return super().on_deactivate(state)

    @_transition("cleanup")
    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Drop the key and everything created on configure."""
        self._drop()
        self.get_logger().info("cleaned up: key dropped; the key parameters may be changed now")
        return TransitionCallbackReturn.SUCCESS

    @_transition("shutdown")
    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Drop the key on the way out; the process then exits (``finished``)."""
        self._drop()
        self.finished = True
        self.get_logger().info(f"shut down from {state.label}: key dropped")
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: State) -> TransitionCallbackReturn:
        """A transition raised: drop the key and return to unconfigured."""
        self._drop()
        self.get_logger().warning(f"error processing (from {state.label}): key dropped, back to unconfigured")
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self) -> None:
        """Drop the key also when the node is destroyed without a shutdown transition (in-process use);
        destroy the cloud-facing node, and shut down the cloud context if this node made it."""
        self._drop()
        if self.cloud_node is not None and self.cloud_node is not self:
            executor = self.cloud_node.executor
            if executor is not None:
                executor.remove_node(self.cloud_node)
            self.cloud_node.destroy_node()
        self.cloud_node = None
        if self._owned_cloud_context is not None:
            rclpy.try_shutdown(context=self._owned_cloud_context)
            self._owned_cloud_context = None
        super().destroy_node()

    def _drop(self) -> None:
        """Forget the key (and the seed that would make it again) and every entity created on configure."""
        self.core = None
        self._seed = None
        self._deferred_state = None
        cloud = self.cloud_node if self.cloud_node is not None else self
        for attr, owner in (("_solution_sub", cloud), ("_state_sub", self)):
            if getattr(self, attr) is not None:
                owner.destroy_subscription(getattr(self, attr))
                setattr(self, attr, None)
        for attr, owner in (("_structure_pub", cloud), ("_handshake_pub", cloud), ("_instance_pub", cloud),
                            ("_control_pub", self), ("_ready_pub", self)):
            pub = getattr(self, attr)
            if pub is not None:
                if owner is self:
                    self.destroy_lifecycle_publisher(pub)
                else:  # a managed entity of this node that lives on the cloud-facing node
                    self._managed_entities.discard(pub)
                    owner.destroy_publisher(pub)
                setattr(self, attr, None)
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    # -- traffic --------------------------------------------------------------------
    @property
    def _held(self) -> ProxyCore:
        """The core that holds the key; the traffic handlers run only while serving, when it exists."""
        if self.core is None:
            raise RuntimeError("no key: the proxy is not configured")
        return self.core

    def _on_state(self, msg) -> None:
        if not self._serving():
            return
        if not self._cloud_present():  # no cloud matched yet: answer this state once one is
            self._deferred_state = msg
            return
        k = int(msg.step)
        if self._held.awaiting(k):
            return  # a repeated state of a step already sent to the cloud
        try:
            x = vector_from_msg(msg.x, "x", size=self._held.model.n)
        except MessageError as exc:
            self.get_logger().warning(f"state of step {k} refused: {exc}", throttle_duration_sec=2.0)
            self._decide(self._held.fallback(k, f"invalid state: {exc}"))
            return
        try:
            structure, instance = self._held.request(k, x, now=time.monotonic())  # awaited from now
        except MpcPrivacyError as exc:  # e.g. a state the mechanism refuses (a numpy ValueError: a bug)
            self._decide(self._held.fallback(k, f"cannot issue the instance: {exc}"))
            return
        if structure is not None:
            self._publish_structure(structure)
        self._instance_pub.publish(instance_to_msg(instance))

    def _on_solution(self, msg) -> None:
        if not self._serving():
            return
        k = int(msg.instance)
        # The key identifier first: another proxy on this domain numbers its instances by step too.
        solved = int(msg.status) in _SOLVED_CODES
        screening = self._held.screen(k, int(msg.key_id), awaited=self._held.awaiting(k),
                                     mismatch=int(msg.status) in _MISMATCH_CODES,
                                     size=len(msg.zeta) if solved else None)
        if screening.action == SCREEN_IGNORE:
            if screening.reason == FOREIGN_KEY:
                if self._held.counters.rejections[FOREIGN_KEY] == 1:
                    self.get_logger().info("answers for other proxies' keys on this domain are ignored (counted)")
            elif screening.reason == UNEXPECTED:
                self.get_logger().warning(f"solution for instance {k} ignored (not awaited)",
                                          throttle_duration_sec=2.0)
            else:
                self.get_logger().warning(f"solution for instance {k} ignored ({screening.reason})",
                                          throttle_duration_sec=2.0)
            return
        if screening.action == SCREEN_RESEND:  # the cloud lacks (or holds a wrong) structure of our key
            self.get_logger().warning(f"instance {k}: cloud status {int(msg.status)}; structure and instance "
                                      "published again", throttle_duration_sec=2.0)
            assert screening.structure is not None and screening.instance is not None
            self._publish_structure(screening.structure)
            self._instance_pub.publish(instance_to_msg(screening.instance))
            return
        ok = solved
        zeta = states = duals = None
        # The rejection is counted by status code, never by the cloud's free text.
        reason = f"cloud status {int(msg.status)}"
        if ok:
            try:
                answer = answer_from_msg(msg)
                zeta = answer.zeta
                states = answer.states if answer.states.size else None
                duals = answer.duals if answer.duals.size else None
            except MessageError as exc:
                ok, reason = False, f"malformed solution: {exc}"
        self.solve_times.append(float(msg.solve_time))
        decision = self._held.answer(k, zeta, ok=ok, reason=reason, states=states, duals=duals)
        if decision.source != SOURCE_MPC:
            self.get_logger().warning(f"instance {k}: fallback ({decision.reason})", throttle_duration_sec=2.0)
        self._decide(decision)

    def _publish_structure(self, structure: QPStructure | SeparateHandshake) -> None:
        if isinstance(structure, SeparateHandshake):
            self._handshake_pub.publish(handshake_to_msg(structure))
        else:
            self._structure_pub.publish(structure_to_msg(structure))

    def _check_deadlines(self) -> None:
        if not self._serving():
            return
        self._update_ready()
        if self._deferred_state is not None and self._cloud_present():
            msg, self._deferred_state = self._deferred_state, None
            self._on_state(msg)
        for decision in self._held.overdue(time.monotonic(), self.params["solution_timeout"]):
            self.get_logger().warning(f"instance {decision.step}: no answer in time, fallback",
                                      throttle_duration_sec=2.0)
            self._decide(decision)

    def _decide(self, decision: Decision) -> None:
        self.decisions.append(decision)
        msg = ControlInput(step=decision.step, source=0 if decision.source == SOURCE_MPC else 1)
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.u = decision.u
        self._control_pub.publish(msg)


def _start_parameters(args: list[str], names: tuple[str, ...], node_name: str = "proxy") -> dict[str, Any]:
    """The values that ``args`` (``--ros-args … -p name:=value``, ``--params-file FILE``) give the
    parameters ``names`` of node ``node_name``, later ones winning as in rcl; what ``args`` does not set is left out.

    rcl parses these only when the context is initialised, but the plant domain must be known
    before (it is the context's domain). Params files: the sections ``/**``, ``**``, ``/*``,
    ``node_name`` and ``/node_name``; values are YAML, like rcl's.
    """
    out: dict[str, Any] = {}
    keys = ("/**", "**", "/*", node_name, f"/{node_name}")
    i, in_ros = 0, False
    while i < len(args):
        arg = args[i]
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--":
            in_ros = False
        elif in_ros and arg in ("-p", "--param") and i + 1 < len(args):
            name, sep, value = args[i + 1].partition(":=")
            if sep and name in names:
                out[name] = yaml.safe_load(value)
            i += 1
        elif in_ros and arg == "--params-file" and i + 1 < len(args):
            with open(args[i + 1], encoding="utf-8") as fh:
                tree = yaml.safe_load(fh) or {}
            for key in keys:
                section = (tree.get(key) or {}).get("ros__parameters") or {}
                out.update({n: section[n] for n in names if n in section})
            i += 1
        i += 1
    return out


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_plant proxy``.

    The plant-side (default) context is made on ``plant_domain_id`` (when given) with discovery
    ``LOCALHOST`` and no static peer, whatever the environment says; the node makes the cloud side's
    context from its parameters (:meth:`ProxyNode._open_cloud_side`).
    """
    start = _start_parameters(list(sys.argv[1:] if args is None else args), ("plant_domain_id",))
    plant = start.get("plant_domain_id", -1)
    if isinstance(plant, int) and not isinstance(plant, bool) and 0 <= plant <= LARGEST_VALID_DOMAIN:
        os.environ[DOMAIN_ID_ENV] = str(plant)  # (another value is refused by the parameter's rule)
    os.environ[RANGE_ENV] = "LOCALHOST"
    os.environ.pop(PEERS_ENV, None)
    return run_node(ProxyNode, args)


if __name__ == "__main__":
    sys.exit(main())
