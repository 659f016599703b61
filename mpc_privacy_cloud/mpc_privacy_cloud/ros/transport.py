"""The cloud link's transport: a Fast DDS XML profile for TCPv4 with TLS and mutual verification (issue 14).

What the pinned wheels offer (rmw_fastrtps_cpp 8.4.3, Fast DDS 2.14.5, checked in the library):
the TCP transport with TLS is compiled in (``TCPTransportInterface::apply_tls_config``, OpenSSL
1.1.1k bundled in ``ros_fastrtps.libs``, the XML parser's ``<tls>`` element); the DDS Security
plugins are not. So the cloud domain runs over TCP + TLS, configured by an XML profile that this
module writes, and nothing else: ``useBuiltinTransports`` false and the TLS transport as the only
user transport, so no participant of the profile ever sends UDP (multicast or unicast) or uses
shared memory.

How the profile reaches a participant (rmw_fastrtps_shared_cpp ``create_participant``): rmw
takes Fast DDS's *default participant profile*, which Fast DDS loads once per process from the
file named by ``FASTRTPS_DEFAULT_PROFILES_FILE`` (Fast DDS 3: ``FASTDDS_DEFAULT_PROFILES_FILE``;
:func:`cloud_link_env` sets both) at the first participant, then applies the discovery range:
``LOCALHOST`` *adds* a shared-memory and a UDPv4 transport to the profile's, ``SUBNET`` with
static peers adds UDP peers and the multicast group, ``SYSTEM_DEFAULT`` leaves the profile as it
is. Hence a process on the link runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` and no
``ROS_STATIC_PEERS``; its peers are the profile's TCP initial peers. The profile is per process,
not per rclpy context (test/system/test_cloud_link_tls.py proves it), which is why the plant host
reaches the link through a relay process that never holds the key
(:mod:`mpc_privacy_plant.relay_node`).

Verification, as this Fast DDS build does it (2.14.5 source, checked): the side that *opens*
a TCP connection sets the verify mode on its socket before the handshake and, as TLS client,
verifies the listener's certificate chain against ``verify_file`` (a listener always presents
one: a listener without a certificate of the project's CA fails the handshake, and the
connection closes before any RTPS byte). The *accepting* side hands its socket to the handshake
with the SSL context's verify mode, which Fast DDS never sets (``apply_tls_config`` loads the
files but leaves ``SSL_VERIFY_NONE``): a listener does not verify who connects, whatever
``verify_mode`` says. (``set_tls_verify_mode`` also keeps only the first flag of an ``else if``
chain, so ``VERIFY_FAIL_IF_NO_PEER_CERT`` is dropped.) The profile still asks for
``VERIFY_PEER`` + ``VERIFY_FAIL_IF_NO_PEER_CERT`` (what a fixed Fast DDS would enforce) and turns
off SSLv2/3, TLS 1.0/1.1 and compression; every byte on the link is TLS either way.

Topology, from that: the plant host's relay is a TCP client only (no listening port): it connects
to each cloud-host process and verifies each one; nothing can connect to the plant host. Every
cloud-host process (cloud, eavesdropper, cloud-side recorder) listens on its own port of the
cloud host's address (:data:`CLOUD_HOST_PORTS`); they reach each other by the same rule (the lower
port connects to the higher). What a peer without credentials can still do is connect *to* a
cloud-host listener: it then gets what that process publishes (the cloud's solutions), never what
the plant sends (structures, instances), which only the relay publishes and only to peers it
has verified. test/system/test_cloud_link_tls.py measures both.
"""

from __future__ import annotations

import ipaddress
import os
import ssl
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape

from mpc_privacy_cloud.errors import MpcPrivacyError

#: The processes of the cloud host and the TCP port each listens on (defaults; any free ports work).
CLOUD_HOST_PORTS: dict[str, int] = {"cloud": 47101, "eavesdropper": 47102, "recorder": 47103}
CLOUD_HOST_ROLES = tuple(CLOUD_HOST_PORTS)
PROFILE_NAME = "mpc_privacy_cloud_link"
#: Environment variables that name the default XML profile file (Fast DDS 2.x, 3.x).
PROFILE_ENV_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
_OPTIONS = ("DEFAULT_WORKAROUNDS", "NO_COMPRESSION", "NO_SSLV2", "NO_SSLV3", "NO_TLSV1", "NO_TLSV1_1")


@dataclass(frozen=True)
class Peer:
    """A TCP server of the link: IPv4 address and listening (physical) port."""

    address: str
    port: int

    def __post_init__(self) -> None:
        if not isinstance(ipaddress.ip_address(self.address), ipaddress.IPv4Address):
            raise ValueError(f"{self.address}: the link is TCPv4")
        if not 0 < self.port < 65536:
            raise ValueError(f"port {self.port} out of range")


@dataclass(frozen=True)
class TlsFiles:
    """This host's credentials (from ``mpc-privacy certs``): its chain, its key, the CA it trusts."""

    cert_chain_file: Path
    private_key_file: Path
    ca_file: Path


@dataclass(frozen=True)
class LinkProfile:
    """One process's end of the link.

    ``listen_port`` None makes a pure TCP client; ``tls`` None a plain-TCP profile (only for
    tests that show what the link would expose without TLS); ``whitelist`` the local addresses
    the transport may use (empty: every interface).
    """

    peers: Sequence[Peer] = ()
    listen_port: int | None = None
    tls: TlsFiles | None = None
    whitelist: Sequence[str] = field(default_factory=tuple)


def _tls_xml(tls: TlsFiles) -> str:
    options = "".join(f"<option>{o}</option>" for o in _OPTIONS)
    return ("<tls>"
            f"<private_key_file>{escape(str(tls.private_key_file))}</private_key_file>"
            f"<cert_chain_file>{escape(str(tls.cert_chain_file))}</cert_chain_file>"
            f"<verify_file>{escape(str(tls.ca_file))}</verify_file>"
            "<verify_mode><verify>VERIFY_PEER</verify><verify>VERIFY_FAIL_IF_NO_PEER_CERT</verify></verify_mode>"
            f"<options>{options}</options>"
            "</tls>")


def profile_xml(profile: LinkProfile) -> str:
    """The Fast DDS XML (2.x schema) of ``profile``: one TCPv4 transport, builtin transports off.

    The participant profile is the default one (``is_default_profile``), since rmw_fastrtps
    reads only that one; its initial peers are the TCP servers to connect to.
    """
    if profile.tls is not None:
        for path in (profile.tls.cert_chain_file, profile.tls.private_key_file, profile.tls.ca_file):
            if not Path(path).is_file():
                raise FileNotFoundError(f"{path}: missing")
    listen = (f"<listening_ports><port>{int(profile.listen_port)}</port></listening_ports>"
              if profile.listen_port is not None else "")
    white = ("<interfaceWhiteList>" + "".join(f"<address>{escape(a)}</address>" for a in profile.whitelist)
             + "</interfaceWhiteList>") if profile.whitelist else ""
    tls = _tls_xml(profile.tls) if profile.tls is not None else ""
    peers = "".join(f"<locator><tcpv4><address>{p.address}</address><physical_port>{p.port}</physical_port>"
                    "</tcpv4></locator>" for p in profile.peers)
    initial = f"<initialPeersList>{peers}</initialPeersList>" if peers else ""
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- Made by mpc_privacy_cloud.ros.transport: the cloud link ({'TCPv4 + TLS' if tls else 'plain TCPv4'}). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>{PROFILE_NAME}</transport_id>
        <type>TCPv4</type>
        {listen}{white}
        <enable_tcp_nodelay>true</enable_tcp_nodelay>
        {tls}
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="{PROFILE_NAME}" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports><transport_id>{PROFILE_NAME}</transport_id></userTransports>
        <builtin>{initial}</builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def write_profile(path: Path, profile: LinkProfile) -> Path:
    """Write :func:`profile_xml` of ``profile`` to ``path`` (parents created); returns ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(profile_xml(profile))
    return path


def cloud_link_env(profile_file: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a process whose every participant is on the link.

    ``base`` (default ``os.environ``) with the profile file named for Fast DDS 2 and 3, the
    discovery range ``SYSTEM_DEFAULT`` (rmw adds no transport and no peer of its own) and no
    ``ROS_STATIC_PEERS`` / ``ROS_LOCALHOST_ONLY``.
    """
    env = dict(os.environ if base is None else base)
    for var in PROFILE_ENV_VARS:
        env[var] = str(Path(profile_file).resolve())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    env.pop("ROS_STATIC_PEERS", None)
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.pop("SKIP_DEFAULT_XML_FILE", None)
    return env


def relay_profile(tls: TlsFiles | None, cloud_address: str, roles: Sequence[str] = CLOUD_HOST_ROLES,
                  ports: Mapping[str, int] | None = None) -> LinkProfile:
    """The plant host's relay: a TCP (and TLS) client only, connecting to each cloud-host listener.

    Being the connecting side, it verifies every listener's certificate (Fast DDS 2.14 verifies on
    the connecting side only), and it listens on nothing, so nobody can connect to the plant host.
    """
    ports = dict(CLOUD_HOST_PORTS if ports is None else ports)
    return LinkProfile(peers=tuple(Peer(cloud_address, ports[r]) for r in roles), listen_port=None, tls=tls)


def cloud_host_profile(role: str, cloud_address: str, tls: TlsFiles | None, roles: Sequence[str] = CLOUD_HOST_ROLES,
                       ports: Mapping[str, int] | None = None) -> LinkProfile:
    """A cloud-host process's end: it listens on its role's port of ``cloud_address``.

    Fast DDS 2.14 opens a TCP connection from the lower listening port to the higher one only
    (``TCPTransportInterface::OpenOutputChannel``), so each process names as initial peers the
    roles of higher ports; the relay (no listening port) connects to all of them.
    """
    ports = dict(CLOUD_HOST_PORTS if ports is None else ports)
    if role not in ports:
        raise ValueError(f"role {role!r}: one of {sorted(ports)}")
    own = ports[role]
    peers = tuple(Peer(cloud_address, ports[r]) for r in roles if r in ports and ports[r] > own)
    return LinkProfile(peers=peers, listen_port=own, tls=tls, whitelist=(cloud_address,))


class ProfileError(MpcPrivacyError, ValueError):
    """A link profile this module would not run with (see :func:`check_profile`)."""


def check_profile(path: Path, *, require_tls: bool = True) -> dict[str, object]:
    """Check a link profile *before* any participant exists; return what it configures.

    Needed because Fast DDS does not refuse a bad profile: an XML file it cannot parse is
    skipped with an error message and the participant gets Fast DDS's defaults (UDPv4 with
    multicast discovery on every interface, and shared memory), and a TLS file it cannot load
    (a missing key, say) leaves a participant that still comes up (both measured with this
    build, 2.14.5). Checked here: the file parses; its default participant profile disables the
    builtin transports and names exactly one user transport: a UDPv4 one confined to 127.0.0.1
    (:func:`loopback_profile_xml`, accepted as it is), or a TCPv4 one; then, with ``require_tls``,
    that transport has a ``<tls>`` element whose certificate chain and private key load and match
    and whose CA file loads (Python's ``ssl``, the same OpenSSL checks), and verification is on.

    Raises
    ------
    ProfileError
        Saying what is wrong.
    """
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ProfileError(f"{path}: not a readable XML profile ({exc})") from exc

    def local(tag: str) -> str:
        return tag.rsplit("}", 1)[-1]

    def children(elem: ET.Element, name: str) -> list[ET.Element]:
        return [c for c in elem if local(c.tag) == name]

    def first(elem: ET.Element | None, *names: str) -> ET.Element | None:
        for name in names:
            found = children(elem, name) if elem is not None else []
            if not found:
                return None
            elem = found[0]
        return elem

    def text(elem: ET.Element | None, *names: str) -> str:
        found = first(elem, *names)
        return (found.text or "").strip() if found is not None else ""

    everything = list(root.iter())
    defaults = [e for e in everything if local(e.tag) == "participant" and e.get("is_default_profile") == "true"]
    if len(defaults) != 1:
        raise ProfileError(f"{path}: {len(defaults)} default participant profiles (rmw reads exactly one)")
    rtps = first(defaults[0], "rtps")
    if text(rtps, "useBuiltinTransports").lower() != "false":
        raise ProfileError(f"{path}: useBuiltinTransports is not false (UDP and shared memory would be added)")
    user = first(rtps, "userTransports")
    ids = [(t.text or "").strip() for t in children(user, "transport_id")] if user is not None else []
    if len(ids) != 1:
        raise ProfileError(f"{path}: {len(ids)} user transports (the link has exactly one)")
    descriptors = {text(d, "transport_id"): d for d in everything if local(d.tag) == "transport_descriptor"}
    descriptor = descriptors.get(ids[0])
    if descriptor is None:
        raise ProfileError(f"{path}: transport {ids[0]!r} is not described")
    if text(descriptor, "type") == "UDPv4":  # the loopback profile: nothing but 127.0.0.1, anywhere
        white = [(a.text or "").strip() for a in descriptor.iter() if local(a.tag) == "address"]
        builtin_el = first(rtps, "builtin")
        meta = first(builtin_el, "metatrafficUnicastLocatorList")
        data = first(rtps, "defaultUnicastLocatorList")
        addresses = [(a.text or "").strip() for lst in (meta, data, first(builtin_el, "initialPeersList"))
                     if lst is not None for a in lst.iter() if local(a.tag) == "address"]
        if white != ["127.0.0.1"] or meta is None or data is None or set(addresses) != {"127.0.0.1"} \
                or first(builtin_el, "metatrafficMulticastLocatorList") is not None:
            raise ProfileError(f"{path}: a UDPv4 profile must whitelist 127.0.0.1 only and give explicit "
                               "127.0.0.1 unicast locators (loopback_profile_xml)")
        return {"transport": "UDPv4", "loopback": True}
    if text(descriptor, "type") != "TCPv4":
        raise ProfileError(f"{path}: transport {ids[0]!r} is neither TCPv4 (the link) nor loopback UDPv4")
    tls = first(descriptor, "tls")
    ports = first(descriptor, "listening_ports")
    summary: dict[str, object] = {
        "transport": "TCPv4", "tls": tls is not None,
        "listening_ports": [int(p.text or 0) for p in children(ports, "port")] if ports is not None else [],
        "initial_peers": [(text(loc, "tcpv4", "address"), int(text(loc, "tcpv4", "physical_port") or 0))
                          for loc in everything if local(loc.tag) == "locator" and first(loc, "tcpv4") is not None],
    }
    if not require_tls:
        return summary
    if tls is None:
        raise ProfileError(f"{path}: no <tls> element: the link would be plain TCP")
    files = {name: text(tls, name) for name in ("cert_chain_file", "private_key_file", "verify_file")}
    missing = [name for name, value in files.items() if not value]
    if missing:
        raise ProfileError(f"{path}: <tls> lacks {', '.join(missing)}")
    modes = [(v.text or "").strip() for v in tls.iter() if local(v.tag) == "verify"]
    if "VERIFY_PEER" not in modes:
        raise ProfileError(f"{path}: <tls> does not verify the peer (VERIFY_PEER)")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    try:
        context.load_cert_chain(files["cert_chain_file"], files["private_key_file"])
        context.load_verify_locations(files["verify_file"])
    except (OSError, ssl.SSLError) as exc:
        raise ProfileError(f"{path}: the TLS files do not load ({exc})") from exc
    summary.update(files)
    return summary


def guard_environment(env: Mapping[str, str] | None = None) -> dict[str, object] | None:
    """Before ``rclpy.init``: if a link profile is named in ``env`` (default ``os.environ``), check it.

    Returns :func:`check_profile`'s summary, or None when no profile is named (a process off the
    link). With a profile, the discovery range must be ``SYSTEM_DEFAULT`` (any other range makes
    rmw add UDP and shared memory next to the TLS transport).

    Raises
    ------
    ProfileError
        From :func:`check_profile`, or for the wrong discovery range.
    """
    env = os.environ if env is None else env
    named = [env[v] for v in PROFILE_ENV_VARS if env.get(v)]
    if not named:
        return None
    if len(set(named)) != 1:
        raise ProfileError(f"{' and '.join(PROFILE_ENV_VARS)} name different files: {sorted(set(named))}")
    if env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "SYSTEM_DEFAULT":
        raise ProfileError(f"a link profile ({named[0]}) needs ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT, "
                           f"not {env.get('ROS_AUTOMATIC_DISCOVERY_RANGE')!r} (rmw would add UDP and shared memory)")
    return check_profile(Path(named[0]), require_tls=env.get("MPC_PRIVACY_LINK_PLAIN") != "1")


LOOPBACK_PROFILE_NAME = "mpc_privacy_loopback"


def loopback_profile_xml() -> str:
    """A Fast DDS profile that keeps every participant of a process on 127.0.0.1, for real.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` alone (no profile) does not: rmw_fastrtps then
    uses a UDPv4 transport with no interface whitelist, so the participant's sockets listen on
    every interface, and a participant on another host that names this host in
    ``ROS_STATIC_PEERS`` (same domain id) discovers it and receives its data (measured across the
    test's veth: 255 of 328 messages, test_cloud_link_tls.py). This profile has one UDPv4 transport whitelisted to
    127.0.0.1, explicit unicast locators on 127.0.0.1 (so no multicast locator exists) and
    127.0.0.1 as the only initial peer; no shared memory (its locators would bypass the
    whitelist's meaning only on this host, but the explicit locator lists leave it unused anyway).
    Use it with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` (:func:`loopback_env`).
    """
    lo = "<locator><udpv4><address>127.0.0.1</address></udpv4></locator>"
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- Made by mpc_privacy_cloud.ros.transport: every participant of this process on 127.0.0.1 only. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>{LOOPBACK_PROFILE_NAME}</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="{LOOPBACK_PROFILE_NAME}" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports><transport_id>{LOOPBACK_PROFILE_NAME}</transport_id></userTransports>
        <defaultUnicastLocatorList>{lo}</defaultUnicastLocatorList>
        <builtin>
          <metatrafficUnicastLocatorList>{lo}</metatrafficUnicastLocatorList>
          <initialPeersList>{lo}</initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def loopback_env(profile_file: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a process confined to loopback by :func:`loopback_profile_xml` (written to
    ``profile_file`` if missing): the profile named, range ``SYSTEM_DEFAULT``, no static peers."""
    path = Path(profile_file)
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(loopback_profile_xml())
    return cloud_link_env(path, base)
