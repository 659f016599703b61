"""The five executables as separate processes, started in different orders (issue 12).

Whatever the order, the plant starts step 0 only when the proxy reports on ``/proxy/ready`` that a
cloud has matched and the recorder reports on ``/recorder/ready`` that it has matched every
session publisher (plus ``start_settle``): the bag then holds every ``/plant/state`` and
``/plant/control`` of steps 0..K-1, every instance and solution, the structure, and no input of
the run is a fallback. Before the fix, in the README's order, the recorder missed state 0 and
step 0 was held for the 2 s deadline in 2 of 5 runs.

Why these orders cover the start-order dependencies (120 permutations would take 30 minutes):
the plant waits for the proxy, the proxy for the cloud, the plant for the recorder; the
eavesdropper waits for nobody, but it subscribes the instances and the structure like a cloud
does, so a proxy that took any instance subscriber for a cloud would start too early when the
eavesdropper comes before the cloud. The README order (cloud, proxy, plant, eavesdropper,
recorder) and its reverse put each dependent pair (plant/proxy, proxy/cloud, plant/recorder,
plant/cloud, eavesdropper/cloud) in both orders; "plant first" has the plant wait for all four;
"cloud last" has the proxy see the eavesdropper and the recorder long before any cloud;
"recorder last" has a complete loop (cloud, proxy, plant) that must still wait for the recorder.
"""

from __future__ import annotations

import os
import re
import subprocess
import time
from pathlib import Path

import pytest
from conftest import TEST_DOMAIN_ID
from process_helpers import stop_process

pytestmark = [pytest.mark.ros, pytest.mark.slow]

K = 30  # steps of each run (lockstep)
N = 5  # horizon
PACKAGES = {"cloud": "mpc_privacy_cloud", "proxy": "mpc_privacy_plant", "plant": "mpc_privacy_plant",
            "eavesdropper": "mpc_privacy_attack", "recorder": "mpc_privacy_attack"}
#: The line each executable logs once its node (publishers, subscriptions) exists.
UP = {"cloud": "cloud node up", "proxy": "activated", "plant": "plant node up",
      "eavesdropper": "eavesdropper node up", "recorder": "recorder node up"}
ORDERS = {
    "readme": ("cloud", "proxy", "plant", "eavesdropper", "recorder"),
    "reverse": ("recorder", "eavesdropper", "plant", "proxy", "cloud"),
    "plant_first": ("plant", "recorder", "cloud", "eavesdropper", "proxy"),
    "cloud_last": ("proxy", "eavesdropper", "recorder", "plant", "cloud"),
    "recorder_last": ("plant", "proxy", "cloud", "eavesdropper", "recorder"),
}


def _start(exe: str, log: Path, *overrides: str) -> subprocess.Popen:
    """Start ``exe`` from its installed location with its package's YAML file and ``-p`` overrides."""
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    pkg = PACKAGES[exe]
    cmd = [str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe), "--ros-args",
           "--params-file", str(Path(get_package_share_directory(pkg)) / "config" / f"{exe}.yaml")]
    for o in overrides:
        cmd += ["-p", o]
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(TEST_DOMAIN_ID))
    with log.open("wb") as out:
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def _wait_for_text(path: Path, text: str, proc: subprocess.Popen, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in path.read_text(errors="replace"):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("order", list(ORDERS), ids=list(ORDERS))
def test_any_start_order_gives_a_complete_bag_and_no_fallback(order, tmp_path):
    from mpc_privacy_attack.bag import read_session
    from mpc_privacy_msgs.msg import ControlInput

    bag = tmp_path / "bag"
    # solution_timeout 5 s (default 1 s) and the plant's deadline 10 s (default 2 s): the cloud's
    # first answer includes adopting the structure (Hessian check, solver set-up, refiner
    # factorisation) in a process that has just started, and under make test's -n auto five such
    # processes share two cores with another worker: the default deadlines there measure the
    # machine's load, not the start order this test is about (measured in CI, cloud_last: the first
    # answer after 1.5 s and after ~2 s, every later one within milliseconds). A late answer is still
    # a fallback or a held input, and both are asserted absent.
    overrides = {"cloud": [], "eavesdropper": [], "proxy": [f"horizon:={N}", "solution_timeout:=5.0"],
                 "plant": [f"steps:={K}", "wait_for_recorder:=true", "deadline:=10.0"],
                 "recorder": [f"bag_path:={bag}"]}
    logs = {name: tmp_path / f"{name}.log" for name in PACKAGES}
    procs: dict[str, subprocess.Popen] = {}
    codes: dict[str, int] = {}
    try:
        for name in ORDERS[order]:
            procs[name] = _start(name, logs[name], *overrides[name])
            # The next one starts once this one's node exists (so the order is the order of the nodes).
            assert _wait_for_text(logs[name], UP[name], procs[name], timeout=60.0), (
                f"{name} did not come up: {logs[name].read_text(errors='replace')[-2000:]}")
        # The plant ends by itself after K steps (finite by default) with exit code 0.
        codes["plant"] = procs["plant"].wait(timeout=120)
        time.sleep(0.5)  # the recorder takes the last messages
        for name in ("eavesdropper", "cloud", "proxy", "recorder"):  # the recorder last
            codes[name] = stop_process(procs[name])
    finally:
        for proc in procs.values():
            stop_process(proc)
    text = {name: path.read_text(errors="replace") for name, path in logs.items()}
    assert codes == dict.fromkeys(codes, 0), (codes, {n: t[-1500:] for n, t in text.items()})
    for name, log in text.items():
        assert "Traceback" not in log and "[ERROR]" not in log, (name, log[-3000:])
    # No fallback at start: the plant held nothing, the proxy never fell back.
    assert f"plant finished {K} steps (0 held inputs)" in text["plant"], text["plant"]
    assert "starting step 0" in text["plant"] and "start_timeout" not in text["plant"], text["plant"]
    assert not re.search(r"fallback|no answer in time", text["proxy"]), text["proxy"]

    data = read_session(bag)
    assert [s["step"] for s in data.states] == list(range(K)), data.counts
    assert [u["step"] for u in data.inputs] == list(range(K)), data.counts
    assert [u["source"] for u in data.inputs] == [ControlInput.SOURCE_MPC] * K
    assert sorted(i.index for i in data.instances) == list(range(K))
    assert sorted(s.instance for s in data.solutions) == list(range(K))
    assert all(s.ok for s in data.solutions)  # SOLVED or ALMOST_SOLVED
    assert len(data.structures) == 1
    assert data.structures[0].mechanism == "affine_permuted" and data.structures[0].horizon == N
    assert {i.key_id for i in data.instances} == {data.structures[0].key_id}


def test_plant_alone_starts_after_start_timeout_with_one_warning(tmp_path):
    """No proxy: step 0 comes after ``start_timeout``, one WARN line says what was missing; then
    every input is a hold and the plant still ends after its steps with exit code 0."""
    log = tmp_path / "plant.log"
    began = time.monotonic()
    proc = _start("plant", log, "steps:=3", "deadline:=0.2", "start_timeout:=2.0")
    try:
        code = proc.wait(timeout=60)
    finally:
        stop_process(proc)
    elapsed = time.monotonic() - began
    text = log.read_text(errors="replace")
    assert code == 0, text
    warnings = [line for line in text.splitlines() if "start_timeout" in line]
    assert len(warnings) == 1 and "[WARN]" in warnings[0] and "/proxy/ready" in warnings[0], text
    assert "plant finished 3 steps (3 held inputs)" in text, text
    assert elapsed >= 2.0 + 3 * 0.2, elapsed
