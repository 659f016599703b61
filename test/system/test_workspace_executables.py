"""The five executables sit where ``ros2 run`` looks for them, and one starts and stops cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

EXECUTABLES = {
    "mpc_privacy_plant": ["plant", "proxy"],
    "mpc_privacy_cloud": ["cloud"],
    "mpc_privacy_attack": ["eavesdropper", "recorder"],
}


def _executable(pkg: str, exe: str) -> Path:
    """Resolve ``<prefix>/lib/<pkg>/<exe>`` the way ``ros2 run`` does (ament index → prefix)."""
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix(pkg)) / "lib" / pkg / exe


@pytest.mark.parametrize(("pkg", "exe"), [(p, e) for p, exes in EXECUTABLES.items() for e in exes])
def test_executable_is_in_the_ament_layout(pkg: str, exe: str):
    from ament_index_python.packages import get_package_share_directory, get_resource

    content, _ = get_resource("packages", pkg)  # the ament index marker exists
    assert content == ""
    path = _executable(pkg, exe)
    assert path.is_file(), path
    assert os.access(path, os.X_OK), f"{path} is not executable"
    share = Path(get_package_share_directory(pkg))
    assert (share / "package.xml").is_file()
    assert any((share / "config").glob("*.yaml")), f"{pkg} installs no config/*.yaml"


def test_interface_package_is_indexed():
    from ament_index_python.packages import get_resource

    content, _ = get_resource("rosidl_interfaces", "mpc_privacy_msgs")
    assert "msg/QPStructure.msg" in content


@pytest.mark.ros
def test_an_executable_starts_and_stops_on_sigint():
    env = dict(os.environ)  # carries ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the test domain
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    proc = subprocess.Popen(
        [str(_executable("mpc_privacy_cloud", "cloud"))],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 30
        assert proc.stdout is not None
        os.set_blocking(proc.stdout.fileno(), False)
        while time.monotonic() < deadline and not any("up" in line for line in lines):
            chunk = proc.stdout.readline()
            if chunk:
                lines.append(chunk)
            elif proc.poll() is not None:
                break
            else:
                time.sleep(0.05)
        assert any("up" in line for line in lines), "".join(lines)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.ros
def test_recorder_closes_its_bag_on_sigterm(tmp_path):
    bag = tmp_path / "bag"
    proc = subprocess.Popen([str(_executable("mpc_privacy_attack", "recorder")), "--ros-args", "-p",
                             f"bag_path:={bag}"], env=dict(os.environ), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(bag.glob("*.mcap")):
            time.sleep(0.05)
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert (bag / "metadata.yaml").is_file()  # closed cleanly: the bag is complete
