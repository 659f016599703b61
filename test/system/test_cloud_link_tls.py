"""The cloud link encrypted and authenticated (issue 14): Fast DDS TCP + TLS between two namespaces.

Namespace A is the plant host (session or a stand-in proxy, and the relay), namespace B the cloud
host; a veth pair with delay and loss joins them (test/netns_helpers.py). Every participant on
the link has the profile of :mod:`mpc_privacy_cloud.ros.transport` (TCPv4 + TLS, builtin
transports off) and ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``; the proxy side stays on a
loopback domain of namespace A and the relay (:mod:`mpc_privacy_plant.relay_node`) bridges.

* ``test_profile_is_per_process``: the transport comes from Fast DDS's default XML profile,
  read once per process: a second rclpy context made after the profile variable changed still
  gets the first profile's transport, and a ``LOCALHOST`` context gets it too (rmw only *adds*
  shared memory and UDP). Hence the relay process.
* ``test_loop_over_the_encrypted_link``: a whole session (plant host processes on the loopback
  profile) closes its loop through the relay and a cloud in namespace B, with the cloud host's
  eavesdropper and recorder on the link too (the recorder's bag: every instance and solution,
  estimates, no state, no input); a capture of the veth holds no float64 of any published f̃ entry, no
  RTPS header in clear, no UDP RTPS, and TCP only to the cloud host's listening ports; the same session over the
  same link with the TLS element removed from the profiles *does* show the f̃ bytes and RTPS
  headers (the search can fail).
* ``test_loopback_profile_keeps_remote_peers_out``: ``LOCALHOST`` alone is not loopback-only (a
  peer across the veth that names the plant host as a static peer receives its data); the
  loopback profile of transport.py, which the relay's loop side and here the session use, is.
* ``test_second_cloud_cannot_join``: with the project's credentials a stand-in cloud receives
  structures and instances (the control); with a certificate of another CA, with no certificate,
  or over plain TCP it receives nothing. Beside the real cloud, a credential-less process that
  connects to the cloud's listener receives no structure and no instance (what the plant sends
  goes only to peers the relay has verified); it does receive what the cloud publishes, which
  this Fast DDS cannot prevent (its listening side verifies nobody, transport.py) — measured
  and printed, not hidden.

Domains: the loop side uses this test process's domain; the link uses a second one. Inside the
namespaces UDP is private, but /dev/shm is the host's: the loop domain must be one nobody else
uses (conftest claims it); the link's participants have no shared-memory or UDP transport at
all, so their domain id touches nothing outside the namespaces.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import TEST_DOMAIN_ID
from netns_helpers import Capture, NetnsLink, in_ns, ipv4_packets, netns_link

STEPS = 30
_serial = itertools.count()


def _second_domain() -> int:
    """The link's domain: ``MPC_PRIVACY_TEST_DOMAIN_2`` if set, else a free one claimed for this run."""
    pinned = os.environ.get("MPC_PRIVACY_TEST_DOMAIN_2", "").strip()
    if pinned:
        return int(pinned)
    from mpc_privacy_cloud.ros.domains import candidate_domains, pick_free_domain

    return pick_free_domain([d for d in candidate_domains() if d != TEST_DOMAIN_ID])


LOOP_DOMAIN = TEST_DOMAIN_ID


@pytest.fixture(scope="module")
def link_domain() -> int:
    return _second_domain()


@pytest.fixture
def link() -> Iterator[NetnsLink]:
    with netns_link(f"{os.getpid() % 10000}{next(_serial)}", subnet="10.215.0") as made:
        yield made


def _certs(tmp: Path) -> tuple[Path, Path]:
    from mpc_privacy_attack.system.certs import make_certificates, parse_hosts

    make_certificates(tmp / "certs", parse_hosts("plant,cloud,eavesdropper"))
    make_certificates(tmp / "other-ca", parse_hosts("cloud"))
    return tmp / "certs", tmp / "other-ca"


def _tls(directory: Path, host: str):
    from mpc_privacy_cloud.ros.transport import TlsFiles

    return TlsFiles(directory / f"{host}.pem", directory / f"{host}-key.pem", directory / "ca.pem")


def _write(path: Path, profile, *, strip_tls: bool = False, no_cert: bool = False) -> Path:
    """Write a profile; ``no_cert``: TLS without any certificate (a client that verifies nothing)."""
    from mpc_privacy_cloud.ros.transport import profile_xml

    xml = profile_xml(profile)
    if no_cert:
        bare = "<tls><verify_mode><verify>VERIFY_NONE</verify></verify_mode></tls>"
        xml = re.sub(r"<tls>.*</tls>", "", xml).replace("</transport_descriptor>", f"{bare}</transport_descriptor>")
        assert xml.count("<tls>") == 1
    path.write_text(xml)
    return path


def _env(profile_file: Path, domain: int) -> dict[str, str]:
    from mpc_privacy_cloud.ros.transport import cloud_link_env

    env = cloud_link_env(profile_file)
    env["ROS_DOMAIN_ID"] = str(domain)
    return env


def _loop_env(domain: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("ROS_STATIC_PEERS", "FASTRTPS_DEFAULT_PROFILES_FILE",
                                                            "FASTDDS_DEFAULT_PROFILES_FILE")}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return env


def _start(cmd: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    with log.open("w") as f:
        return subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        return proc.wait(timeout=10)


def _relay_cmd(ns: str, loop: int, link_domain: int, profile: Path) -> list[str]:
    return in_ns(ns, sys.executable, "-m", "mpc_privacy_plant.relay_node", "--loop-domain", str(loop),
                 "--link-domain", str(link_domain), "--link-profile", str(profile))


# -- 1. the profile is per process ---------------------------------------------------------------

_PROFILE_PROBE = """
import json, os, sys
import rclpy
from rclpy.context import Context
from rclpy.node import Node

def listening():
    ports = set()
    for line in open("/proc/net/tcp").read().splitlines()[1:]:
        f = line.split()
        if f[3] == "0A":  # TCP_LISTEN
            ports.add(int(f[1].split(":")[1], 16))
    return sorted(ports)

out = {}
nodes = []
for i, (profile, rng) in enumerate(zip(sys.argv[2::2], sys.argv[3::2])):
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = rng
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(sys.argv[1]))
    nodes.append((Node(f"probe{i}", context=ctx), ctx))
    out[f"after_context_{i}"] = listening()
print(json.dumps(out), flush=True)
for node, ctx in nodes:
    node.destroy_node()
    rclpy.shutdown(context=ctx)
"""


@pytest.mark.ros
@pytest.mark.slow
def test_profile_is_per_process(link, tmp_path, link_domain):
    from mpc_privacy_cloud.ros.transport import LinkProfile

    a = _write(tmp_path / "a.xml", LinkProfile(listen_port=47211))
    b = _write(tmp_path / "b.xml", LinkProfile(listen_port=47212))

    def probe(*pairs: str) -> dict[str, list[int]]:
        proc = subprocess.run(in_ns(link.ns_a, sys.executable, "-c", _PROFILE_PROBE, str(link_domain), *pairs),
                              capture_output=True, text=True, timeout=60, env=_loop_env(link_domain))
        assert proc.returncode == 0, proc.stderr[-2000:]
        return json.loads(proc.stdout.strip().splitlines()[-1])

    alone_b = probe(str(b), "SYSTEM_DEFAULT")  # the control: profile B on its own does listen on 47212
    both = probe(str(a), "LOCALHOST", str(b), "SYSTEM_DEFAULT")
    print("per-process profile:", json.dumps({"B alone": alone_b, "A then B in one process": both}))
    assert 47212 in alone_b["after_context_0"], alone_b
    # A LOCALHOST context carries the XML profile's TCP transport too (rmw adds SHM + UDP, removes nothing).
    assert 47211 in both["after_context_0"], both
    # The second context, made after the variable named profile B, still has profile A's transport.
    assert 47212 not in both["after_context_1"], both


# -- stand-ins for the proxy and the cloud --------------------------------------------------------

_FAKE_PROXY = """
import json, sys, time
import rclpy
from rclpy.node import Node
from mpc_privacy_cloud.ros import topics
from mpc_privacy_msgs.msg import QPInstance, QPSolution, QPStructure

rclpy.init(domain_id=int(sys.argv[1]))
node = Node("fake_proxy")
got = []
structure = node.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.qos_for(topics.QP_STRUCTURE))
instance = node.create_publisher(QPInstance, topics.QP_INSTANCE, topics.qos_for(topics.QP_INSTANCE))
node.create_subscription(QPSolution, topics.QP_SOLUTION, lambda m: got.append(m.instance),
                         topics.qos_for(topics.QP_SOLUTION))
structure.publish(QPStructure(key_epoch=1, key_id=7, mechanism="affine", horizon=2, n_vars=2))
end, i = time.monotonic() + float(sys.argv[2]), 0
while time.monotonic() < end:
    if instance.get_subscription_count():
        instance.publish(QPInstance(instance=i, key_epoch=1, key_id=7, f=[1234.5678 + i, -0.1 * i], e=[]))
        i += 1
    rclpy.spin_once(node, timeout_sec=0.02)
print(json.dumps({"instances_sent": i, "solutions": len(got)}), flush=True)
node.destroy_node()
rclpy.shutdown()
"""

_CLOUD_SPY = """
import json, sys, time
import rclpy
from rclpy.node import Node
from mpc_privacy_cloud.ros import topics
from mpc_privacy_msgs.msg import QPInstance, QPSolution, QPStructure, SeparateHandshake

rclpy.init(domain_id=int(sys.argv[1]))
node = Node("cloud_spy")
answer = sys.argv[3] == "answer"
count = {"structures": 0, "handshakes": 0, "instances": 0, "solutions": 0}
pub = node.create_publisher(QPSolution, topics.QP_SOLUTION, topics.qos_for(topics.QP_SOLUTION)) if answer else None

def on_instance(m):
    count["instances"] += 1
    if pub is not None:
        pub.publish(QPSolution(instance=m.instance, key_epoch=m.key_epoch, key_id=m.key_id))

def bump(key):
    def cb(m):
        count[key] += 1
    return cb

node.create_subscription(QPStructure, topics.QP_STRUCTURE, bump("structures"), topics.qos_for(topics.QP_STRUCTURE))
node.create_subscription(SeparateHandshake, topics.SEPARATE_HANDSHAKE, bump("handshakes"),
                         topics.qos_for(topics.SEPARATE_HANDSHAKE))
node.create_subscription(QPInstance, topics.QP_INSTANCE, on_instance, topics.qos_for(topics.QP_INSTANCE))
node.create_subscription(QPSolution, topics.QP_SOLUTION, bump("solutions"), topics.qos_for(topics.QP_SOLUTION))
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(json.dumps(count), flush=True)
node.destroy_node()
rclpy.shutdown()
"""


def _spy(link: NetnsLink, profile: Path, domain: int, seconds: float, answer: bool, log: Path) -> subprocess.Popen:
    return _start(in_ns(link.ns_b, sys.executable, "-c", _CLOUD_SPY, str(domain), str(seconds),
                        "answer" if answer else "listen"), _env(profile, domain), log)


def _result(proc: subprocess.Popen, log: Path, timeout: float = 60.0) -> dict[str, int]:
    """The JSON line a stand-in prints when its time is up. (A plain-TCP participant that was sent
    a TLS ClientHello can take a minute to shut down in Fast DDS; it is stopped once it reported.)"""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        lines = [ln for ln in log.read_text().splitlines() if ln.startswith("{")]
        if lines:
            _stop(proc, timeout=5)
            return json.loads(lines[-1])
        assert proc.poll() is None, log.read_text()[-3000:]
        time.sleep(0.2)
    raise AssertionError(f"no result after {timeout} s: {log.read_text()[-3000:]}")


def _round(link: NetnsLink, tmp: Path, name: str, relay_profile: Path, spies: list[tuple[Path, bool]],
           link_domain: int, seconds: float = 8.0) -> tuple[dict[str, int], list[dict[str, int]]]:
    """One round: relay + stand-in proxy in A, the given spies in B; their counts."""
    relay = _start(_relay_cmd(link.ns_a, LOOP_DOMAIN, link_domain, relay_profile), _loop_env(LOOP_DOMAIN),
                   tmp / f"{name}-relay.log")
    spies_p = [_spy(link, p, link_domain, seconds + 2, answer, tmp / f"{name}-spy{i}.log")
               for i, (p, answer) in enumerate(spies)]
    proxy_log = tmp / f"{name}-proxy.log"
    proxy = _start(in_ns(link.ns_a, sys.executable, "-c", _FAKE_PROXY, str(LOOP_DOMAIN), str(seconds)),
                   _loop_env(LOOP_DOMAIN), proxy_log)
    try:
        proxy_counts = _result(proxy, proxy_log)
        spy_counts = [_result(p, tmp / f"{name}-spy{i}.log") for i, p in enumerate(spies_p)]
    finally:
        for p in (proxy, *spies_p):
            _stop(p)
        _stop(relay)
    return proxy_counts, spy_counts


@pytest.mark.ros
@pytest.mark.slow
def test_second_cloud_cannot_join(link, tmp_path, link_domain):
    from mpc_privacy_cloud.ros.transport import LinkProfile, Peer, cloud_host_profile, relay_profile

    certs, other = _certs(tmp_path)
    addr = link.addr_b
    relay_xml = _write(tmp_path / "relay.xml", relay_profile(_tls(certs, "plant"), addr, roles=("cloud",)))
    cloud = cloud_host_profile("cloud", addr, _tls(certs, "cloud"), roles=("cloud",))
    cases = {
        "credentials": _write(tmp_path / "cloud.xml", cloud),
        "another CA": _write(tmp_path / "other.xml", cloud_host_profile("cloud", addr, _tls(other, "cloud"),
                                                                         roles=("cloud",))),
        "no certificate": _write(tmp_path / "nocert.xml", cloud, no_cert=True),
        "plain TCP": _write(tmp_path / "plain.xml", LinkProfile(listen_port=cloud.listen_port,
                                                                whitelist=cloud.whitelist)),
    }
    report: dict[str, object] = {"impairment": link.impairment}
    for name, profile in cases.items():
        proxy, (spy,) = _round(link, tmp_path, name.replace(" ", "_"), relay_xml, [(profile, True)], link_domain)
        report[name] = {"stand-in proxy": proxy, "cloud": spy}
    # Beside the real cloud: a process without credentials that connects to the cloud's listener.
    rogue = _write(tmp_path / "rogue.xml", LinkProfile(peers=(Peer(addr, cloud.listen_port or 0),)), no_cert=True)
    proxy, (real, beside) = _round(link, tmp_path, "beside", relay_xml, [(cases["credentials"], True), (rogue, False)],
                                   link_domain)
    report["beside the real cloud"] = {"stand-in proxy": proxy, "cloud": real, "credential-less peer": beside}
    print("second cloud:", json.dumps(report, indent=2))

    good = report["credentials"]
    assert good["cloud"]["structures"] >= 1 and good["cloud"]["instances"] > 10, report  # the control
    assert good["stand-in proxy"]["solutions"] > 10, report  # and its answers came back through the relay
    for name in ("another CA", "no certificate", "plain TCP"):
        got = report[name]["cloud"]
        assert got["structures"] == 0 and got["instances"] == 0, (name, report)
        assert report[name]["stand-in proxy"]["instances_sent"] == 0, (name, report)  # the relay never saw a cloud
    assert real["instances"] > 10, report
    assert beside["structures"] == 0 and beside["instances"] == 0, report



@pytest.mark.ros
@pytest.mark.slow
def test_loopback_profile_keeps_remote_peers_out(link, tmp_path):
    """``LOCALHOST`` is not loopback-only: a peer across the veth that names the plant host as a
    static peer receives a LOCALHOST participant's data. The loopback profile (what the relay's
    loop side uses) keeps it out, and local traffic still flows."""
    from mpc_privacy_cloud.ros.transport import loopback_env

    spy_env = _loop_env(LOOP_DOMAIN)
    spy_env["ROS_STATIC_PEERS"] = link.addr_a  # an active peer on the network that knows the domain id
    confinements = {"rmw LOCALHOST": _loop_env(LOOP_DOMAIN),
                    "loopback profile": {**_loop_env(LOOP_DOMAIN), **loopback_env(tmp_path / "lo.xml", {})}}
    report: dict[str, dict[str, int]] = {}
    for name, env in confinements.items():
        tag = name.replace(" ", "_")
        local = _start(in_ns(link.ns_a, sys.executable, "-c", _CLOUD_SPY, str(LOOP_DOMAIN), "10", "listen"), env,
                       tmp_path / f"{tag}-local.log")
        remote = _start(in_ns(link.ns_b, sys.executable, "-c", _CLOUD_SPY, str(LOOP_DOMAIN), "10", "listen"), spy_env,
                        tmp_path / f"{tag}-remote.log")
        proxy = _start(in_ns(link.ns_a, sys.executable, "-c", _FAKE_PROXY, str(LOOP_DOMAIN), "8"), env,
                       tmp_path / f"{tag}-proxy.log")
        try:
            sent = _result(proxy, tmp_path / f"{tag}-proxy.log")
            report[name] = {"sent": sent["instances_sent"],
                            "local listener": _result(local, tmp_path / f"{tag}-local.log")["instances"],
                            "remote peer": _result(remote, tmp_path / f"{tag}-remote.log")["instances"]}
        finally:
            for p in (proxy, local, remote):
                _stop(p)
    print("loopback confinement:", json.dumps(report))
    assert report["rmw LOCALHOST"]["remote peer"] > 0, report  # the hole (so this test can fail)
    assert report["loopback profile"]["local listener"] > 10, report
    assert report["loopback profile"]["remote peer"] == 0, report


# -- 2. a whole session over the link, and what a capture of the veth shows --------------------------------

def _executables() -> tuple[Path, Path]:
    from ament_index_python.packages import get_package_prefix

    cloud = Path(get_package_prefix("mpc_privacy_cloud")) / "lib" / "mpc_privacy_cloud" / "cloud"
    cli = Path(sys.prefix) / "bin" / "mpc-privacy"
    assert cloud.exists() and cli.exists(), (cloud, cli)
    return cloud, cli


def _session_args(cli: Path) -> list[str]:
    """The session's domain flags: the proxy's cloud side on the loop domain (one or two domains)."""
    helptext = subprocess.run([str(cli), "session", "--help"], capture_output=True, text=True, timeout=60).stdout
    if "--cloud-domain-id" in helptext:
        from mpc_privacy_cloud.ros.domains import candidate_domains, pick_free_domain

        plant = int(os.environ.get("MPC_PRIVACY_TEST_DOMAIN_3", "0") or 0) or pick_free_domain(
            [d for d in candidate_domains() if d != LOOP_DOMAIN])
        return ["--domain-id", str(plant), "--cloud-domain-id", str(LOOP_DOMAIN)]
    return ["--domain-id", str(LOOP_DOMAIN)]


def _session_over_link(link: NetnsLink, tmp: Path, name: str, relay_xml: Path, cloud_xml: Path,
                       link_domain: int, observers: dict[str, Path] | None = None, plain: bool = False) -> dict:
    """A session in A whose cloud is in B; ``observers``: cloud-host eavesdropper and recorder profiles."""
    from mpc_privacy_attack.bag import read_session
    from mpc_privacy_cloud.ros.transport import loopback_env

    cloud_exe, cli = _executables()
    out = tmp / f"{name}-session"
    cloud = _start(in_ns(link.ns_b, str(cloud_exe)), _env(cloud_xml, link_domain), tmp / f"{name}-cloud.log")
    others = []
    lib = cloud_exe.parents[1] / "mpc_privacy_attack"
    for role, xml in (observers or {}).items():
        args = ["--ros-args", "-p", f"bag_path:={tmp / f'{name}-cloud-bag'}", "-p", "side:=cloud"] \
            if role == "recorder" else []
        others.append(_start(in_ns(link.ns_b, str(lib / role), *args), _env(xml, link_domain),
                             tmp / f"{name}-{role}.log"))
    if others:
        time.sleep(3.0)  # the cloud-host processes connect to each other before the relay brings the plant's data
    relay_env = _loop_env(LOOP_DOMAIN)
    if plain:  # the relay refuses a profile without TLS unless told that it is meant (the control run)
        relay_env["MPC_PRIVACY_LINK_PLAIN"] = "1"
    relay = _start(_relay_cmd(link.ns_a, LOOP_DOMAIN, link_domain, relay_xml), relay_env, tmp / f"{name}-relay.log")
    if observers and "recorder" in observers:
        # The cloud-side recorder is a late joiner like any DDS subscriber (volatile instances): it
        # holds every instance only if it has matched the relay's publishers before the first one.
        # The plant waits for the plant-side recorder (/recorder/ready); the cloud host's recorder
        # says so in its log, read here before the session starts.
        log = tmp / f"{name}-recorder.log"
        deadline = time.monotonic() + 90.0
        while "recorder ready" not in (log.read_text() if log.exists() else ""):
            assert time.monotonic() < deadline, f"the cloud-side recorder never matched the link: {log.read_text()}"
            time.sleep(0.1)
    # The plant host's processes on 127.0.0.1 only (the loopback profile: rmw's LOCALHOST would leave
    # the plant domain and the proxy's cloud side reachable by a peer that names this host).
    session_env = {**_loop_env(LOOP_DOMAIN), **loopback_env(tmp / "loopback.xml", {})}
    capture = Capture(link.ns_a, link.dev_a, tmp / f"{name}.cap")
    try:
        with capture:
            start = time.monotonic()
            session = subprocess.run(
                in_ns(link.ns_a, str(cli), "session", "--external-cloud", "--horizon", "10", "--steps", str(STEPS),
                      "--seed", "1", *_session_args(cli), "--out", str(out)),
                env=session_env, capture_output=True, text=True, timeout=240)
            wall = time.monotonic() - start
    finally:
        relay_code = _stop(relay)
        other_codes = [_stop(p) for p in others]
        cloud_code = _stop(cloud)
    logs = {p: (tmp / f"{name}-{p}.log").read_text()[-2000:] for p in ("cloud", "relay", *(observers or {}))}
    assert session.returncode == 0, f"session: {session.stderr[-3000:]}\n{logs}"
    assert relay_code == 0 and cloud_code == 0 and not any(other_codes), logs
    summary = json.loads((out / "summary.json").read_text())
    data = read_session(out / "bag")
    cloud_bag = tmp / f"{name}-cloud-bag"
    return {"summary": summary, "data": data, "packets": ipv4_packets(capture.frames()), "wall": wall,
            "cloud_side": read_session(cloud_bag) if observers and "recorder" in observers else None}


def _f_patterns(data) -> set[bytes]:
    """The little-endian float64 bytes of every published f̃ entry (CDR is little-endian here) that
    is not a short, common bit pattern (0.0, ±1.0, integers would match unrelated bytes by chance)."""
    out = set()
    for inst in data.instances:
        for v in inst.f:
            if abs(v) > 1e-9 and v != round(v):
                out.add(struct.pack("<d", float(v)))
    return out


def _inspect(run: dict, listen_ports: set[int]) -> dict:
    from mpc_privacy_msgs.msg import ControlInput

    packets = run["packets"]
    tcp = [p for p in packets if p.proto == 6]
    udp = [p for p in packets if p.proto == 17]
    stream = b"".join(p.payload for p in tcp)
    patterns = _f_patterns(run["data"])
    return {
        "frames": len(packets), "tcp_segments": len(tcp), "tcp_payload_bytes": len(stream),
        "udp_packets": len(udp), "udp_rtps_packets": sum(p.payload.startswith(b"RTPS") for p in udp),
        "tcp_ports_other_than_the_cloud_hosts": sorted({(p.sport, p.dport) for p in tcp
                                                        if not listen_ports & {p.sport, p.dport}}),
        "tcp_peers": sorted({(p.src, p.dst) for p in tcp}),
        "rtps_headers_in_tcp": stream.count(b"RTPS"),
        "f_entries_searched": len(patterns),
        "f_entries_found": sum(pat in stream for pat in patterns),
        "steps": run["summary"]["steps"], "fallbacks": run["summary"]["fallbacks"],
        "mpc_inputs": sum(i["source"] == ControlInput.SOURCE_MPC for i in run["data"].inputs),
        "step_latency_ms": run["summary"].get("step_latency_ms"), "session_wall_s": round(run["wall"], 1),
        "solution_error": run["summary"].get("solution_error"),
    }


@pytest.mark.ros
@pytest.mark.slow
def test_loop_over_the_encrypted_link(link, tmp_path, link_domain):
    from mpc_privacy_cloud.ros.transport import CLOUD_HOST_PORTS, LinkProfile, cloud_host_profile, relay_profile

    certs, _ = _certs(tmp_path)
    addr = link.addr_b
    tls_relay = _write(tmp_path / "relay.xml", relay_profile(_tls(certs, "plant"), addr))
    cloud = cloud_host_profile("cloud", addr, _tls(certs, "cloud"))
    tls_cloud = _write(tmp_path / "cloud.xml", cloud)
    observers = {role: _write(tmp_path / f"{role}.xml", cloud_host_profile(role, addr, _tls(certs, "cloud")))
                 for role in ("eavesdropper", "recorder")}
    plain_relay = _write(tmp_path / "relay-plain.xml", LinkProfile(peers=relay_profile(None, addr, ("cloud",)).peers))
    plain_cloud = _write(tmp_path / "cloud-plain.xml", LinkProfile(listen_port=cloud.listen_port,
                                                                   whitelist=cloud.whitelist))
    ports = set(CLOUD_HOST_PORTS.values())
    tls_run = _session_over_link(link, tmp_path, "tls", tls_relay, tls_cloud, link_domain, observers)
    tls = _inspect(tls_run, ports)
    seen = tls_run["cloud_side"]  # the cloud host's recorder: what the cloud host saw over the link
    tls["cloud_host_bag"] = {"structures": len(seen.structures), "instances": len(seen.instances),
                             "solutions": len(seen.solutions), "estimates": len(seen.estimates),
                             "states": len(seen.states), "inputs": len(seen.inputs)}
    plain = _inspect(_session_over_link(link, tmp_path, "plain", plain_relay, plain_cloud, link_domain, plain=True),
                     ports)
    print("cloud link capture:", json.dumps({"impairment": link.impairment, "tls": tls, "plain TCP": plain},
                                            indent=2))
    for run in (tls, plain):
        assert run["steps"] == STEPS, run
        assert run["mpc_inputs"] >= STEPS // 2, run  # the loop closed through the cloud, over the link
        assert run["solution_error"] is not None and run["solution_error"] < 1e-5, run
        assert run["tcp_payload_bytes"] > 20_000, run  # the session's traffic crossed the veth
        assert run["udp_rtps_packets"] == 0, run  # nothing fell back to UDP
        assert run["tcp_ports_other_than_the_cloud_hosts"] == [], run  # every connection is to a listener in B
        assert run["f_entries_searched"] >= STEPS, run
    # The cloud host's eavesdropper and recorder reached the relay and the cloud over TLS as well:
    # every instance and solution, the structure, the eavesdropper's estimates; no state, no input.
    bag = tls["cloud_host_bag"]
    assert bag["instances"] == len(tls_run["data"].instances) and bag["solutions"] >= STEPS, tls
    assert bag["structures"] >= 1 and bag["estimates"] > 0, tls
    assert bag["states"] == 0 and bag["inputs"] == 0, tls
    # Without TLS the capture shows the QP data and RTPS in clear: the search works.
    assert plain["f_entries_found"] >= plain["f_entries_searched"] // 2, plain
    assert plain["rtps_headers_in_tcp"] > 0, plain
    # With TLS: not one f̃ entry, not one RTPS header.
    assert tls["f_entries_found"] == 0, tls
    assert tls["rtps_headers_in_tcp"] == 0, tls


# -- 3. the pieces on their own: certificates, profiles, the relay's framing ---------------------------------

def test_certs_make_a_private_ca_and_verifiable_host_certificates(tmp_path):
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    from mpc_privacy_attack.system.certs import host_credentials, make_certificates, parse_hosts

    made = make_certificates(tmp_path / "c", parse_hosts("plant=10.215.0.1,cloud"))
    _, other = _certs(tmp_path)
    ca = x509.load_pem_x509_certificate((tmp_path / "c" / "ca.pem").read_bytes())
    foreign_ca = x509.load_pem_x509_certificate((other / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert not (tmp_path / "c" / "ca-key.pem").exists()  # the CA key is discarded by default
    for name, creds in made.items():
        assert creds == host_credentials(tmp_path / "c", name)
        chain = x509.load_pem_x509_certificates(creds.cert_chain_file.read_bytes())
        assert [c.subject for c in chain] == [chain[0].subject, ca.subject]
        leaf = chain[0]
        leaf.verify_directly_issued_by(ca)  # raises if not signed by the CA
        with pytest.raises((ValueError, InvalidSignature)):  # issuer name mismatch, or a bad signature
            leaf.verify_directly_issued_by(foreign_ca)
        san = leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == [name]
        eku = leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert creds.private_key_file.stat().st_mode & 0o777 == 0o600
        from cryptography.hazmat.primitives.serialization import load_pem_private_key

        key = load_pem_private_key(creds.private_key_file.read_bytes(), password=None)
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        assert key.public_key().public_numbers() == leaf.public_key().public_numbers()
    san = x509.load_pem_x509_certificates(made["plant"].cert_chain_file.read_bytes())[0].extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.215.0.1"]
    make_certificates(tmp_path / "k", parse_hosts("cloud"), keep_ca_key=True)
    assert (tmp_path / "k" / "ca-key.pem").stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize("hosts", ["", "a,a", "bad_name", "ca", "x=not-an-ip", "-x"])
def test_certs_reject_bad_host_lists(hosts):
    from mpc_privacy_attack.system.certs import parse_hosts

    with pytest.raises(ValueError):
        parse_hosts(hosts)


def test_certs_command(tmp_path, capsys):
    from mpc_privacy_attack.system.cli import main

    assert main(["certs", "--out", str(tmp_path / "c"), "--hosts", "plant,cloud"]) == 0
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == [
        "ca.pem", "cloud-key.pem", "cloud.pem", "plant-key.pem", "plant.pem"]
    assert main(["certs", "--out", str(tmp_path / "d"), "--hosts", "a,a"]) == 2
    from mpc_privacy_cloud.ros.transport import check_profile

    for role, host in (("relay", "plant"), ("cloud", "cloud"), ("eavesdropper", "cloud")):
        out = tmp_path / f"{role}.xml"
        assert main(["link-profile", "--role", role, "--certs", str(tmp_path / "c"), "--host", host,
                     "--cloud-address", "10.1.2.3", "--out", str(out)]) == 0
        assert check_profile(out)["cert_chain_file"] == str((tmp_path / "c" / f"{host}.pem").resolve())
    assert main(["link-profile", "--role", "cloud", "--certs", str(tmp_path / "c"), "--host", "nobody",
                 "--cloud-address", "10.1.2.3", "--out", str(tmp_path / "x.xml")]) == 2


def test_profile_xml_has_one_tls_transport_and_no_builtin_ones(tmp_path):
    import xml.etree.ElementTree as ET

    from mpc_privacy_cloud.ros.transport import CLOUD_HOST_PORTS, cloud_host_profile, profile_xml, relay_profile

    certs, _ = _certs(tmp_path)
    ns = {"d": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    relay = ET.fromstring(profile_xml(relay_profile(_tls(certs, "plant"), "10.1.2.3")))
    descriptors = relay.findall(".//d:transport_descriptor", ns)
    assert len(descriptors) == 1 and descriptors[0].findtext("d:type", namespaces=ns) == "TCPv4"
    assert descriptors[0].find("d:listening_ports", ns) is None  # the relay listens on nothing
    tls = descriptors[0].find("d:tls", ns)
    assert tls is not None
    assert Path(tls.findtext("d:verify_file", namespaces=ns) or "") == certs / "ca.pem"
    assert [v.text for v in tls.findall("d:verify_mode/d:verify", ns)] == ["VERIFY_PEER", "VERIFY_FAIL_IF_NO_PEER_CERT"]
    participant = relay.find(".//d:participant", ns)
    assert participant is not None and participant.get("is_default_profile") == "true"
    assert participant.findtext("d:rtps/d:useBuiltinTransports", namespaces=ns) == "false"
    peers = [(loc.findtext("d:address", namespaces=ns), int(loc.findtext("d:physical_port", namespaces=ns) or 0))
             for loc in relay.findall(".//d:initialPeersList/d:locator/d:tcpv4", ns)]
    assert peers == [("10.1.2.3", port) for port in CLOUD_HOST_PORTS.values()]
    # Cloud host: each process listens on its port and names the higher ports (Fast DDS connects low to high).
    for role, port in CLOUD_HOST_PORTS.items():
        profile = cloud_host_profile(role, "10.1.2.3", _tls(certs, "cloud"))
        assert profile.listen_port == port
        assert [p.port for p in profile.peers] == [q for q in CLOUD_HOST_PORTS.values() if q > port]
    with pytest.raises(FileNotFoundError):
        profile_xml(relay_profile(_tls(tmp_path / "nowhere", "plant"), "10.1.2.3"))
    with pytest.raises(ValueError):
        cloud_host_profile("plant", "10.1.2.3", None)


def test_cloud_link_env_leaves_the_profile_alone(tmp_path):
    from mpc_privacy_cloud.ros.transport import PROFILE_ENV_VARS, cloud_link_env

    env = cloud_link_env(tmp_path / "p.xml", {"ROS_STATIC_PEERS": "10.0.0.9", "ROS_LOCALHOST_ONLY": "1",
                                              "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "KEEP": "x"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"  # rmw adds no SHM/UDP transport, no peer
    assert "ROS_STATIC_PEERS" not in env and "ROS_LOCALHOST_ONLY" not in env and env["KEEP"] == "x"
    assert all(env[v] == str((tmp_path / "p.xml").resolve()) for v in PROFILE_ENV_VARS)


def test_relay_frames_round_trip():
    import socket
    import threading

    from mpc_privacy_plant.relay_node import CLOUD_MATCHED, RELAYED, FrameChannel

    a, b = socket.socketpair()
    sender, receiver = FrameChannel(a), FrameChannel(b)
    payloads = [(0, b""), (RELAYED.index("/cloud/qp_instance"), bytes(range(256)) * 3),
                (CLOUD_MATCHED, b""), (1, os.urandom(3_000_000))]  # a large structure: many recv() calls
    thread = threading.Thread(target=lambda: [sender.send(t, p) for t, p in payloads])
    thread.start()
    got = [receiver.receive() for _ in payloads]
    thread.join()
    a.close()
    assert got == payloads
    assert receiver.receive() is None  # end of stream
    assert (sender.sent, receiver.received) == (len(payloads), len(payloads))


def test_check_profile_refuses_what_fast_dds_would_silently_replace(tmp_path):
    from mpc_privacy_cloud.ros.transport import (
        LinkProfile,
        ProfileError,
        check_profile,
        cloud_link_env,
        guard_environment,
        profile_xml,
        relay_profile,
    )

    certs, other = _certs(tmp_path)
    good = _write(tmp_path / "good.xml", relay_profile(_tls(certs, "plant"), "10.1.2.3"))
    summary = check_profile(good)
    assert summary["tls"] is True and summary["listening_ports"] == []
    assert guard_environment(cloud_link_env(good, {})) == summary
    assert guard_environment({}) is None  # a process off the link
    xml = good.read_text()
    bad = {
        "unparsable": xml.replace("</profiles>", ""),
        "builtin transports on": xml.replace("<useBuiltinTransports>false", "<useBuiltinTransports>true"),
        "plain TCP": profile_xml(LinkProfile(peers=relay_profile(None, "10.1.2.3").peers)),
        "missing key": xml.replace("plant-key.pem", "nowhere-key.pem"),
        "key of another host": xml.replace(str(certs / "plant-key.pem"), str(other / "cloud-key.pem")),
        "no verification": xml.replace("<verify>VERIFY_PEER</verify>", "<verify>VERIFY_NONE</verify>"),
        "two transports": xml.replace("<userTransports>", "<userTransports><transport_id>udp</transport_id>"),
    }
    for name, text in bad.items():
        path = tmp_path / f"{name.replace(' ', '_')}.xml"
        path.write_text(text)
        with pytest.raises(ProfileError):
            check_profile(path)
    assert check_profile(tmp_path / "plain_TCP.xml", require_tls=False)["tls"] is False
    with pytest.raises(ProfileError, match="SYSTEM_DEFAULT"):
        guard_environment({**cloud_link_env(good, {}), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"})


def test_relay_refuses_a_bad_profile(tmp_path):
    """The relay exits with EXIT_BAD_PARAMETER before any participant exists (no DDS traffic at all)."""
    (tmp_path / "bad.xml").write_text("<dds>")
    for args in (["--loop-domain", "1", "--link-domain", "2", "--link-profile", str(tmp_path / "bad.xml")],
                 ["--loop-domain", "1", "--link-domain", "1", "--link-profile", str(tmp_path / "bad.xml")],
                 ["--loop-domain", "1", "--link-domain", "2", "--link-profile", str(tmp_path / "none.xml")]):
        proc = subprocess.run([sys.executable, "-m", "mpc_privacy_plant.relay_node", *args], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert "relay:" in proc.stderr
