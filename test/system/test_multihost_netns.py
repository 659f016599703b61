"""The cloud on another host (issue 7): plant and proxy in one network namespace, cloud in another.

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
# The test process's own domain (conftest: picked free on this host and claimed for the run).
DOMAIN_ID = TEST_DOMAIN_ID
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


def _ros_env(peer: str) -> dict[str, str]:
    """Discovery on this namespace's loopback plus the peer across the link (Jazzy: LOCALHOST + static peers)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_STATIC_PEERS=peer)
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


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
        cloud = subprocess.Popen(link.exec_cmd(link.ns_b, str(cloud_exe)), env=_ros_env(ADDR_A),
                                 stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    session = None
    try:
        time.sleep(1.0)
        assert cloud.poll() is None, cloud_log.read_text()
        start = time.monotonic()
        session = subprocess.Popen(
            link.exec_cmd(link.ns_a, str(cli), "session", "--external-cloud", "--horizon", "10",
                          "--steps", str(STEPS), "--seed", "1", "--domain-id", str(DOMAIN_ID), "--out", str(out)),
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
        "session_wall_s": round(wall, 1), "domain_id": DOMAIN_ID,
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
