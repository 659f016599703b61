"""A recorder killed with SIGKILL leaves a bag that analysis still reads; damaged bags give a clear
error (issue 7)."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.bag import BagError, read_session
from mpc_privacy_attack.studies.analyze import analyze_bag
from mpc_privacy_attack.system.cli import main as cli_main
from mpc_privacy_attack.system.session import SessionConfig, run_session

pytestmark = pytest.mark.ros


def _recorder(bag: Path) -> subprocess.Popen:
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix("mpc_privacy_attack")) / "lib" / "mpc_privacy_attack" / "recorder"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(TEST_DOMAIN_ID))
    return subprocess.Popen([str(exe), "--ros-args", "-p", f"bag_path:={bag}"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


@pytest.mark.slow
def test_sigkilled_recorder_leaves_a_readable_prefix(tmp_path):
    bag = tmp_path / "bag"
    recorder = _recorder(bag)
    killed = threading.Event()

    def kill_when_a_chunk_is_on_disk() -> None:
        # rosbags' MCAP writer flushes 1 MiB chunks; kill once the first is on disk, mid-session.
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed.is_set():
            files = list(bag.glob("*.mcap")) if bag.exists() else []
            if files and files[0].stat().st_size > 1_000_000:
                os.killpg(recorder.pid, signal.SIGKILL)
                killed.set()
                return
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_when_a_chunk_is_on_disk, daemon=True)
    watcher.start()
    time.sleep(1.0)  # let the recorder discover the session's publishers
    try:
        # 200 steps at N = 50: the 400 kB structure plus ~8 kB per step fill the first 1 MiB chunk
        # near step 75, so the kill lands mid-session with room to spare.
        summary = run_session(SessionConfig(mechanism="affine_permuted", horizon=50, steps=200, seed=2,
                                            domain_id=TEST_DOMAIN_ID, progress=False, record=False,
                                            eavesdrop=False, single_domain=True), tmp_path / "session")
        assert summary["callback_errors"] == {}
    finally:
        if recorder.poll() is None and not killed.is_set():
            killed.set()
            watcher.join(timeout=5)
            if recorder.poll() is None:
                os.killpg(recorder.pid, signal.SIGKILL)
                recorder.wait(timeout=10)
                pytest.fail("the recorder wrote no complete chunk during the session")
    watcher.join(timeout=5)
    recorder.wait(timeout=10)
    assert recorder.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError, match="not closed"):
        read_session(bag)

    report = analyze_bag(bag, tmp_path / "analysis", figures=False)
    rec = report["recovery"]
    assert rec["lost_bytes"] > 0 and rec["readable_bytes"] > 900_000
    got = rec["messages_recovered"]
    assert got["/cloud/qp_structure"] == 1
    assert 0 < got["/cloud/qp_instance"] < summary["steps"]
    # What survived is a contiguous prefix of the session, and the attacks still run on it.
    data = read_session(tmp_path / "analysis" / "recovered_bag")
    steps = [i.index for i in data.instances]
    assert steps == list(range(steps[0], steps[0] + len(steps)))
    assert "exact_spectrum" in report["attacks"]
    for s in Path("/dev/shm").glob("fastrtps_*"):  # shared-memory files of the killed process
        try:
            if s.stat().st_mtime >= time.time() - 600 and not _in_use(s):
                s.unlink()
        except OSError:
            pass


def _in_use(path: Path) -> bool:
    """Fast DDS port files of live processes are locked; leave those alone."""
    import fcntl

    try:
        with path.open("rb") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(f, fcntl.LOCK_UN)
        return False
    except OSError:
        return True


def _small_bag(tmp_path: Path) -> Path:
    summary = run_session(SessionConfig(horizon=5, steps=10, seed=1, domain_id=TEST_DOMAIN_ID, progress=False,
                                        eavesdrop=False, single_domain=True), tmp_path / "s")
    assert summary["callback_errors"] == {}
    return tmp_path / "s" / "bag"


def test_truncated_or_corrupt_bags_give_a_clear_error(tmp_path, capsys):
    bag = _small_bag(tmp_path)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])  # truncated, metadata.yaml still claims a full bag
    with pytest.raises(BagError, match="cannot read"):
        read_session(bag)
    assert cli_main(["analyze", str(bag), "--out", str(tmp_path / "a1")]) == 2
    assert "cannot read the bag" in capsys.readouterr().err
    mcap.write_bytes(np.random.default_rng(0).bytes(4096))  # garbage
    with pytest.raises(BagError):
        read_session(bag)
    with pytest.raises(BagError, match="no such bag"):
        read_session(tmp_path / "missing")
