"""Launch a whole session as separate processes on one host of a real ROS 2 Jazzy install.

    ros2 launch mpc_privacy_attack session.launch.py --show-args
    ros2 launch mpc_privacy_attack session.launch.py mechanism:=dense horizon:=10 steps:=200
    ros2 launch mpc_privacy_attack session.launch.py record:=false eavesdrop:=false steps:=0
    ros2 launch mpc_privacy_attack session.launch.py plant_domain_id:=21 cloud_domain_id:=22

Two DDS domains (issue 14). The *plant domain* (``plant_domain_id``: plant, proxy, plant-side
recorder) never leaves this host (``LOCALHOST``, no static peer); the *cloud domain*
(``cloud_domain_id``: the proxy's cloud-facing node, cloud, eavesdropper, cloud-side recorder)
carries only the cloud topics. The proxy is the gateway: one process, one rclpy context per
domain. Defaults: the plant domain is ``ROS_DOMAIN_ID`` (else a free one), the cloud domain a free
one other than the plant's (:func:`mpc_privacy_cloud.ros.domains.resolve_domain_pair`, evaluated
when the launch file is loaded). The same processes on two hosts: ``plant_host.launch.py`` and
``cloud_host.launch.py`` (which reuse the pieces of this file).

Each node reads its YAML file from its package's share/config directory; the launch arguments
override it, and their defaults are read from those same files (one place for every default).
The session is finite by default: the plant exits after ``steps`` steps (``plant.yaml``: 500) and
its exit shuts the launch down (the other nodes get SIGINT and exit 0; the recorders close their
bags). ``steps:=0`` runs until Ctrl-C. With ``record`` the plant waits for the plant-side recorder
before step 0 (``wait_for_recorder``); the recorders write ``<bag_path>/plant`` (states and inputs,
the ground truth) and ``<bag_path>/cloud`` (exactly what the cloud saw), ``bag_path`` '' =
``runs/bag-<timestamp>``; ``mpc-privacy analyze <bag_path>`` reads both.

The proxy is a managed node: launch_ros' ``LifecycleNode(autostart=True)`` (launch_ros 0.26.7 and
later in Jazzy) configures and activates it through its lifecycle services, which are on the plant
domain (the launch process's own ROS node is put there, :func:`launch_on_plant_domain`; so is
``ros2 lifecycle set /proxy ...`` with ``ROS_DOMAIN_ID`` = the plant domain), so its own
``autostart`` parameter is false here.
"""

from __future__ import annotations

import os
from typing import Any

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.parameter_descriptions import ParameterValue

from mpc_privacy_cloud.qp import QP_BACKENDS
from mpc_privacy_cloud.ros.domains import DISCOVERY_RANGES, PROFILE_ENV_VARS, loopback_profile, resolve_domain_pair
from mpc_privacy_plant.mechanisms import MECHANISMS

#: launch argument -> (package, node whose YAML file holds the default, parameter, type, description)
ARGUMENTS: dict[str, tuple[str, str, str, type, str]] = {
    "model_file": ("mpc_privacy_plant", "plant", "model_file", str,
                   "YAML model file of plant and proxy ('' = the built-in quadruple tank)"),
    "scenario": ("mpc_privacy_plant", "plant", "scenario", str,
                 "disturbance scenario of plant and proxy ('' = the model file's own)"),
    "mechanism": ("mpc_privacy_plant", "proxy", "mechanism", str, "privacy mechanism of the proxy"),
    "horizon": ("mpc_privacy_plant", "proxy", "horizon", int, "prediction horizon N"),
    "steps": ("mpc_privacy_plant", "plant", "steps", int,
              "steps of the session; the launch ends after them (0 = run until Ctrl-C)"),
    "rekey_every": ("mpc_privacy_plant", "proxy", "rekey_every", int,
                    "renew the key every this many instances (0 = never)"),
    "solver": ("mpc_privacy_cloud", "cloud", "solver", str, "QP back-end of the cloud"),
    "bag_path": ("mpc_privacy_attack", "recorder", "bag_path", str,
                 "the session's bag directory: <bag_path>/plant and <bag_path>/cloud ('' = "
                 "runs/bag-<timestamp>); never overwritten"),
    "cloud_discovery_range": ("mpc_privacy_plant", "proxy", "cloud_discovery_range", str,
                              "ROS_AUTOMATIC_DISCOVERY_RANGE of the cloud domain (the plant domain is "
                              "always LOCALHOST)"),
    "cloud_static_peers": ("mpc_privacy_plant", "proxy", "cloud_static_peers", str,
                           "ROS_STATIC_PEERS of the cloud domain (';'-separated; the other host's address)"),
}
#: on/off launch arguments (not node parameters): default and description.
SWITCHES: dict[str, tuple[str, str]] = {
    "record": ("true", "run the recorders (the plant then waits for the plant-side one before step 0)"),
    "eavesdrop": ("true", "run the eavesdropper (the live attack on what the cloud sees)"),
}
#: The two domains (launch arguments; defaults picked when the file is loaded, see :func:`default_domains`).
DOMAINS: dict[str, str] = {
    "plant_domain_id": "DDS domain of the plant side: plant, proxy, plant-side recorder (this host only)",
    "cloud_domain_id": "DDS domain of the cloud side: the proxy's cloud-facing node, cloud, eavesdropper, "
                       "cloud-side recorder (only the cloud topics); the same on both hosts",
}
#: The arguments of the whole system on one host (this file).
SESSION_ARGUMENTS = (*ARGUMENTS, *SWITCHES, *DOMAINS)


def _config(package: str, name: str) -> str:
    return os.path.join(get_package_share_directory(package), "config", f"{name}.yaml")


def _yaml_default(package: str, name: str, parameter: str) -> Any:
    """The value of ``parameter`` in the node's YAML file (the node's default for a launched session)."""
    with open(_config(package, name), encoding="utf-8") as f:
        return yaml.safe_load(f)[name]["ros__parameters"][parameter]


def _choices(argument: str) -> list[str] | None:
    """Allowed values of an argument, when there is a closed list."""
    if argument == "scenario":
        return ["", "authors", "paper"]
    if argument == "solver":
        return list(QP_BACKENDS)
    if argument == "mechanism":
        return list(MECHANISMS)
    if argument == "cloud_discovery_range":
        return list(DISCOVERY_RANGES)
    if argument in SWITCHES:
        return ["true", "false"]
    return None


def _text(value: Any) -> str:
    return ("true" if value else "false") if isinstance(value, bool) else str(value)


def default_domains() -> dict[str, str]:
    """Default plant and cloud domains: ``ROS_DOMAIN_ID`` (else a free one) and a free one other than it.

    The launch process holds the claims (:mod:`mpc_privacy_cloud.ros.domains`) while it runs.
    """
    plant, cloud = resolve_domain_pair()
    return {"plant_domain_id": str(plant), "cloud_domain_id": str(cloud)}


def declare_arguments(names: tuple[str, ...] = SESSION_ARGUMENTS,
                      domains: dict[str, str] | None = None) -> list[DeclareLaunchArgument]:
    """One ``DeclareLaunchArgument`` per name of ``names``, defaults from the nodes' YAML files
    (the domains' from ``domains``, default :func:`default_domains`)."""
    declared = [DeclareLaunchArgument(name, default_value=_text(_yaml_default(pkg, node, param)),
                                      description=text, choices=_choices(name))
                for name, (pkg, node, param, _type, text) in ARGUMENTS.items() if name in names]
    declared += [DeclareLaunchArgument(name, default_value=default, description=text, choices=_choices(name))
                 for name, (default, text) in SWITCHES.items() if name in names]
    if any(name in names for name in DOMAINS):
        defaults = domains if domains is not None else default_domains()
        declared += [DeclareLaunchArgument(name, default_value=defaults[name], description=text)
                     for name, text in DOMAINS.items() if name in names]
    return declared


def _value(argument: str) -> ParameterValue:
    """The launch argument as a typed parameter value (a string stays a string, also when empty)."""
    value_type = ARGUMENTS[argument][3] if argument in ARGUMENTS else int
    return ParameterValue(LaunchConfiguration(argument), value_type=value_type)


def plant_env() -> dict[Any, Any]:
    """Environment of a plant-side process: the plant domain, this host only (discovery LOCALHOST, no
    static peer, and a Fast DDS profile whose only transports are UDP on 127.0.0.1 and shared memory)."""
    return {"ROS_DOMAIN_ID": LaunchConfiguration("plant_domain_id"), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
            "ROS_STATIC_PEERS": "", PROFILE_ENV_VARS[0]: str(loopback_profile())}


def cloud_env() -> dict[Any, Any]:
    """Environment of a cloud-side process: the cloud domain with its own discovery settings."""
    return {"ROS_DOMAIN_ID": LaunchConfiguration("cloud_domain_id"),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": LaunchConfiguration("cloud_discovery_range"),
            "ROS_STATIC_PEERS": LaunchConfiguration("cloud_static_peers")}


def launch_on_plant_domain(context: Any) -> list[Any]:
    """Put the launch process's own ROS node (created on first use, e.g. by ``LifecycleNode``) on the
    plant domain, this host only: it drives the proxy's lifecycle services, which are there."""
    os.environ["ROS_DOMAIN_ID"] = LaunchConfiguration("plant_domain_id").perform(context)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_STATIC_PEERS", None)
    return []


def _stop_if_failed(event: Any, context: Any) -> list[EmitEvent] | None:
    """A node that exits with a non-zero code (a refused parameter, an existing bag path) ends the launch."""
    if event.returncode == 0:
        return None
    return [EmitEvent(event=Shutdown(reason=f"{event.action.name} exited with code {event.returncode}"))]


def _recorder(side: str, env: dict[Any, Any]) -> Node:
    return Node(package="mpc_privacy_attack", executable="recorder", name="recorder", output="screen",
                parameters=[_config("mpc_privacy_attack", "recorder"), {"bag_path": _value("bag_path"),
                                                                        "side": side}],
                additional_env=env, condition=IfCondition(LaunchConfiguration("record")))


def plant_side() -> list[Any]:
    """Plant, proxy (managed; the gateway) and the plant-side recorder, on the plant domain; then the
    handler that ends the launch after the plant's last step."""
    plant = Node(package="mpc_privacy_plant", executable="plant", name="plant", output="screen",
                 parameters=[_config("mpc_privacy_plant", "plant"), {
                     "model_file": _value("model_file"), "scenario": _value("scenario"),
                     "steps": _value("steps"),
                     "wait_for_recorder": ParameterValue(LaunchConfiguration("record"), value_type=bool)}],
                 additional_env=plant_env())
    proxy = LifecycleNode(package="mpc_privacy_plant", executable="proxy", name="proxy", namespace="",
                          autostart=True, output="screen", additional_env=plant_env(),
                          parameters=[_config("mpc_privacy_plant", "proxy"), {
                              "autostart": False, "model_file": _value("model_file"),
                              "scenario": _value("scenario"), "mechanism": _value("mechanism"),
                              "horizon": _value("horizon"), "rekey_every": _value("rekey_every"),
                              "plant_domain_id": _value("plant_domain_id"),
                              "cloud_domain_id": _value("cloud_domain_id"),
                              "cloud_discovery_range": _value("cloud_discovery_range"),
                              "cloud_static_peers": _value("cloud_static_peers")}])
    return [OpaqueFunction(function=launch_on_plant_domain), proxy, plant, _recorder("plant", plant_env()),
            # A finite session: when the plant has done its steps (and exited), everything stops.
            RegisterEventHandler(OnProcessExit(target_action=plant, on_exit=[
                EmitEvent(event=Shutdown(reason="the plant finished its steps"))]))]


def cloud_side() -> list[Any]:
    """Cloud, eavesdropper and the cloud-side recorder, on the cloud domain."""
    return [
        Node(package="mpc_privacy_cloud", executable="cloud", name="cloud", output="screen",
             parameters=[_config("mpc_privacy_cloud", "cloud"), {"solver": _value("solver")}],
             additional_env=cloud_env()),
        Node(package="mpc_privacy_attack", executable="eavesdropper", name="eavesdropper", output="screen",
             parameters=[_config("mpc_privacy_attack", "eavesdropper")], additional_env=cloud_env(),
             condition=IfCondition(LaunchConfiguration("eavesdrop"))),
        _recorder("cloud", cloud_env()),
    ]


def stop_on_failure() -> RegisterEventHandler:
    """A node that cannot run (its one ERROR line says why) ends the launch."""
    return RegisterEventHandler(OnProcessExit(on_exit=_stop_if_failed))


def generate_launch_description() -> LaunchDescription:
    """The whole system on this host: the plant side and the cloud side, each a process per node."""
    return LaunchDescription([*declare_arguments(), *plant_side(), *cloud_side(), stop_on_failure()])
