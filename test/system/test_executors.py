"""Executors (issue 17): ``EventsExecutor`` for every executable and the in-process session, the
``SingleThreadedExecutor`` kept as an option; both run the same closed loop."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_cloud.ros.main import EXECUTOR_ENV, executor_kind

pytestmark = pytest.mark.ros


def test_executor_kind_argument_then_environment_then_events(monkeypatch):
    monkeypatch.delenv(EXECUTOR_ENV, raising=False)
    assert executor_kind() == "events"
    monkeypatch.setenv(EXECUTOR_ENV, "single")
    assert executor_kind() == "single"
    assert executor_kind("events") == "events"  # an explicit choice wins over the environment
    monkeypatch.setenv(EXECUTOR_ENV, "multi")
    with pytest.raises(ValueError, match=f"{EXECUTOR_ENV} = 'multi': use one of events, single"):
        executor_kind()
    with pytest.raises(ValueError, match="executor = 'fast'"):
        executor_kind("fast")


def test_make_executor_builds_the_chosen_kind(ros_context):
    from rclpy.executors import SingleThreadedExecutor

    from mpc_privacy_cloud.ros.main import make_executor

    single = make_executor("single", context=ros_context)
    events = make_executor("events", context=ros_context)
    try:
        assert isinstance(single, SingleThreadedExecutor)
        assert type(events).__name__ == "EventsExecutor"
    finally:
        single.shutdown()
        events.shutdown()


def test_both_executors_run_the_same_closed_loop(tmp_path):
    """Same seed, lockstep plant: the events and the single-threaded executor apply the same inputs
    to the last bit (the executor changes when callbacks run, never what they compute), with every
    step answered by the cloud and no callback error."""
    from mpc_privacy_attack.system.session import SessionConfig, run_session

    logs = {}

    for kind in ("events", "single"):
        def keep(nodes: dict, kind: str = kind) -> None:
            logs[kind] = (np.array(nodes["plant"].log.u), list(nodes["plant"].log.source))

        summary = run_session(SessionConfig(horizon=5, steps=25, seed=3, record=False, eavesdrop=True,
                                            executor=kind, domain_id=TEST_DOMAIN_ID, progress=False,
                                            cloud_solver="daqp"),
                              tmp_path / kind, observer=keep)
        assert summary["steps"] == 25 and summary["fallbacks"] == 0, summary
        assert summary["callback_errors"] == {}
        assert summary["attack"]["skipped"] == {}
    assert np.array_equal(logs["events"][0], logs["single"][0])
    assert logs["events"][1] == logs["single"][1]


def _executable(pkg: str, exe: str) -> Path:
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix(pkg)) / "lib" / pkg / exe


def test_an_unknown_executor_in_the_environment_is_one_error_line():
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(TEST_DOMAIN_ID),
               **{EXECUTOR_ENV: "turbo"})
    proc = subprocess.run([str(_executable("mpc_privacy_cloud", "cloud"))], env=env, capture_output=True,
                          text=True, timeout=60)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 2, text
    errors = [line for line in text.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "turbo" in errors[0] and "events, single" in errors[0], text
    assert "Traceback" not in text


@pytest.mark.parametrize("kind", ["events", "single"])
def test_the_plant_timer_holds_on_a_missing_input_under_either_executor(ros_context, kind):
    """Timers run under both executors: a plant whose inputs never come holds its safe input at
    each deadline (the lockstep deadline is checked by the plant's timer)."""
    from rclpy.parameter import Parameter
    from ros_helpers import spin_until

    from mpc_privacy_cloud.ros.main import make_executor
    from mpc_privacy_plant.plant_node import PlantNode

    plant = PlantNode(context=ros_context, autostart=True, parameter_overrides=[
        Parameter("wait_for_peers", value=False), Parameter("deadline", value=0.05), Parameter("steps", value=4)])
    executor = make_executor(kind, context=ros_context)
    executor.add_node(plant)
    try:
        assert spin_until(executor, lambda: plant.done, timeout=20.0)
    finally:
        executor.shutdown()
        plant.destroy_node()
    assert plant.log.holds == 4 and len(plant.log.u) == 4


def test_the_ros_overhead_bench_section_runs_quick(tmp_path):
    """The bench section of issue 17 (quick sizes): every figure is there, the five processes all
    exit 0, nothing is skipped by the eavesdropper, and the long run keeps its plant log bounded."""
    from dataclasses import replace

    from mpc_privacy_attack.studies.bench import BenchConfig, format_table, run_bench

    results = run_bench(tmp_path / "b.json", config=replace(BenchConfig.quick(), sections=("ros_overhead",)))
    assert "ros_overhead" not in (results.get("errors") or {}), results.get("errors")
    sec = results["ros_overhead"]
    for N, row in sec["overhead"].items():
        assert row["inprocess_ms"] > 0 and row["events"]["latency_ms"] > 0 and row["single"]["latency_ms"] > 0, N
        assert sec["eavesdropper"][N]["skipped"] == [{}] * len(sec["eavesdropper"][N]["skipped"])
    assert sec["processes"], "no five-process run"
    for name, run in sec["processes"].items():
        assert set(run["exit_codes"].values()) == {0}, (name, run["exit_codes"])
        assert run["rate_steps_per_s"] and run["rate_steps_per_s"] > 0, name
    assert sec["long_session"]["steps"] == sec["sizes"]["long_steps"]
    mem = sec["long_run_memory"]
    assert mem["plant_log_entries"] <= mem["plant_log_capacity"] < mem["steps"]
    assert "ROS overhead" in format_table(results)
