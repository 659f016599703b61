"""Which DDS domain a command uses: the one asked for, else ``ROS_DOMAIN_ID``, else a free one.

A domain is *free* when no DDS participant on this host uses it and no other process of this
workspace has claimed it. Both are checked:

* **Ports.** RTPS (and Fast DDS, the Jazzy default) derives every well-known UDP port of a
  participant from its domain ``d`` (RTPS 9.6.2.3; Fast DDS ``PortParameters``: PB = 7400,
  DG = 250, PG = 2, d0 = 0, d1 = 10, d2 = 1, d3 = 11)::

      metatraffic multicast   PB + DG·d + d0            = 7400 + 250 d
      metatraffic unicast     PB + DG·d + d1 + PG·i     = 7400 + 250 d + 10 + 2 i
      user multicast          PB + DG·d + d2            = 7400 + 250 d + 1
      user unicast            PB + DG·d + d3 + PG·i     = 7400 + 250 d + 11 + 2 i

  for participant ``i`` of the host (Fast DDS moves to the next free ``i`` when a port is
  taken). So every port a participant of domain ``d`` binds lies in the block
  ``[7400 + 250 d, 7400 + 250 (d + 1))`` (up to 120 participants per host and domain); with
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` only the unicast ports are bound. A domain is in
  use when a UDP socket of this host (IPv4 or IPv6, any user, read from ``/proc/net/udp*``) is
  bound to a port of its block. (``/proc/net/udp*`` lists the sockets of this process's network
  namespace; participants in other namespaces of the host are kept off by the claims below.)
  Domains 1–100 keep the block below Linux's ephemeral port range (32768–60999), so a bound port
  there is never a random client port.
* **Claims.** Between picking a domain and creating its first participant a process binds
  nothing, so a picker also takes an exclusive ``flock`` on ``<lock dir>/domain-<d>.lock``
  (default lock dir ``/tmp/mpc-privacy-domains``, ``MPC_PRIVACY_DOMAIN_LOCK_DIR``) and keeps it
  for the rest of its process's life (the kernel drops it when the process ends, also on a
  crash). A picker skips a domain whose lock another process holds, and checks the ports only
  after it holds the lock, so two pickers starting at once never pick the same domain.

The candidates are domains 1–100, or those ``MPC_PRIVACY_FREE_DOMAINS`` lists (e.g. ``60-69`` or
``26,36,46``: a site that hands out domain ranges confines the picker to its own).

No rclpy import at module level: this module runs before any node exists (:func:`init_context`
imports rclpy when it makes a context).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import random
import socket
import threading
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mpc_privacy_cloud.errors import DomainError  # defined with the project's other errors

__all__ = [
    "DISCOVERY_RANGES",
    "DOMAIN_ID_ENV",
    "FREE_DOMAINS",
    "FREE_DOMAINS_ENV",
    "LARGEST_VALID_DOMAIN",
    "LOCK_DIR_ENV",
    "DomainError",
    "bound_udp_ports",
    "candidate_domains",
    "claim_domain",
    "confine_transport",
    "discovery_environment",
    "domain_in_use",
    "domain_port_block",
    "held_domains",
    "init_context",
    "loopback_profile",
    "pick_free_domain",
    "plant_context",
    "release_domain",
    "resolve_domain_id",
    "resolve_domain_pair",
]

DOMAIN_ID_ENV = "ROS_DOMAIN_ID"
LOCK_DIR_ENV = "MPC_PRIVACY_DOMAIN_LOCK_DIR"
FREE_DOMAINS_ENV = "MPC_PRIVACY_FREE_DOMAINS"
#: RTPS port mapping (Fast DDS defaults): port base, domain gain, participant gain, offsets d0–d3.
PORT_BASE, DOMAIN_GAIN, PARTICIPANT_GAIN = 7400, 250, 2
OFFSET_D0, OFFSET_D1, OFFSET_D2, OFFSET_D3 = 0, 10, 1, 11
#: Largest domain id whose ports fit in 16 bits with the default mapping (7400 + 250·232 + 249 < 65536).
LARGEST_VALID_DOMAIN = 232
#: Domains a picker chooses from: not 0 (every ROS 2 default), and at most 100 so that the port
#: block stays below the ephemeral range (ROS 2 documents 0–101 as safe on Linux).
FREE_DOMAINS = range(1, 101)
_DEFAULT_LOCK_DIR = "/tmp/mpc-privacy-domains"

#: Open lock files of the domains this process holds (domain → file descriptor).
_HELD: dict[int, int] = {}
#: The domain :func:`resolve_domain_id` picked for this process (reused by later calls).
_PROCESS_DOMAIN: list[int] = []
#: The cloud domain :func:`resolve_domain_pair` picked for this process (reused by later calls).
_PROCESS_CLOUD_DOMAIN: list[int] = []
#: Environment variables rcl reads in ``rcl_init`` (``rcl_get_automatic_discovery_range``,
#: ``rcl_get_discovery_static_peers``) into the context's ``rmw_init_options.discovery_options``.
RANGE_ENV, PEERS_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS"
#: The values ``ROS_AUTOMATIC_DISCOVERY_RANGE`` accepts (rcl/discovery_options.c).
DISCOVERY_RANGES = ("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")


def domain_port_block(domain: int) -> range:
    """The UDP ports any RTPS participant of ``domain`` binds on this host (see the module docstring),
    cut at 65535 (domains above 228 have room for fewer participants)."""
    start = PORT_BASE + DOMAIN_GAIN * domain
    return range(start, min(start + DOMAIN_GAIN, 65536))


def _check_domain(domain: int, origin: str) -> int:
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= LARGEST_VALID_DOMAIN:
        raise DomainError(f"{origin}: DDS domain id must be an integer in 0–{LARGEST_VALID_DOMAIN}, got {domain!r}")
    return domain


def bound_udp_ports(proc_files: Iterable[str] = ("/proc/net/udp", "/proc/net/udp6")) -> set[int] | None:
    """Local ports of every UDP socket on this host (all users), from ``/proc/net/udp*``.

    Returns ``None`` when none of the files can be read (then :func:`domain_in_use` probes by
    binding instead).
    """
    ports: set[int] = set()
    read_any = False
    for name in proc_files:
        try:
            with open(name) as fh:
                lines = fh.read().splitlines()[1:]
        except OSError:
            continue
        read_any = True
        for line in lines:
            fields = line.split()
            if len(fields) > 1 and ":" in fields[1]:
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports if read_any else None


def _port_taken(port: int) -> bool:
    """True when binding UDP ``port`` on all interfaces fails because it is in use (fallback probe)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(("", port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def domain_in_use(domain: int, *, ports: set[int] | None = None) -> bool:
    """True when a UDP socket of this host is bound to a port of ``domain``'s RTPS block.

    ``ports`` (default: :func:`bound_udp_ports`) is the set of bound local ports.
    """
    block = domain_port_block(_check_domain(domain, "domain_in_use"))
    bound = bound_udp_ports() if ports is None else ports
    if bound is not None:
        return any(p in bound for p in block)
    return any(_port_taken(p) for p in block)


def _lock_dir() -> Path:
    path = Path(os.environ.get(LOCK_DIR_ENV) or _DEFAULT_LOCK_DIR)
    if not path.is_dir():
        path.mkdir(parents=True, exist_ok=True)
        try:  # shared by every user of the host, like /tmp itself
            path.chmod(0o1777)
        except OSError:
            pass
    return path


def claim_domain(domain: int) -> bool:
    """Take this process's exclusive lock on ``domain`` (non-blocking); True if it is now held.

    False when another process (or another claim of this process) holds it. The lock lasts
    until :func:`release_domain` or the end of the process.
    """
    _check_domain(domain, "claim_domain")
    if domain in _HELD:
        return False  # already claimed by this process for another user
    path = _lock_dir() / f"domain-{domain}.lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except PermissionError:  # created by another user: a read-only descriptor can be flock'd too
        fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    _HELD[domain] = fd
    return True


def release_domain(domain: int) -> None:
    """Drop this process's lock on ``domain`` (no-op when it holds none)."""
    fd = _HELD.pop(domain, None)
    if fd is not None:
        os.close(fd)  # closing the last descriptor releases the flock
    if _PROCESS_DOMAIN and _PROCESS_DOMAIN[0] == domain:
        _PROCESS_DOMAIN.clear()


def held_domains() -> set[int]:
    """The domains whose lock this process holds."""
    return set(_HELD)


def candidate_domains(env: Mapping[str, str] | None = None) -> list[int]:
    """The domains a picker may choose: ``MPC_PRIVACY_FREE_DOMAINS`` (``a-b`` ranges and single ids,
    comma-separated), else :data:`FREE_DOMAINS`. Raises :class:`DomainError` for a malformed list."""
    raw = ((os.environ if env is None else env).get(FREE_DOMAINS_ENV) or "").strip()
    if not raw:
        return list(FREE_DOMAINS)
    out: list[int] = []
    for part in raw.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            ids = range(int(lo), int(hi) + 1) if sep else [int(lo)]
        except ValueError:
            raise DomainError(f"{FREE_DOMAINS_ENV}: expected ids and ranges like '60-69,75', got {raw!r}") from None
        out += [_check_domain(d, FREE_DOMAINS_ENV) for d in ids]
    if not out:
        raise DomainError(f"{FREE_DOMAINS_ENV}: no domain in {raw!r}")
    return sorted(set(out))


def pick_free_domain(candidates: Iterable[int] | None = None, *, rng: random.Random | None = None) -> int:
    """A domain no participant on this host uses and no other process claims; claim it and return it.

    ``candidates`` (default :func:`candidate_domains`) are tried in a random order (``rng``,
    default OS entropy), so that pickers rarely contend for the same lock; for each, the lock is
    taken first and the ports are checked second (a domain whose ports are bound is released
    again). The lock is held until the process ends. Raises :class:`DomainError` when every candidate is in use.
    """
    order = [_check_domain(d, "pick_free_domain") for d in (candidate_domains() if candidates is None else candidates)]
    (rng or random.SystemRandom()).shuffle(order)
    for domain in order:
        if not claim_domain(domain):
            continue
        if domain_in_use(domain):
            release_domain(domain)
            continue
        return domain
    raise DomainError(f"no free DDS domain among {len(order)} candidates: every one is in use on this host")


def resolve_domain_id(requested: int | None = None, *, env: Mapping[str, str] | None = None) -> int:
    """The DDS domain of a command: ``requested`` (``--domain-id``), else ``ROS_DOMAIN_ID``, else a free one.

    A free domain is picked (:func:`pick_free_domain`) once per process and reused by later
    calls of this process (consecutive sessions of one command share it; the process holds its
    lock meanwhile). Raises :class:`DomainError` for an id outside 0–232 or a non-integer
    ``ROS_DOMAIN_ID``.
    """
    if requested is not None:
        return _check_domain(requested, "--domain-id")
    environ = os.environ if env is None else env
    raw = (environ.get(DOMAIN_ID_ENV) or "").strip()
    if raw:
        try:
            value = int(raw)
        except ValueError:
            raise DomainError(f"{DOMAIN_ID_ENV}: DDS domain id must be an integer, got {raw!r}") from None
        return _check_domain(value, DOMAIN_ID_ENV)
    if _PROCESS_DOMAIN and _PROCESS_DOMAIN[0] in _HELD:
        return _PROCESS_DOMAIN[0]
    domain = pick_free_domain()
    _PROCESS_DOMAIN[:] = [domain]
    return domain


def resolve_domain_pair(plant: int | None = None, cloud: int | None = None, *,
                        env: Mapping[str, str] | None = None) -> tuple[int, int]:
    """The two DDS domains of a gateway session (issue 14): ``(plant domain, cloud domain)``.

    The plant domain is :func:`resolve_domain_id` of ``plant`` (``--domain-id``, else
    ``ROS_DOMAIN_ID``, else a free one). The cloud domain is ``cloud`` (``--cloud-domain-id``),
    else a free domain other than the plant's, picked once per process like
    :func:`resolve_domain_id` and reused by later calls while it differs from the plant domain.
    Raises :class:`DomainError` when the two are equal (one domain would be no boundary) or invalid.
    """
    plant_id = resolve_domain_id(plant, env=env)
    if cloud is not None:
        cloud_id = _check_domain(cloud, "--cloud-domain-id")
    elif _PROCESS_CLOUD_DOMAIN and _PROCESS_CLOUD_DOMAIN[0] in _HELD and _PROCESS_CLOUD_DOMAIN[0] != plant_id:
        cloud_id = _PROCESS_CLOUD_DOMAIN[0]
    else:
        cloud_id = pick_free_domain([d for d in candidate_domains(env) if d != plant_id])
        _PROCESS_CLOUD_DOMAIN[:] = [cloud_id]
    if cloud_id == plant_id:
        raise DomainError(f"the cloud domain must differ from the plant domain (both {plant_id}): "
                          "on one domain every node of the cloud's side reads the plant's states and inputs")
    return plant_id, cloud_id


#: Serialises the environment changes of :func:`discovery_environment` within this process.
_ENV_LOCK = threading.Lock()


@contextmanager
def discovery_environment(discovery_range: str | None, static_peers: str | None) -> Iterator[None]:
    """Set ``ROS_AUTOMATIC_DISCOVERY_RANGE`` / ``ROS_STATIC_PEERS`` for the block, then restore them.

    ``None`` leaves a variable as it is; ``""`` for the peers removes ``ROS_STATIC_PEERS``. rcl reads
    both once, in ``rcl_init`` (``rclpy.init``), into the context's discovery options, and
    rmw_fastrtps builds the participant of that context from them (LOCALHOST: no multicast
    locator, initial peers 127.0.0.1 plus the static peers), so a context initialised inside the
    block keeps these settings for its life (test/system/test_boundary.py proves it per context).
    """
    if discovery_range is not None and discovery_range not in DISCOVERY_RANGES:
        raise DomainError(f"discovery range must be one of {', '.join(DISCOVERY_RANGES)}, got {discovery_range!r}")
    with _ENV_LOCK:
        saved = {name: os.environ.get(name) for name in (RANGE_ENV, PEERS_ENV)}
        try:
            if discovery_range is not None:
                os.environ[RANGE_ENV] = discovery_range
            if static_peers is not None:
                if static_peers:
                    os.environ[PEERS_ENV] = static_peers
                else:
                    os.environ.pop(PEERS_ENV, None)
            yield
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value


def init_context(domain_id: int, *, discovery_range: str | None = None, static_peers: str | None = None,
                 args: list[str] | None = None) -> Any:
    """A new, initialised rclpy ``Context`` on ``domain_id`` with its own discovery settings.

    ``discovery_range`` / ``static_peers`` as in :func:`discovery_environment` (``None``: the
    process environment's). rclpy installs no signal handler for it (the executables record
    signals themselves, :mod:`mpc_privacy_cloud.ros.main`); the caller shuts it down
    (``rclpy.shutdown(context=ctx)``).
    """
    import rclpy  # noqa: PLC0415 -- ros.domains stays rclpy-free (the CLI and launch files use it before any ROS)
    from rclpy.context import Context  # noqa: PLC0415 -- ros.domains stays rclpy-free (the CLI and launch files use it before any ROS)
    from rclpy.signals import SignalHandlerOptions  # noqa: PLC0415 -- ros.domains stays rclpy-free (the CLI and launch files use it before any ROS)

    ctx = Context()
    with discovery_environment(discovery_range, static_peers):
        rclpy.init(args=args, context=ctx, domain_id=_check_domain(domain_id, "init_context"),
                   signal_handler_options=SignalHandlerOptions.NO)
    return ctx


def plant_context(domain_id: int, *, args: list[str] | None = None) -> Any:
    """The plant side's context: ``domain_id``, discovery ``LOCALHOST`` and no static peer, whatever
    the environment says (the plant domain never leaves this host; issue 14)."""
    return init_context(domain_id, discovery_range="LOCALHOST", static_peers="", args=args)


#: The Fast DDS variables naming the XML profiles file a process loads (once, at its first participant).
PROFILE_ENV_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: Where :func:`loopback_profile` writes its file (one per content; shared by the users of the host).
PROFILE_DIR_ENV = "MPC_PRIVACY_PROFILE_DIR"

_LOOPBACK_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<!-- mpc-privacy (issue 14): every participant of this process on this host only. UDPv4 bound to
     127.0.0.1 and shared memory; no builtin transport, so no socket on another interface. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>mpc_privacy_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>mpc_privacy_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="mpc_privacy_plant_side" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>mpc_privacy_loopback_udp</transport_id>
        <transport_id>mpc_privacy_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def loopback_profile() -> Path:
    """A Fast DDS XML profile file that keeps every participant of a process on this host (issue 14).

    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` only chooses where a participant *looks* for peers
    (no multicast, initial peer 127.0.0.1): its sockets still listen on every interface, and a
    participant on another host that names this host as a static peer discovers it and receives
    its data (measured: test/system/test_multihost_netns.py, the control run). This profile binds
    the UDP transport to 127.0.0.1 (and keeps shared memory): nothing from another host reaches
    the participant. Fast DDS reads the profile once per process, for every context of it
    (:data:`PROFILE_ENV_VARS`), so it is the *plant side's* transport: the plant, the proxy (whose
    cloud side then reaches the cloud host through the relay, :mod:`mpc_privacy_plant.relay_node`)
    and the plant-side recorder. Written once per content to ``$MPC_PRIVACY_PROFILE_DIR`` (default
    ``/tmp/mpc-privacy-fastdds``); returns its path.
    """
    directory = Path(os.environ.get(PROFILE_DIR_ENV) or "/tmp/mpc-privacy-fastdds")
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"loopback-{hashlib.sha256(_LOOPBACK_XML.encode()).hexdigest()[:12]}.xml"
    if not path.exists() or path.read_text() != _LOOPBACK_XML:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(_LOOPBACK_XML)
        tmp.replace(path)
    return path


def confine_transport(env: dict[str, str] | None = None) -> bool:
    """Give this process (or ``env``) the loopback-only profile of :func:`loopback_profile`, unless
    a profiles file is named already (then the caller's choice stands). True if it was set.

    Effective only before the process's first DDS participant (Fast DDS loads profiles once).
    """
    target = os.environ if env is None else env
    if any(target.get(name) for name in PROFILE_ENV_VARS):
        return False
    target[PROFILE_ENV_VARS[0]] = str(loopback_profile())
    return True
