"""The launch files: their arguments, their defaults, a finite session (issue 12), two domains (issue 14).

``launch`` and ``launch_ros`` are not available from PyPI, so each launch file is loaded against
recording stand-ins of the few classes it uses (each keeps the arguments it was built with); on
a real Jazzy install the real modules are used instead and the declared arguments are also read
through ``LaunchDescription.get_launch_arguments()`` (what ``ros2 launch --show-args`` prints).
Before issue 12 the file declared no argument and ``plant.yaml`` had ``steps: 0``; before issue 14
every node shared one domain and there were no host launch files (``plant_host.launch.py``:
plant, proxy, plant-side recorder; ``cloud_host.launch.py``: cloud, eavesdropper, cloud-side
recorder). The files are taken from the installed share directory, or from the source tree when
the workspace has not been rebuilt since they were added.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import types
from pathlib import Path
from typing import Any

import pytest
import yaml

SESSION = {"model_file", "scenario", "mechanism", "horizon", "steps", "rekey_every", "solver", "record",
           "eavesdrop", "bag_path", "plant_domain_id", "cloud_domain_id", "cloud_discovery_range",
           "cloud_static_peers"}
PLANT_HOST = SESSION - {"solver", "eavesdrop"}
CLOUD_HOST = {"solver", "bag_path", "record", "eavesdrop", "cloud_domain_id", "cloud_discovery_range",
              "cloud_static_peers"}
PLANT_SIDE, CLOUD_SIDE = {"plant", "proxy", "recorder:plant"}, {"cloud", "eavesdropper", "recorder:cloud"}


class _Built:
    """Stand-in of a launch class: keeps its constructor arguments."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.kwargs = kwargs


_STUBS = {
    "launch": ["LaunchDescription"],
    "launch.actions": ["DeclareLaunchArgument", "EmitEvent", "OpaqueFunction", "RegisterEventHandler",
                       "SetEnvironmentVariable"],
    "launch.conditions": ["IfCondition"],
    "launch.event_handlers": ["OnProcessExit"],
    "launch.events": ["Shutdown"],
    "launch.substitutions": ["LaunchConfiguration"],
    "launch_ros": [],
    "launch_ros.actions": ["LifecycleNode", "Node"],
    "launch_ros.parameter_descriptions": ["ParameterValue"],
}


def _real_launch() -> bool:
    try:
        import launch  # noqa: F401
        import launch_ros.actions  # noqa: F401
    except ImportError:
        return False
    return True


def _share(package: str) -> Path:
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory(package))


def _launch_path(name: str) -> Path:
    installed = _share("mpc_privacy_attack") / "launch" / name
    if installed.exists():
        return installed
    return Path(__file__).resolve().parents[2] / "mpc_privacy_attack" / "launch" / name  # not rebuilt yet


def _yaml(package: str, node: str) -> dict[str, Any]:
    return yaml.safe_load((_share(package) / "config" / f"{node}.yaml").read_text())[node]["ros__parameters"]


@pytest.fixture
def load(monkeypatch):
    """``load(name)``: the launch file as a module (against stand-ins when launch is not installed)."""
    stubs: dict[str, dict[str, type]] = {}
    if not _real_launch():
        for name, classes in _STUBS.items():
            module = types.ModuleType(name)
            stubs[name] = {c: type(c, (_Built,), {}) for c in classes}
            module.__dict__.update(stubs[name])
            monkeypatch.setitem(sys.modules, name, module)

    def loader(name: str):
        spec = importlib.util.spec_from_file_location(f"{name.split('.')[0]}_launch_under_test", _launch_path(name))
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return loader, stubs


def _stub_entities(module, stubs) -> list[_Built]:
    description = module.generate_launch_description()
    assert isinstance(description, stubs["launch"]["LaunchDescription"])
    return list(description.args[0])


def _config_name(entity: _Built) -> Any:
    """The LaunchConfiguration name behind a parameter value (ParameterValue(LaunchConfiguration(x)))."""
    value = entity
    while isinstance(value, _Built) and value.args:
        value = value.args[0]
    return value


def _declared(module, stubs) -> dict[str, dict[str, Any]]:
    return {e.args[0]: e.kwargs for e in _stub_entities(module, stubs)
            if isinstance(e, stubs["launch.actions"]["DeclareLaunchArgument"])}


def _nodes(entities: list[_Built], stubs) -> dict[str, _Built]:
    """The nodes by executable (the recorders as ``recorder:<side>``)."""
    ros = stubs["launch_ros.actions"]
    out = {}
    for e in entities:
        if isinstance(e, ros["Node"] | ros["LifecycleNode"]):
            name = e.kwargs["executable"]
            if name == "recorder":
                name += ":" + next(d["side"] for d in e.kwargs["parameters"][1:] if "side" in d)
            out[name] = e
    return out


def _env(node: _Built) -> dict[str, Any]:
    return {k: v if isinstance(v, str) else _config_name(v) for k, v in node.kwargs["additional_env"].items()}


@pytest.mark.parametrize(("name", "expected"), [("session.launch.py", SESSION), ("plant_host.launch.py", PLANT_HOST),
                                                ("cloud_host.launch.py", CLOUD_HOST)])
def test_launch_declares_every_argument_with_the_yaml_defaults(load, name, expected, monkeypatch):
    loader, stubs = load
    monkeypatch.setenv("ROS_DOMAIN_ID", "155")  # the plant domain's default (the cloud host's: its domain)
    module = loader(name)
    if not stubs:  # a real Jazzy install: what --show-args prints
        names = {a.name: a.default_value for a in module.generate_launch_description().get_launch_arguments()}
        assert expected <= set(names)
        return
    declared = _declared(module, stubs)
    assert set(declared) == expected
    plant, proxy = _yaml("mpc_privacy_plant", "plant"), _yaml("mpc_privacy_plant", "proxy")
    cloud, recorder = _yaml("mpc_privacy_cloud", "cloud"), _yaml("mpc_privacy_attack", "recorder")
    defaults = {"model_file": plant["model_file"], "scenario": plant["scenario"], "mechanism": proxy["mechanism"],
                "horizon": str(proxy["horizon"]), "steps": str(plant["steps"]),
                "rekey_every": str(proxy["rekey_every"]), "solver": cloud["solver"], "bag_path": recorder["bag_path"],
                "record": "true", "eavesdrop": "true", "cloud_discovery_range": proxy["cloud_discovery_range"],
                "cloud_static_peers": proxy["cloud_static_peers"]}
    got = {n: kw["default_value"] for n, kw in declared.items()}
    assert {n: v for n, v in got.items() if n not in ("plant_domain_id", "cloud_domain_id")} == \
        {n: v for n, v in defaults.items() if n in expected}
    assert all(kw["description"] for kw in declared.values())
    if name == "cloud_host.launch.py":
        assert got["cloud_domain_id"] == "155"  # ROS_DOMAIN_ID of the cloud host
    else:  # the plant domain is ROS_DOMAIN_ID, the cloud domain a distinct valid one
        assert got["plant_domain_id"] == "155"
        assert got["cloud_domain_id"] != "155" and 0 <= int(got["cloud_domain_id"]) <= 232
    if "mechanism" in declared:
        choices = declared["mechanism"]["choices"]
        assert proxy["mechanism"] in choices and "dense_full" in choices
    assert declared["cloud_discovery_range"]["choices"] == ["LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT"]


def test_a_launched_session_is_finite_and_every_argument_reaches_its_node(load):
    loader, stubs = load
    if not stubs:
        pytest.skip("structure checked against the stand-ins only")
    entities = _stub_entities(loader("session.launch.py"), stubs)
    ros = stubs["launch_ros.actions"]
    nodes = _nodes(entities, stubs)
    assert set(nodes) == PLANT_SIDE | CLOUD_SIDE

    def overrides(exe: str) -> dict[str, Any]:
        params = nodes[exe].kwargs["parameters"]
        base = exe.split(":")[0]
        assert isinstance(params[0], str) and params[0].endswith(f"config/{base}.yaml")  # the YAML file first
        return {k: (v if isinstance(v, bool | str) else _config_name(v)) for d in params[1:] for k, v in d.items()}

    assert overrides("plant") == {"model_file": "model_file", "scenario": "scenario", "steps": "steps",
                                  "wait_for_recorder": "record"}
    assert overrides("proxy") == {"autostart": False, "model_file": "model_file", "scenario": "scenario",
                                  "mechanism": "mechanism", "horizon": "horizon", "rekey_every": "rekey_every",
                                  "plant_domain_id": "plant_domain_id", "cloud_domain_id": "cloud_domain_id",
                                  "cloud_discovery_range": "cloud_discovery_range",
                                  "cloud_static_peers": "cloud_static_peers"}
    assert overrides("cloud") == {"solver": "solver"}
    assert overrides("recorder:plant") == {"bag_path": "bag_path", "side": "plant"}
    assert overrides("recorder:cloud") == {"bag_path": "bag_path", "side": "cloud"}
    # The proxy is managed: launch_ros drives configure and activate (its own autostart is off).
    assert isinstance(nodes["proxy"], ros["LifecycleNode"]) and nodes["proxy"].kwargs["autostart"] is True
    for exe, switch in (("recorder:plant", "record"), ("recorder:cloud", "record"), ("eavesdropper", "eavesdrop")):
        condition = nodes[exe].kwargs["condition"]
        assert isinstance(condition, stubs["launch.conditions"]["IfCondition"]) and _config_name(condition) == switch
    # Finite: the plant's exit shuts the launch down, and the plant's default is a finite number of steps.
    handlers = [e.args[0] for e in entities if isinstance(e, stubs["launch.actions"]["RegisterEventHandler"])]
    on_plant = [h for h in handlers if h.kwargs.get("target_action") is nodes["plant"]]
    assert len(on_plant) == 1
    (emit,) = on_plant[0].kwargs["on_exit"]
    assert isinstance(emit.kwargs["event"], stubs["launch.events"]["Shutdown"])
    assert int(_yaml("mpc_privacy_plant", "plant")["steps"]) > 0


def test_each_node_runs_on_its_side_of_the_boundary(load, monkeypatch):
    """Plant-side processes: the plant domain, LOCALHOST, no static peer; cloud-side: the cloud domain with the
    cloud's discovery settings; the launch process's own ROS node (the lifecycle client) on the plant domain."""
    loader, stubs = load
    if not stubs:
        pytest.skip("structure checked against the stand-ins only")
    for name, sides in (("session.launch.py", PLANT_SIDE | CLOUD_SIDE), ("plant_host.launch.py", PLANT_SIDE),
                        ("cloud_host.launch.py", CLOUD_SIDE)):
        entities = _stub_entities(loader(name), stubs)
        nodes = _nodes(entities, stubs)
        assert set(nodes) == sides, name
        for exe, node in nodes.items():
            env = _env(node)
            if exe in PLANT_SIDE:
                from mpc_privacy_cloud.ros.domains import loopback_profile

                assert env == {"ROS_DOMAIN_ID": "plant_domain_id", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                               "ROS_STATIC_PEERS": "", "FASTRTPS_DEFAULT_PROFILES_FILE": str(loopback_profile())}, \
                    (name, exe)
                assert "127.0.0.1" in loopback_profile().read_text()
            else:
                assert env == {"ROS_DOMAIN_ID": "cloud_domain_id",
                               "ROS_AUTOMATIC_DISCOVERY_RANGE": "cloud_discovery_range",
                               "ROS_STATIC_PEERS": "cloud_static_peers"}, (name, exe)
        opaque = [e for e in entities if isinstance(e, stubs["launch.actions"]["OpaqueFunction"])]
        if PLANT_SIDE <= sides:  # before any node: the launch process joins the plant domain
            assert len(opaque) == 1 and entities.index(opaque[0]) < min(entities.index(n) for n in nodes.values())
            configuration = stubs["launch.substitutions"]["LaunchConfiguration"]
            monkeypatch.setattr(configuration, "perform", lambda self, context: "155", raising=False)
            monkeypatch.setenv("ROS_STATIC_PEERS", "10.0.0.9")
            monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
            assert opaque[0].kwargs["function"](None) == []
            assert os.environ["ROS_DOMAIN_ID"] == "155" and os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
            assert "ROS_STATIC_PEERS" not in os.environ
        else:
            assert not opaque


def test_the_recorder_yaml_has_a_size_limit():
    recorder = _yaml("mpc_privacy_attack", "recorder")
    assert int(recorder["max_bag_size"]) > 0 and float(recorder["max_duration"]) >= 0
