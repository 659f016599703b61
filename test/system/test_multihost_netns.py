"""The cloud on another host (issue 7): plant and proxy in one network namespace, cloud in another;
and (issue 14) the plant domain never reaches the cloud's host.

Issue 14: the session runs the plant side on the plant domain (``--domain-id``) and the cloud side
on the cloud domain (``--cloud-domain-id``); the cloud in namespace B joins the cloud domain.
:func:`test_the_plant_domain_is_unreachable_from_the_cloud_namespace` runs a whole session in
namespace A (everything on loopback: the plant host) while participants in namespace B, on the
plant domain's id, the cloud domain's id and domain 0, each with A's address as static peer, try
to discover and read it, and a raw capture (AF_PACKET) on A's end of the veth counts the RTPS
packets A sends per domain. A control run of the same session without the plant side's
loopback-only Fast DDS profile (:func:`mpc_privacy_cloud.ros.domains.loopback_profile`) shows the
probe sees a leak when there is one (``LOCALHOST`` alone does not stop it). B's processes get a
/dev/shm of their own (a mount namespace), as a second host would have.

Two network namespaces of this test's own are joined by a veth pair (10.213.0.1/24 ↔ 10.213.0.2/24)
with latency and loss on both ends. DDS discovery is confined to
each namespace's loopback plus the other end of the link: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
with ``ROS_STATIC_PEERS`` = the peer's address (the Jazzy "Improved Dynamic Discovery" combination
for nodes on different hosts: LOCALHOST + static peers on both sides). Nothing is sent anywhere but
loopback and those two addresses; the namespaces, and with them the veth pair, are always deleted.

The impairment: ``tc qdisc add dev X root netem delay 5ms loss 5%`` on each end. On kernels built
without ``sch_netem`` (CONFIG_NET_SCH_NETEM unset, as in some VM/sandbox kernels) the same is
built from what they do have: the 5 % loss by a classic-BPF random-drop filter on a ``clsact``
egress hook (``tc filter ... bpf da bytecode``, ``ld rand``; dropped in the kernel and counted
there) and the 5 ms by redirecting every IPv4 packet arriving on the veth (tc ``mirred``) to a tap
device whose user-space end, a small relay, hands it back to the stack 5 ms later. The test
prints which one it used, the packets each end transmitted and dropped during the session, and
the loss and round-trip time a UDP echo probe measured over the link. It skips, saying why, when
it is not root or the namespaces, the veth pair, or both kinds of impairment cannot be made.
The namespaces share /dev/shm, so the test also checks that Fast DDS's shared-memory transport
was no path around the link: a writer maps the port segment (/dev/shm/fastrtps_port*) of each
reader it reaches through shared memory, and no segment is ever mapped by both processes.
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` and a default XML profile without SHM had no effect on this
rmw_fastrtps/Fast DDS 2.14 build, so the check observes instead of forbidding.)

Under loss a lost RTPS sample waits for the reliable writer's next heartbeat, which can outlast
the proxy's ``solution_timeout`` (2 s): the proxy then falls back (a counted fallback). The test
checks every step got exactly one input (MPC or fallback), most of them from the cloud.

Measured here (kernel without netem, so the substitute; `pytest -rP` prints the report): per
end 4.6–6.1 % of the session's packets dropped (kernel counters), UDP echo round trip 10.6 ms
median, 8–14 % of echoes lost (both directions); 60/60 steps, 0–10 fallbacks, 0 violations,
15–38 s of session.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ADDR_A, ADDR_B = "10.213.0.1", "10.213.0.2"
LOSS_PERCENT = 5
DELAY_MS = 5
STEPS = 60


def _cloud_domain() -> int:
    """The cloud domain: ``MPC_PRIVACY_TEST_DOMAIN_2`` if set, else a free domain other than the plant's,
    claimed (``flock``) for this process's life like the test domain itself.

    Not ``TEST_DOMAIN_ID + 1``: nobody claims that one, so another pytest process or xdist worker of this
    host may pick it as its own domain, and the namespaces share the host's /dev/shm (Fast DDS picks
    participant ids and shared-memory ports host-wide, per domain).
    """
    pinned = os.environ.get("MPC_PRIVACY_TEST_DOMAIN_2", "").strip()
    if pinned:
        return int(pinned)
    from mpc_privacy_cloud.ros.domains import candidate_domains, pick_free_domain

    return pick_free_domain([d for d in candidate_domains() if d != TEST_DOMAIN_ID])


# The test process's own domain (conftest: picked free on this host and claimed for the run): the plant
# domain; the cloud domain another free one claimed for the run (issue 14: plant and cloud sides on two domains).
DOMAIN_ID = TEST_DOMAIN_ID
CLOUD_DOMAIN_ID = _cloud_domain()
_serial = itertools.count()

# Classic BPF, run as a direct-action tc classifier: A = a random u32 (SKF_AD_OFF + SKF_AD_RANDOM);
# if A >= threshold return TC_ACT_OK (0), else TC_ACT_SHOT (2): drops LOSS_PERCENT % of packets.
_DROP_THRESHOLD = (1 << 32) * LOSS_PERCENT // 100
_DROP_BYTECODE = f"4,32 0 0 {0xFFFFF000 + 56},53 1 0 {_DROP_THRESHOLD},6 0 0 2,6 0 0 0"

_ECHO_SERVER = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], int(sys.argv[2])))
s.settimeout(float(sys.argv[3]))
print("ready", flush=True)
try:
    while True:
        data, peer = s.recvfrom(64)
        s.sendto(data, peer)
except (TimeoutError, OSError):
    pass
"""

_ECHO_CLIENT = """
import json, socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.settimeout(0.05)
rtts, lost = [], 0
for i in range(int(sys.argv[3])):
    payload = i.to_bytes(4, "big")
    t = time.perf_counter()
    s.sendto(payload, (sys.argv[1], int(sys.argv[2])))
    try:
        while s.recv(64) != payload:
            pass
        rtts.append(time.perf_counter() - t)
    except TimeoutError:
        lost += 1
rtts.sort()
print(json.dumps({"probes": int(sys.argv[3]), "lost": lost,
                  "rtt_ms_median": rtts[len(rtts) // 2] * 1e3 if rtts else None}))
"""


_DELAY_RELAY = """
import fcntl, heapq, os, select, struct, sys, time
fd = os.open("/dev/net/tun", os.O_RDWR)
fcntl.ioctl(fd, 0x400454CA, struct.pack("16sH", sys.argv[1].encode(), 0x0002 | 0x1000))  # TUNSETIFF TAP|NO_PI
delay = float(sys.argv[2]) / 1e3
print("ready", flush=True)
queue, n = [], 0
while True:  # until stdin closes: hold every frame read from the tap `delay` s, then write it back
    r, _, _ = select.select([fd, 0], [], [], max(0.0, queue[0][0] - time.monotonic()) if queue else None)
    if 0 in r and not os.read(0, 1):
        break
    if fd in r:
        n += 1
        heapq.heappush(queue, (time.monotonic() + delay, n, os.read(fd, 65536)))
    while queue and queue[0][0] <= time.monotonic():
        os.write(fd, heapq.heappop(queue)[2])
print("relayed", n, flush=True)
"""


@dataclass
class Link:
    """Two namespaces joined by an impaired veth pair."""

    ns_a: str
    ns_b: str
    dev_a: str
    dev_b: str
    impairment: str  # "netem" or "bpf-drop" (+ tap delay relay)
    description: str

    def exec_cmd(self, ns: str, *cmd: str) -> list[str]:
        return ["ip", "netns", "exec", ns, *cmd]

    def stats(self, ns: str, dev: str) -> dict[str, int]:
        """What ``dev`` transmitted (link counters) and what its impairing qdisc dropped (tc counters).

        (The clsact qdisc's own "Sent" counts ingress as well as egress, so the link's TX counters
        are the denominator: loss = dropped / (transmitted + dropped), for netem as for the filter.)
        """
        out = _run(self.exec_cmd(ns, "tc", "-s", "qdisc", "show", "dev", dev)).stdout
        kind = "netem" if self.impairment == "netem" else "clsact"
        m = re.search(r"Sent \d+ bytes \d+ pkt \(dropped (\d+)", out[out.index(f"qdisc {kind}"):])
        assert m, out
        tx = json.loads(_run(["ip", "-n", ns, "-j", "-s", "link", "show", "dev", dev]).stdout)[0]["stats64"]["tx"]
        return {"tx_bytes": int(tx["bytes"]), "tx_packets": int(tx["packets"]), "dropped": int(m.group(1))}

    @staticmethod
    def loss_fraction(stats: dict[str, int]) -> float:
        return stats["dropped"] / max(1, stats["tx_packets"] + stats["dropped"])


def _run(cmd: list[str], check: bool = True, timeout: float = 20.0) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {proc.returncode}: {(proc.stderr or proc.stdout).strip()}")
    return proc


def _step(what: str, cmd: list[str]) -> None:
    """Run one set-up step of the fixture; skip the test (with the reason) if it fails."""
    try:
        _run(cmd)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"network namespaces unavailable here: {what} failed: {exc}")


def _netem(ns: str, dev: str) -> str | None:
    """``tc qdisc add dev DEV root netem delay .. loss ..``; the error of ``tc`` if it cannot."""
    try:
        _run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem",
              "delay", f"{DELAY_MS}ms", "loss", f"{LOSS_PERCENT}%"])
        return None
    except RuntimeError as exc:
        return str(exc)


def _bpf_drop_and_delay(ns: str, dev: str, relays: list[subprocess.Popen]) -> None:
    """Without netem: loss on egress (classic-BPF random drop), delay on ingress (a tap relay).

    Every IPv4 packet arriving on ``dev`` is redirected (tc mirred) to a tap device of the same
    MAC address whose user-space end, a small relay, writes it back into the tap after DELAY_MS,
    where the stack receives it. ARP is left alone; rp_filter off and IPv6 off on the tap.
    """
    in_ns = ["ip", "netns", "exec", ns]
    _run([*in_ns, "tc", "qdisc", "add", "dev", dev, "clsact"])
    _run([*in_ns, "tc", "filter", "add", "dev", dev, "egress", "bpf", "da", "bytecode", _DROP_BYTECODE])
    tap = "mpcdelay"
    relay = subprocess.Popen([*in_ns, sys.executable, "-c", _DELAY_RELAY, tap, str(DELAY_MS)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    relays.append(relay)
    assert relay.stdout is not None
    if relay.stdout.readline().strip() != "ready":
        raise RuntimeError(f"tap delay relay: {relay.communicate(timeout=10)[1].strip()}")
    mac = _run(["ip", "-n", ns, "-br", "link", "show", "dev", dev]).stdout.split()[2]
    for key, value in (("ipv4/conf/all/rp_filter", "0"), (f"ipv4/conf/{tap}/rp_filter", "0"),
                       (f"ipv6/conf/{tap}/disable_ipv6", "1")):
        _run([*in_ns, "sh", "-c", f"echo {value} > /proc/sys/net/{key}"])
    _run(["ip", "-n", ns, "link", "set", tap, "address", mac, "arp", "off", "up"])
    _run([*in_ns, "tc", "filter", "add", "dev", dev, "ingress", "protocol", "ip", "u32", "match", "u32", "0", "0",
          "action", "mirred", "egress", "redirect", "dev", tap])


@pytest.fixture
def link():
    """Namespaces A (plant, proxy) and B (cloud) joined by an impaired veth pair; always deleted."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (creating them, veth pairs and qdiscs)")
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            pytest.skip(f"network namespaces unavailable here: no `{tool}` command (iproute2)")
    tag = f"{os.getpid()}{next(_serial)}"
    ns_a, ns_b = f"mpcA{tag}", f"mpcB{tag}"
    dev_a, dev_b = "mpcva", "mpcvb"  # created inside the namespaces: never visible on the host
    ends = ((ns_a, dev_a), (ns_b, dev_b))
    made: list[str] = []
    relays: list[subprocess.Popen] = []
    try:
        for ns in (ns_a, ns_b):
            _step(f"`ip netns add {ns}`", ["ip", "netns", "add", ns])
            made.append(ns)
        _step("creating the veth pair", ["ip", "link", "add", dev_a, "netns", ns_a, "type", "veth",
                                         "peer", "name", dev_b, "netns", ns_b])
        for (ns, dev), addr in zip(ends, (ADDR_A, ADDR_B)):
            _step(f"addressing {dev}", ["ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev])
            _step(f"`lo` up in {ns}", ["ip", "-n", ns, "link", "set", "lo", "up"])
            _step(f"{dev} up", ["ip", "-n", ns, "link", "set", dev, "up"])
        errors = [_netem(ns, dev) for ns, dev in ends]
        if not any(errors):
            impairment = "netem"
            description = f"tc netem delay {DELAY_MS}ms loss {LOSS_PERCENT}% on both ends"
        else:
            netem_error = next(e for e in errors if e)
            for ns, dev in ends:
                _run(["ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root"], check=False)
            try:
                for ns, dev in ends:
                    _bpf_drop_and_delay(ns, dev, relays)
            except (RuntimeError, OSError, IndexError, subprocess.TimeoutExpired) as exc:
                pytest.skip(f"cannot impair the link: netem unavailable ({netem_error}), and the substitute "
                            f"(BPF random drop + tap delay relay) failed too ({exc})")
            impairment = "bpf-drop"
            description = (f"netem unavailable ({netem_error}); substitute on both ends: {LOSS_PERCENT}% random "
                           f"drop on egress (classic-BPF tc filter, kernel) + {DELAY_MS} ms delay on ingress "
                           "(tc mirred to a tap + user-space relay)")
        yield Link(ns_a, ns_b, dev_a, dev_b, impairment, description)
    finally:
        for relay in relays:
            if relay.poll() is None:
                try:
                    relay.communicate(timeout=5)  # closing stdin stops it
                except subprocess.TimeoutExpired:
                    relay.kill()
                    relay.wait(timeout=5)
        for ns in made:
            _run(["ip", "netns", "del", ns], check=False)


def _probe(link: Link, count: int = 200) -> dict:
    """Loss and round-trip time of UDP echoes from A to B over the link."""
    port = "47001"
    server = subprocess.Popen(link.exec_cmd(link.ns_b, sys.executable, "-c", _ECHO_SERVER, ADDR_B, port, "2"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None and server.stdout.readline().strip() == "ready", server.stderr
        out = _run(link.exec_cmd(link.ns_a, sys.executable, "-c", _ECHO_CLIENT, ADDR_B, port, str(count)),
                   timeout=60).stdout
        return json.loads(out)
    finally:
        server.wait(timeout=10)


def _executables() -> tuple[Path, Path]:
    from ament_index_python.packages import get_package_prefix

    cloud = Path(get_package_prefix("mpc_privacy_cloud")) / "lib" / "mpc_privacy_cloud" / "cloud"
    cli = Path(get_package_prefix("mpc_privacy_attack")) / "bin" / "mpc-privacy"
    if not cli.exists():
        cli = Path(sys.prefix) / "bin" / "mpc-privacy"
    assert cloud.exists() and cli.exists(), (cloud, cli)
    return cloud, cli


#: Fast DDS reads its XML profiles from the file these name (once per process, for every participant).
PROFILE_ENV_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def _ros_env(peer: str, domain: int = DOMAIN_ID) -> dict[str, str]:
    """Discovery on this namespace's loopback plus the peer across the link (Jazzy: LOCALHOST + static peers).

    Fast DDS's own transports: no profiles file, whatever this test process's environment names. An
    in-process ``run_session`` of an earlier test of the same pytest process (``make test``: an xdist
    worker runs many) sets ``FASTRTPS_DEFAULT_PROFILES_FILE`` to the loopback-only profile
    (:func:`mpc_privacy_cloud.ros.domains.confine_transport` on ``os.environ``); inherited here it binds
    the cloud, the spies and the session's cloud side to 127.0.0.1, and nothing crosses the link (the
    session: "DDS discovery incomplete ... /cloud/qp_solution"; the control spy: no plant node).
    """
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_STATIC_PEERS=peer)
    for var in ("ROS_LOCALHOST_ONLY", *PROFILE_ENV_VARS):
        env.pop(var, None)
    return env


def test_ros_env_drops_an_inherited_profiles_file(monkeypatch) -> None:
    """The processes across the link never inherit the test process's Fast DDS profiles file."""
    for var in PROFILE_ENV_VARS:
        monkeypatch.setenv(var, "/tmp/mpc-privacy-fastdds/loopback.xml")
    monkeypatch.setenv("ROS_LOCALHOST_ONLY", "1")
    env = _ros_env(ADDR_A, CLOUD_DOMAIN_ID)
    assert not set(PROFILE_ENV_VARS) & env.keys(), env
    assert "ROS_LOCALHOST_ONLY" not in env
    assert (env["ROS_DOMAIN_ID"], env["ROS_STATIC_PEERS"], env["ROS_AUTOMATIC_DISCOVERY_RANGE"]) == (
        str(CLOUD_DOMAIN_ID), ADDR_A, "LOCALHOST")
    assert CLOUD_DOMAIN_ID != DOMAIN_ID


def _shm_ports(pid: int) -> set[str]:
    """The Fast DDS shared-memory segments (ports and data) process ``pid`` has mapped."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return set()
    return set(re.findall(r"/dev/shm/(fastrtps_\w+)", maps))


class _ShmWatch(threading.Thread):
    """Samples the Fast DDS shm segments two processes have mapped, until stopped."""

    def __init__(self, a: int, b: int) -> None:
        super().__init__(daemon=True)
        self.pids = (a, b)
        self.seen: tuple[set[str], set[str]] = (set(), set())
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.wait(0.2):
            for pid, seen in zip(self.pids, self.seen):
                seen.update(_shm_ports(pid))


def _stop(proc: subprocess.Popen) -> int:
    """SIGINT to the process group, then wait; SIGKILL (and remove its Fast DDS shm files) if stuck."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        return proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        mapped = _shm_ports(proc.pid)
        os.killpg(proc.pid, signal.SIGKILL)
        code = proc.wait(timeout=10)
        _remove_orphaned_fastdds_shm(mapped)
        return code


def _remove_orphaned_fastdds_shm(names: set[str]) -> None:
    """Remove the Fast DDS shm files (segment, its ``_el`` lock, its ``sem.*_mutex``) of a killed
    process that no live process still has open or mapped."""
    in_use: set[str] = set()
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            in_use |= _shm_ports(int(proc.name))
            in_use.update(Path(os.readlink(fd)).name for fd in (proc / "fd").iterdir())
        except (OSError, ValueError):
            continue
    for name in names - in_use:
        for path in (f"{name}", f"{name}_el", f"sem.{name}_mutex"):
            if path not in in_use:
                (Path("/dev/shm") / path).unlink(missing_ok=True)


def test_cloud_in_another_namespace_over_a_lossy_link(link, tmp_path):
    from mpc_privacy_attack.bag import read_session
    from mpc_privacy_msgs.msg import ControlInput

    cloud_exe, cli = _executables()
    probe = _probe(link)
    before = {d: link.stats(ns, d) for ns, d in ((link.ns_a, link.dev_a), (link.ns_b, link.dev_b))}
    out = tmp_path / "session"
    cloud_log = tmp_path / "cloud.log"
    with cloud_log.open("w") as log:
        cloud = subprocess.Popen(link.exec_cmd(link.ns_b, str(cloud_exe)), env=_ros_env(ADDR_A, CLOUD_DOMAIN_ID),
                                 stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    session = None
    try:
        time.sleep(1.0)
        assert cloud.poll() is None, cloud_log.read_text()
        start = time.monotonic()
        session = subprocess.Popen(
            link.exec_cmd(link.ns_a, str(cli), "session", "--external-cloud", "--horizon", "10",
                          "--steps", str(STEPS), "--seed", "1", "--domain-id", str(DOMAIN_ID),
                          "--cloud-domain-id", str(CLOUD_DOMAIN_ID), "--out", str(out)),
            env=_ros_env(ADDR_B), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        watch = _ShmWatch(session.pid, cloud.pid)
        watch.start()
        try:
            _, session_err = session.communicate(timeout=120)
        finally:
            watch.halt.set()
            watch.join()
        wall = time.monotonic() - start
    finally:
        if session is not None and session.poll() is None:
            _stop(session)
        cloud_code = _stop(cloud)
    cloud_err = cloud_log.read_text()
    assert session.returncode == 0, f"session: {session_err[-3000:]}\ncloud: {cloud_err[-2000:]}"
    assert cloud_code == 0, cloud_err[-2000:]

    after = {d: link.stats(ns, d) for ns, d in ((link.ns_a, link.dev_a), (link.ns_b, link.dev_b))}
    delta = {d: {k: after[d][k] - before[d][k] for k in after[d]} for d in after}
    summary = json.loads((out / "summary.json").read_text())
    data = read_session(out / "bag")
    sources = [i["source"] for i in data.inputs]
    mpc = sources.count(ControlInput.SOURCE_MPC)
    report = {
        "impairment": link.description,
        "probe_A_to_B_udp_echo": probe,
        "kernel_counters_during_session": {
            d: {**v, "loss": round(link.loss_fraction(v), 4)} for d, v in delta.items()},
        "steps": summary["steps"], "mpc_inputs": mpc, "fallbacks": summary["fallbacks"],
        "plant_holds": summary["plant_holds"], "step_latency_ms": summary["step_latency_ms"],
        "session_wall_s": round(wall, 1), "domain_id": DOMAIN_ID, "cloud_domain_id": CLOUD_DOMAIN_ID,
        "shm_ports_mapped": {"session": sorted(watch.seen[0]), "cloud": sorted(watch.seen[1])},
    }
    print("multihost netns:", json.dumps(report, indent=2))

    # The whole session ran over the link: the cloud's traffic crossed the veth both ways,
    # and the kernel dropped packets of it.
    for d in delta.values():
        assert d["tx_bytes"] > 20_000, report
    assert watch.seen[0] and watch.seen[1], report  # the sampler saw both processes
    assert not watch.seen[0] & watch.seen[1], report  # no shared-memory path between A and B
    assert sum(d["dropped"] for d in delta.values()) > 0, report
    # Every step, in bounds, no NaN; one input per step, MPC or a counted fallback.
    assert summary["steps"] == STEPS, report
    assert summary["callback_errors"] == {}, report
    assert summary["constraint_violations"] == 0, report
    assert summary["rmse"] is not None and np.isfinite(summary["rmse"]), report
    assert np.isfinite(summary["max_abs_u"]), report
    u = np.array([i["u"] for i in data.inputs])
    assert np.isfinite(u).all()
    assert sorted(i["step"] for i in data.inputs) == list(range(STEPS))
    assert mpc + summary["fallbacks"] == STEPS, report
    assert mpc >= STEPS // 2, report  # the loop closed through the cloud for most steps
    assert summary["solution_error"] is not None and summary["solution_error"] < 1e-5, report


# -- issue 14: the plant domain never leaves the plant host ---------------------------------------------
#: Counts every IPv4 UDP packet on a device (AF_PACKET, both directions) by direction (sent by the address
#: ``argv[4]`` or not) and by the DDS domain whose RTPS port block (``7400 + 250 d`` …) its source or
#: destination port is in, until the stop file appears.
_SNIFFER = r"""
import json, os, socket, struct, sys, time
from collections import Counter
dev, stop, domains, me = sys.argv[1], sys.argv[2], [int(d) for d in sys.argv[3].split(",")], sys.argv[4]
s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))
s.bind((dev, 0))
s.settimeout(0.1)
print("ready", flush=True)
counts, total = Counter(), 0
while not os.path.exists(stop):
    try:
        frame = s.recv(65535)
    except TimeoutError:
        continue
    ip = frame[14:]
    if len(ip) < 28 or ip[0] >> 4 != 4 or ip[9] != 17:
        continue
    total += 1
    ihl = (ip[0] & 15) * 4
    sport, dport = struct.unpack("!HH", ip[ihl:ihl + 4])
    way = "sent" if socket.inet_ntoa(ip[12:16]) == me else "received"
    for d in domains:
        if any(7400 + 250 * d <= p < 7400 + 250 * (d + 1) for p in (sport, dport)):
            counts[f"{way} {d}"] += 1
print(json.dumps({"udp_packets": total, "by_domain": counts}), flush=True)
"""

#: A participant of the "cloud host" that tries hard to reach the plant host: static peer = its address.
_REMOTE_SPY = r"""
import json, os, sys, time
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from mpc_privacy_msgs.msg import ControlInput, PlantState
domain, stop = int(sys.argv[1]), sys.argv[2]
rclpy.init(domain_id=domain)
node = Node("remote_spy")
qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.BEST_EFFORT)
got = {"/plant/state": 0, "/plant/control": 0}
def count(topic):
    def cb(_msg):
        got[topic] += 1
    return cb
node.create_subscription(PlantState, "/plant/state", count("/plant/state"), qos, raw=True)
node.create_subscription(ControlInput, "/plant/control", count("/plant/control"), qos, raw=True)
print("ready", flush=True)
seen = set()
while not os.path.exists(stop):
    rclpy.spin_once(node, timeout_sec=0.05)
    seen.update(n for n in node.get_node_names() if n != "remote_spy")
print(json.dumps({"domain": domain, "nodes": sorted(seen), "received": got}), flush=True)
"""


#: Steps of the probed sessions: about 10 s here, several of the spies' periodic discovery announcements
#: (Fast DDS: every 3 s after an initial burst), so that a reachable plant host is found well before the end.
PROBE_STEPS = 2000


def _in_own_host(link: Link, ns: str, *cmd: str) -> list[str]:
    """``cmd`` in namespace ``ns`` with a /dev/shm of its own (a mount namespace: the other "host" does
    not share the plant host's shared-memory segments, as a real second host would not)."""
    return link.exec_cmd(ns, "unshare", "--mount", "sh", "-c",
                         'mount -t tmpfs -o size=64m tmpfs /dev/shm && exec "$@"', "sh", *cmd)


def _ready(proc: subprocess.Popen, what: str) -> None:
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    assert line == "ready", f"{what}: {line!r} {proc.stderr.read() if proc.stderr and proc.poll() is not None else ''}"


def _probe_the_plant_host(link: Link, tmp_path: Path, name: str, session_env: dict[str, str]) -> dict:
    """A whole session on the plant host (namespace A, every node on loopback), while remote spies in the
    cloud namespace (B) on the plant domain's id, the cloud domain's id and domain 0 — each with the
    plant host as static peer — listen, and a capture on A's veth counts RTPS packets by domain."""
    _, cli = _executables()
    stop = tmp_path / f"{name}.stop"
    domains = (DOMAIN_ID, CLOUD_DOMAIN_ID, 0)  # domain 0 only inside these namespaces of the test's own
    sniffer = subprocess.Popen(link.exec_cmd(link.ns_a, sys.executable, "-c", _SNIFFER, link.dev_a, str(stop),
                                             ",".join(map(str, domains)), ADDR_A),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    spies = {}
    session = None
    try:
        _ready(sniffer, "sniffer")
        for d in domains:
            spies[d] = subprocess.Popen(_in_own_host(link, link.ns_b, sys.executable, "-c", _REMOTE_SPY, str(d),
                                                     str(stop)),
                                        env=_ros_env(ADDR_A, d), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True, start_new_session=True)
            _ready(spies[d], f"spy on domain {d}")
        time.sleep(2.0)  # the spies' initial announcements to the plant host are out
        session = subprocess.run(
            link.exec_cmd(link.ns_a, str(cli), "session", "--horizon", "5", "--steps", str(PROBE_STEPS), "--seed", "2",
                          "--domain-id", str(DOMAIN_ID), "--cloud-domain-id", str(CLOUD_DOMAIN_ID),
                          "--out", str(tmp_path / name)),
            env=session_env, capture_output=True, text=True, timeout=240)
        time.sleep(1.0)
    finally:
        stop.touch()
    outputs = {d: json.loads(p.communicate(timeout=30)[0].strip().splitlines()[-1]) for d, p in spies.items()}
    capture = json.loads(sniffer.communicate(timeout=30)[0].strip().splitlines()[-1])
    assert session is not None and session.returncode == 0, session.stderr[-3000:] if session else None
    summary = json.loads((tmp_path / name / "summary.json").read_text())
    return {"spies": outputs, "capture": capture, "steps": summary["steps"],
            "wall_time_s": round(summary["wall_time_s"], 1)}


def test_the_plant_domain_is_unreachable_from_the_cloud_namespace(link, tmp_path):
    """Issue 14: from the cloud host, nothing of the plant domain can be discovered or received, and no
    RTPS packet of the plant domain crosses the link. The control run shows the probe would see a leak:
    the same session without the plant side's loopback-only transport (discovery LOCALHOST alone only
    stops the plant host from *looking* for peers; its sockets listen on every interface, so a remote
    participant that names it as a static peer finds it)."""
    env = {k: v for k, v in os.environ.items() if k not in ("ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY",
                                                            *PROFILE_ENV_VARS)}
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    open_profile = tmp_path / "default_transports.xml"  # the control: Fast DDS's builtin transports
    open_profile.write_text('<?xml version="1.0" encoding="UTF-8" ?>\n'
                            '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n'
                            '  <participant profile_name="open" is_default_profile="true"><rtps/></participant>\n'
                            '</profiles>\n')
    control = _probe_the_plant_host(link, tmp_path, "control", dict(env, FASTRTPS_DEFAULT_PROFILES_FILE=str(
        open_profile)))
    gateway = _probe_the_plant_host(link, tmp_path, "gateway", env)
    print("plant domain from the cloud namespace:", json.dumps({"control (no loopback-only transport)": control,
                                                                "gateway": gateway}, indent=2))
    p, c = f"sent {DOMAIN_ID}", f"sent {CLOUD_DOMAIN_ID}"  # RTPS packets the plant host sent, by domain
    # The probe works: without the plant side's transport the spy on the plant domain finds and reads the loop.
    leak = control["spies"][DOMAIN_ID]
    assert "plant" in leak["nodes"] and leak["received"]["/plant/state"] > 0, control
    assert control["capture"]["by_domain"].get(p, 0) > 0, control
    # The gateway: nothing of the plant host is found on any of the three domains, nothing received, no packet.
    for d, spy in gateway["spies"].items():
        assert spy["nodes"] == [], (d, gateway)
        assert spy["received"] == {"/plant/state": 0, "/plant/control": 0}, (d, gateway)
    assert gateway["capture"]["by_domain"].get(p, 0) == 0, gateway
    assert gateway["capture"]["by_domain"].get(c, 0) == 0, gateway  # on one host the cloud side stays there too
    assert gateway["capture"]["by_domain"].get(f"received {DOMAIN_ID}", 0) > 0, gateway  # the spies' attempts
    assert gateway["steps"] == PROBE_STEPS, gateway
