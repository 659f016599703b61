"""``session.launch.py``: its arguments, their defaults, and a finite session (issue 12).

``launch`` and ``launch_ros`` are not available from PyPI, so the launch file is loaded against
recording stand-ins of the few classes it uses (each keeps the arguments it was built with); on
a real Jazzy install the real modules are used instead and the declared arguments are also read
through ``LaunchDescription.get_launch_arguments()`` (what ``ros2 launch --show-args`` prints).
Before the fix the file declared no argument and ``plant.yaml`` had ``steps: 0``.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path
from typing import Any

import pytest
import yaml

REQUIRED = {"model_file", "scenario", "mechanism", "horizon", "steps", "rekey_every", "solver", "record",
            "eavesdrop", "bag_path"}


class _Built:
    """Stand-in of a launch class: keeps its constructor arguments."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.kwargs = kwargs


_STUBS = {
    "launch": ["LaunchDescription"],
    "launch.actions": ["DeclareLaunchArgument", "EmitEvent", "RegisterEventHandler", "SetEnvironmentVariable"],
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


def _yaml(package: str, node: str) -> dict[str, Any]:
    return yaml.safe_load((_share(package) / "config" / f"{node}.yaml").read_text())[node]["ros__parameters"]


@pytest.fixture
def launch_file(monkeypatch):
    """The installed launch file as a module (against stand-ins when launch is not installed)."""
    stubs: dict[str, dict[str, type]] = {}
    if not _real_launch():
        for name, classes in _STUBS.items():
            module = types.ModuleType(name)
            stubs[name] = {c: type(c, (_Built,), {}) for c in classes}
            module.__dict__.update(stubs[name])
            monkeypatch.setitem(sys.modules, name, module)
    path = _share("mpc_privacy_attack") / "launch" / "session.launch.py"
    spec = importlib.util.spec_from_file_location("session_launch_under_test", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, stubs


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


def test_launch_declares_every_argument_with_the_yaml_defaults(launch_file):
    module, stubs = launch_file
    if not stubs:  # a real Jazzy install: what --show-args prints
        names = {a.name: a.default_value for a in module.generate_launch_description().get_launch_arguments()}
        assert REQUIRED <= set(names)
        return
    declared = {e.args[0]: e.kwargs for e in _stub_entities(module, stubs)
                if isinstance(e, stubs["launch.actions"]["DeclareLaunchArgument"])}
    assert set(declared) == REQUIRED
    plant, proxy = _yaml("mpc_privacy_plant", "plant"), _yaml("mpc_privacy_plant", "proxy")
    cloud, recorder = _yaml("mpc_privacy_cloud", "cloud"), _yaml("mpc_privacy_attack", "recorder")
    expected = {"model_file": plant["model_file"], "scenario": plant["scenario"], "mechanism": proxy["mechanism"],
                "horizon": str(proxy["horizon"]), "steps": str(plant["steps"]),
                "rekey_every": str(proxy["rekey_every"]), "solver": cloud["solver"], "bag_path": recorder["bag_path"],
                "record": "true", "eavesdrop": "true"}
    assert {name: kw["default_value"] for name, kw in declared.items()} == expected
    assert all(kw["description"] for kw in declared.values())
    assert proxy["mechanism"] in declared["mechanism"]["choices"] and "dense_full" in declared["mechanism"]["choices"]


def test_a_launched_session_is_finite_and_every_argument_reaches_its_node(launch_file):
    module, stubs = launch_file
    if not stubs:
        pytest.skip("structure checked against the stand-ins only")
    entities = _stub_entities(module, stubs)
    ros = stubs["launch_ros.actions"]
    nodes = {e.kwargs["executable"]: e for e in entities if isinstance(e, ros["Node"] | ros["LifecycleNode"])}
    assert set(nodes) == {"cloud", "proxy", "plant", "eavesdropper", "recorder"}

    def overrides(exe: str) -> dict[str, Any]:
        params = nodes[exe].kwargs["parameters"]
        assert isinstance(params[0], str) and params[0].endswith(f"config/{exe}.yaml")  # the YAML file first
        return {k: (v if isinstance(v, bool) else _config_name(v)) for d in params[1:] for k, v in d.items()}

    assert overrides("plant") == {"model_file": "model_file", "scenario": "scenario", "steps": "steps",
                                  "wait_for_recorder": "record"}
    assert overrides("proxy") == {"autostart": False, "model_file": "model_file", "scenario": "scenario",
                                  "mechanism": "mechanism", "horizon": "horizon", "rekey_every": "rekey_every"}
    assert overrides("cloud") == {"solver": "solver"}
    assert overrides("recorder") == {"bag_path": "bag_path"}
    # The proxy is managed: launch_ros drives configure and activate (its own autostart is off).
    assert isinstance(nodes["proxy"], ros["LifecycleNode"]) and nodes["proxy"].kwargs["autostart"] is True
    for exe, switch in (("recorder", "record"), ("eavesdropper", "eavesdrop")):
        condition = nodes[exe].kwargs["condition"]
        assert isinstance(condition, stubs["launch.conditions"]["IfCondition"]) and _config_name(condition) == switch
    # Finite: the plant's exit shuts the launch down, and the plant's default is a finite number of steps.
    handlers = [e.args[0] for e in entities if isinstance(e, stubs["launch.actions"]["RegisterEventHandler"])]
    on_plant = [h for h in handlers if h.kwargs.get("target_action") is nodes["plant"]]
    assert len(on_plant) == 1
    (emit,) = on_plant[0].kwargs["on_exit"]
    assert isinstance(emit.kwargs["event"], stubs["launch.events"]["Shutdown"])
    assert int(_yaml("mpc_privacy_plant", "plant")["steps"]) > 0


def test_the_recorder_yaml_has_a_size_limit():
    recorder = _yaml("mpc_privacy_attack", "recorder")
    assert int(recorder["max_bag_size"]) > 0 and float(recorder["max_duration"]) >= 0
