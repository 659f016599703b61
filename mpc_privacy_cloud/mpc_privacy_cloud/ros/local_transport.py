"""Fast DDS on one host: which transport the loop uses, and the shared-memory files killed processes leave.

Which transport: every process here runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (the
network rule), and for that range rmw_fastrtps_cpp (Jazzy) replaces the transports of any XML
profile by its own pair: turns ``use_builtin_transports`` off and adds a shared-memory transport
and a UDPv4 transport on 127.0.0.1 (``rmw_fastrtps_shared_cpp/src/participant.cpp``; H6 found the
same for the TLS profile, :mod:`mpc_privacy_cloud.ros.transport`). Between processes of one host
Fast DDS then sends the data over shared memory and keeps UDP loopback for what shared memory
cannot reach; within one process (``mpc-privacy session``) it delivers intra-process and uses
neither. A UDP-only or SHM-only profile would need another discovery range, which the network
rule excludes, so the choice is made by rmw: SHM between processes, intra-process inside one.

Stale files: a Fast DDS 2.14 participant creates, per shared-memory *port* it listens on,
``/dev/shm/fastrtps_port<P>`` (the port's segment), ``fastrtps_port<P>_el`` (a lock file its
listener holds with ``flock`` for as long as the process lives) and ``sem.fastrtps_port<P>_mutex``;
per participant a segment ``fastrtps_<16 hex>`` with its own ``_el`` lock. A process killed with
SIGKILL leaves them behind; the next participant that opens the same port number then finds a
port nobody listens on (the "stale lock" warnings in the logs). :func:`clean_stale_shm` removes the
files of ports *of one DDS domain* whose lock no process holds — the test Fast DDS's own
``fastdds shm clean`` uses (an ``flock(LOCK_EX | LOCK_NB)`` that succeeds means the owner is dead)
— and, optionally, unlocked participant segments older than a grace period. Ports of domain ``d``
are the RTPS ports ``7400 + 250 d … 7400 + 250 (d + 1) − 1`` (RTPS well-known ports: PB = 7400,
DG = 250), so the files of other domains (other users of this host) are never touched.

No rclpy here.
"""

from __future__ import annotations

import fcntl
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

#: Where Fast DDS keeps its shared-memory files on Linux.
SHM_DIR = Path("/dev/shm")
#: RTPS port base and domain gain (the well-known port formula ``PB + DG · domain + offset``).
PORT_BASE, DOMAIN_GAIN = 7400, 250
#: A participant segment younger than this (s) is never removed (its creator may still be locking it).
SEGMENT_GRACE_SECONDS = 60.0
#: A port lock file younger than this (s) is never tested: a process that has just created it may not
#: hold its lock yet, and the test's momentary lock would make that process's own lock fail.
PORT_GRACE_SECONDS = 5.0

_PORT_LOCK = re.compile(r"^fastrtps_port(\d{1,5})_el$")
_SEGMENT_LOCK = re.compile(r"^fastrtps_[0-9a-f]{16}_el$")


def domain_ports(domain_id: int) -> range:
    """The RTPS port numbers of DDS domain ``domain_id`` (0–232): ``7400 + 250 d`` up to the next domain's."""
    if not 0 <= int(domain_id) <= 232:
        raise ValueError(f"domain id {domain_id} out of 0–232")
    start = PORT_BASE + DOMAIN_GAIN * int(domain_id)
    return range(start, start + DOMAIN_GAIN)


def is_locked(path: Path) -> bool:
    """Does a live process hold an ``flock`` on ``path``? (``True`` also when it cannot be opened.)

    Takes the lock for an instant when nobody holds it, exactly as ``fastdds shm clean`` does.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


@dataclass
class CleanReport:
    """What :func:`clean_stale_shm` found: stale ports and segments removed, ports of the domain in use."""

    ports_removed: list[int] = field(default_factory=list)
    segments_removed: list[str] = field(default_factory=list)
    ports_in_use: int = 0
    errors: int = 0  # files that could not be removed (counted, not raised)


def _remove(path: Path, report: CleanReport) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    except OSError:
        report.errors += 1


def clean_stale_shm(domain_id: int, *, segments: bool = False, shm_dir: Path = SHM_DIR,
                    grace: float = SEGMENT_GRACE_SECONDS, port_grace: float = PORT_GRACE_SECONDS) -> CleanReport:
    """Remove the shared-memory files of domain ``domain_id``'s ports whose listener is dead.

    A port ``P`` of :func:`domain_ports` is stale when ``fastrtps_port<P>_el`` exists and no
    process holds its lock (:func:`is_locked`) and it is at least ``port_grace`` seconds old; then
    ``fastrtps_port<P>``, its ``_el`` and ``sem.fastrtps_port<P>_mutex`` are removed. With
    ``segments``, participant segments (``fastrtps_<16 hex>``) whose ``_el`` lock nobody holds
    and that are older than ``grace`` seconds are removed as well (they belong to no domain in
    particular: any dead participant's).
    Never raises for a file it cannot remove (counted in :attr:`CleanReport.errors`).
    """
    ports = domain_ports(domain_id)
    report = CleanReport()
    try:
        names = os.listdir(shm_dir)
    except FileNotFoundError:
        return report
    now = time.time()
    for name in names:
        match = _PORT_LOCK.match(name)
        if match and int(match.group(1)) in ports:
            lock = shm_dir / name
            try:
                young = now - lock.stat().st_mtime < port_grace
            except FileNotFoundError:
                continue
            if young or is_locked(lock):
                report.ports_in_use += 1
                continue
            port = int(match.group(1))
            for victim in (shm_dir / f"fastrtps_port{port}", lock, shm_dir / f"sem.fastrtps_port{port}_mutex"):
                _remove(victim, report)
            report.ports_removed.append(port)
        elif segments and _SEGMENT_LOCK.match(name):
            lock = shm_dir / name
            try:
                age = now - lock.stat().st_mtime
            except FileNotFoundError:
                continue
            if age < grace or is_locked(lock):
                continue
            _remove(shm_dir / name[:-3], report)
            _remove(lock, report)
            report.segments_removed.append(name[:-3])
    report.ports_removed.sort()
    return report


def clean_for_this_process(domain_id: int | None = None) -> CleanReport | None:
    """:func:`clean_stale_shm` for the domain of ``domain_id`` (default ``$ROS_DOMAIN_ID``, else 0),
    ports only; ``None`` when the domain is not a valid id (nothing done) or shared memory is absent."""
    if domain_id is None:
        try:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
        except ValueError:
            return None
    if not 0 <= domain_id <= 232 or not SHM_DIR.is_dir():
        return None
    return clean_stale_shm(domain_id)
