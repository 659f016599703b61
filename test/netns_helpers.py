"""Two network namespaces joined by an impaired veth pair, and a packet capture on the veth.

For tests that put the plant host and the cloud host in namespaces of their own (issue 7, 14).
Nothing here leaves the namespaces: they have only ``lo`` and their end of the veth, and are
always deleted (with the veth pair) when the context manager exits.

Impairment: ``tc netem delay D loss L`` on both ends where the kernel has ``sch_netem``; else
the same from what such kernels have: the loss by a classic-BPF random-drop filter on a
``clsact`` egress hook (dropped and counted in the kernel), the delay by redirecting every IPv4
packet arriving on the veth (tc ``mirred``) to a tap device whose user-space end hands it back
D ms later (the approach of test/system/test_multihost_netns.py).

Capture: an ``AF_PACKET`` raw socket bound to the veth inside its namespace (a small Python
process; no tcpdump needed) writes every frame, both directions, length-prefixed to a file.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import struct
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

_DELAY_RELAY = """
import fcntl, heapq, os, select, struct, sys, time
fd = os.open("/dev/net/tun", os.O_RDWR)
fcntl.ioctl(fd, 0x400454CA, struct.pack("16sH", sys.argv[1].encode(), 0x0002 | 0x1000))  # TUNSETIFF TAP|NO_PI
delay = float(sys.argv[2]) / 1e3
print("ready", flush=True)
queue, n = [], 0
while True:
    r, _, _ = select.select([fd, 0], [], [], max(0.0, queue[0][0] - time.monotonic()) if queue else None)
    if 0 in r and not os.read(0, 1):
        break
    if fd in r:
        n += 1
        heapq.heappush(queue, (time.monotonic() + delay, n, os.read(fd, 65536)))
    while queue and queue[0][0] <= time.monotonic():
        os.write(fd, heapq.heappop(queue)[2])
"""

_CAPTURE = """
import os, select, socket, struct, sys
s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))  # ETH_P_ALL
s.bind((sys.argv[1], 0))
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
out = open(sys.argv[2], "wb")
print("ready", flush=True)
while True:
    r, _, _ = select.select([s, 0], [], [])
    if s in r:
        frame = s.recv(65535)
        out.write(struct.pack("<I", len(frame)) + frame)
    if 0 in r and not os.read(0, 1):
        break
out.close()
"""


def run(cmd: list[str], check: bool = True, timeout: float = 20.0) -> subprocess.CompletedProcess:
    """Run ``cmd``; raise :class:`RuntimeError` with its stderr on failure when ``check``."""
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {proc.returncode}: {(proc.stderr or proc.stdout).strip()}")
    return proc


def in_ns(ns: str, *cmd: str) -> list[str]:
    """``cmd`` run inside namespace ``ns``."""
    return ["ip", "netns", "exec", ns, *cmd]


@dataclass
class NetnsLink:
    """Namespaces ``ns_a`` (address ``addr_a`` on ``dev_a``) and ``ns_b`` joined by a veth pair."""

    ns_a: str
    ns_b: str
    dev_a: str
    dev_b: str
    addr_a: str
    addr_b: str
    impairment: str = "none"
    relays: list[subprocess.Popen] = field(default_factory=list)


def _drop_bytecode(loss_percent: float) -> str:
    """Classic BPF (direct action): A = random u32; drop (TC_ACT_SHOT) if A < threshold."""
    threshold = int((1 << 32) * loss_percent / 100)
    return f"4,32 0 0 {0xFFFFF000 + 56},53 1 0 {threshold},6 0 0 2,6 0 0 0"


def _bpf_drop_and_delay(link: NetnsLink, ns: str, dev: str, delay_ms: float, loss_percent: float) -> None:
    cmd = ["ip", "netns", "exec", ns]
    run([*cmd, "tc", "qdisc", "add", "dev", dev, "clsact"])
    run([*cmd, "tc", "filter", "add", "dev", dev, "egress", "bpf", "da", "bytecode", _drop_bytecode(loss_percent)])
    tap = "h6delay"
    relay = subprocess.Popen([*cmd, sys.executable, "-c", _DELAY_RELAY, tap, str(delay_ms)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    link.relays.append(relay)
    assert relay.stdout is not None
    if relay.stdout.readline().strip() != "ready":
        raise RuntimeError(f"tap delay relay: {relay.communicate(timeout=10)[1].strip()}")
    mac = run(["ip", "-n", ns, "-br", "link", "show", "dev", dev]).stdout.split()[2]
    for key, value in (("ipv4/conf/all/rp_filter", "0"), (f"ipv4/conf/{tap}/rp_filter", "0"),
                       (f"ipv6/conf/{tap}/disable_ipv6", "1")):
        run([*cmd, "sh", "-c", f"echo {value} > /proc/sys/net/{key}"])
    run(["ip", "-n", ns, "link", "set", tap, "address", mac, "arp", "off", "up"])
    run([*cmd, "tc", "filter", "add", "dev", dev, "ingress", "protocol", "ip", "u32", "match", "u32", "0", "0",
         "action", "mirred", "egress", "redirect", "dev", tap])


@contextlib.contextmanager
def netns_link(tag: str, *, subnet: str = "10.215.0", delay_ms: float = 5.0,
               loss_percent: float = 2.0) -> Iterator[NetnsLink]:
    """Make the two namespaces and the impaired veth; skip the test (saying why) if it cannot.

    ``tag`` makes the names unique (a few characters: interface names are at most 15).
    """
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (creating them, veth pairs and qdiscs)")
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            pytest.skip(f"network namespaces unavailable here: no `{tool}` command (iproute2)")
    link = NetnsLink(f"tlsA{tag}", f"tlsB{tag}", "tlsva", "tlsvb", f"{subnet}.1", f"{subnet}.2")
    made: list[str] = []
    try:
        try:
            for ns in (link.ns_a, link.ns_b):
                run(["ip", "netns", "add", ns])
                made.append(ns)
            run(["ip", "link", "add", link.dev_a, "netns", link.ns_a, "type", "veth", "peer", "name", link.dev_b,
                 "netns", link.ns_b])
            for ns, dev, addr in ((link.ns_a, link.dev_a, link.addr_a), (link.ns_b, link.dev_b, link.addr_b)):
                run(["ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev])
                run(["ip", "-n", ns, "link", "set", "lo", "up"])
                run(["ip", "-n", ns, "link", "set", dev, "up"])
        except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
            pytest.skip(f"network namespaces unavailable here: {exc}")
        ends = ((link.ns_a, link.dev_a), (link.ns_b, link.dev_b))
        if delay_ms == 0 and loss_percent == 0:  # an unimpaired link (for timing)
            yield link
            return
        netem = [run(in_ns(ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", f"{delay_ms}ms",
                           "loss", f"{loss_percent}%"), check=False) for ns, dev in ends]
        if all(p.returncode == 0 for p in netem):
            link.impairment = f"netem delay {delay_ms} ms loss {loss_percent} % on both ends"
        else:
            for ns, dev in ends:
                run(in_ns(ns, "tc", "qdisc", "del", "dev", dev, "root"), check=False)
            try:
                for ns, dev in ends:
                    _bpf_drop_and_delay(link, ns, dev, delay_ms, loss_percent)
            except (RuntimeError, OSError, IndexError, subprocess.TimeoutExpired) as exc:
                pytest.skip(f"cannot impair the link: no netem, and the BPF drop + tap delay failed ({exc})")
            link.impairment = (f"no netem here; {loss_percent} % BPF random drop on egress + {delay_ms} ms tap "
                               "delay on ingress, both ends")
        yield link
    finally:
        for relay in link.relays:
            if relay.poll() is None:
                try:
                    relay.communicate(timeout=5)  # closing stdin stops it
                except subprocess.TimeoutExpired:
                    relay.kill()
                    relay.wait(timeout=5)
        for ns in made:
            run(["ip", "netns", "del", ns], check=False)


class Capture:
    """Every frame on ``dev`` of namespace ``ns``, both directions, while the context is open."""

    def __init__(self, ns: str, dev: str, path: Path) -> None:
        self.ns, self.dev, self.path = ns, dev, path
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> Capture:
        self.proc = subprocess.Popen(in_ns(self.ns, sys.executable, "-c", _CAPTURE, self.dev, str(self.path)),
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            raise RuntimeError(f"capture did not start: {self.proc.communicate(timeout=10)[1].strip()}")
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.proc is not None
        try:
            self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def frames(self) -> list[bytes]:
        """The captured Ethernet frames."""
        data = self.path.read_bytes()
        out, i = [], 0
        while i + 4 <= len(data):
            (n,) = struct.unpack_from("<I", data, i)
            out.append(data[i + 4:i + 4 + n])
            i += 4 + n
        return out


@dataclass(frozen=True)
class Packet:
    """An IPv4 packet of a capture: protocol (6 TCP, 17 UDP), ports, transport payload."""

    proto: int
    src: str
    dst: str
    sport: int
    dport: int
    payload: bytes


def ipv4_packets(frames: list[bytes]) -> list[Packet]:
    """Parse the IPv4 TCP and UDP packets of Ethernet frames (others are skipped)."""
    out = []
    for f in frames:
        if len(f) < 34 or f[12:14] != b"\x08\x00":
            continue
        ip = f[14:]
        ihl = (ip[0] & 0x0F) * 4
        proto = ip[9]
        total = struct.unpack_from("!H", ip, 2)[0]
        src, dst = ".".join(map(str, ip[12:16])), ".".join(map(str, ip[16:20]))
        seg = ip[ihl:total]
        if proto == 6 and len(seg) >= 20:
            off = (seg[12] >> 4) * 4
            out.append(Packet(6, src, dst, *struct.unpack_from("!HH", seg, 0), seg[off:]))
        elif proto == 17 and len(seg) >= 8:
            out.append(Packet(17, src, dst, *struct.unpack_from("!HH", seg, 0), seg[8:]))
    return out
