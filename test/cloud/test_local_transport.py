"""Stale Fast DDS shared-memory files (issue 17): only the dead ports of one's own domain are removed."""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

import pytest

from mpc_privacy_cloud.ros.local_transport import PORT_GRACE_SECONDS, clean_stale_shm, domain_ports, is_locked


def _port(shm: Path, port: int, *, age: float = 3600.0) -> list[Path]:
    files = [shm / f"fastrtps_port{port}", shm / f"fastrtps_port{port}_el", shm / f"sem.fastrtps_port{port}_mutex"]
    old = time.time() - age
    for f in files:
        f.write_bytes(b"")
        os.utime(f, (old, old))
    return files


def test_domain_ports_follow_the_rtps_port_formula():
    assert domain_ports(0) == range(7400, 7650)
    assert domain_ports(159) == range(47150, 47400)
    with pytest.raises(ValueError):
        domain_ports(233)


def test_only_unlocked_old_ports_of_the_domain_are_removed(tmp_path):
    dead = _port(tmp_path, 47161)  # domain 159, nobody holds the lock: stale
    live = _port(tmp_path, 47163)  # domain 159, a live listener holds the lock
    young = _port(tmp_path, 47165, age=0.0)  # domain 159, just created: never tested
    other = _port(tmp_path, 46911)  # domain 158: never touched, even though unlocked
    segment = tmp_path / "fastrtps_0123456789abcdef"
    segment.write_bytes(b"")
    (tmp_path / "fastrtps_0123456789abcdef_el").write_bytes(b"")
    fd = os.open(live[1], os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another open file description: conflicts
    try:
        assert is_locked(live[1]) and not is_locked(dead[1])
        report = clean_stale_shm(159, shm_dir=tmp_path)
    finally:
        os.close(fd)
    assert report.ports_removed == [47161]
    assert report.ports_in_use == 2 and report.errors == 0
    assert not any(f.exists() for f in dead)
    assert all(f.exists() for f in live + young + other)
    assert segment.exists() and not report.segments_removed  # segments only when asked
    assert PORT_GRACE_SECONDS > 0


def test_unlocked_old_segments_are_removed_when_asked(tmp_path):
    old = time.time() - 3600
    for name in ("fastrtps_00000000000000aa", "fastrtps_00000000000000aa_el"):
        (tmp_path / name).write_bytes(b"")
        os.utime(tmp_path / name, (old, old))
    for name in ("fastrtps_00000000000000bb", "fastrtps_00000000000000bb_el"):  # young: kept
        (tmp_path / name).write_bytes(b"")
    report = clean_stale_shm(159, shm_dir=tmp_path, segments=True)
    assert report.segments_removed == ["fastrtps_00000000000000aa"]
    assert sorted(os.listdir(tmp_path)) == ["fastrtps_00000000000000bb", "fastrtps_00000000000000bb_el"]
