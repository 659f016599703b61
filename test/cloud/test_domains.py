"""Which DDS domain a command uses (issue 12): ``--domain-id``, else ``ROS_DOMAIN_ID``, else a free one.

The picker (:mod:`mpc_privacy_cloud.ros.domains`) must skip a domain on which a participant of this host
runs, must never give two concurrent pickers the same domain, and two ``mpc-privacy session`` runs
started at once without a domain must never see each other's messages.
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_cloud.ros import domains
from mpc_privacy_cloud.ros.domains import (
    FREE_DOMAINS_ENV,
    LOCK_DIR_ENV,
    DomainError,
    candidate_domains,
    claim_domain,
    domain_in_use,
    domain_port_block,
    pick_free_domain,
    release_domain,
    resolve_domain_id,
)


class _InOrder(random.Random):
    """An "rng" that keeps the candidates in the given order (so a test decides which is tried first)."""

    def shuffle(self, x: list) -> None:  # type: ignore[override]
        return None


@pytest.fixture
def lock_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A lock directory and claim table of this test's own: claims made here do not reach the host's
    pickers, and this process's own claim (conftest's, on the test domain) does not hide a domain
    from the port check (the real claim stays held in the table set aside)."""
    path = tmp_path / "locks"
    monkeypatch.setenv(LOCK_DIR_ENV, str(path))
    monkeypatch.setattr(domains, "_HELD", {})
    monkeypatch.setattr(domains, "_PROCESS_DOMAIN", [])
    yield path
    for d in list(domains.held_domains()):
        release_domain(d)


def _free_others(count: int, *, at_least: int | None = None) -> list[int]:
    """Up to ``count`` (at least ``at_least``, default all) candidate domains other than this
    process's, with no participant on them now."""
    others = [d for d in candidate_domains() if d != TEST_DOMAIN_ID and not domain_in_use(d)]
    need = count if at_least is None else at_least
    if len(others) < need:
        pytest.skip(f"needs {need} free candidate domains besides {TEST_DOMAIN_ID}, found {others}")
    return others[:count]


def test_resolve_takes_the_flag_then_the_environment_then_a_free_domain(lock_dir: Path) -> None:
    assert resolve_domain_id(7, env={"ROS_DOMAIN_ID": "9"}) == 7
    assert resolve_domain_id(None, env={"ROS_DOMAIN_ID": " 9 "}) == 9
    assert resolve_domain_id(0, env={}) == 0
    with pytest.raises(DomainError, match="0–232"):
        resolve_domain_id(233)
    with pytest.raises(DomainError, match="integer"):
        resolve_domain_id(None, env={"ROS_DOMAIN_ID": "forty"})
    with pytest.raises(DomainError, match="0–232"):
        resolve_domain_id(None, env={"ROS_DOMAIN_ID": "-1"})


def test_candidate_list_from_the_environment() -> None:
    assert candidate_domains({FREE_DOMAINS_ENV: "60-62, 75"}) == [60, 61, 62, 75]
    assert candidate_domains({}) == list(range(1, 101))
    with pytest.raises(DomainError):
        candidate_domains({FREE_DOMAINS_ENV: "sixty"})


def test_port_block_holds_the_rtps_well_known_ports() -> None:
    # RTPS 9.6.2.3 / Fast DDS PortParameters: PB 7400, DG 250, PG 2, d0 0, d1 10, d2 1, d3 11
    for d, participants in ((0, 120), (26, 120), (100, 120), (232, 61)):
        block = domain_port_block(d)
        assert 7400 + 250 * d in block and 7400 + 250 * d + 1 in block  # multicast: metatraffic, user
        for i in range(participants):
            assert 7400 + 250 * d + 10 + 2 * i in block and 7400 + 250 * d + 11 + 2 * i in block
        assert block.stop - 1 <= 65535
    assert set(domain_port_block(5)).isdisjoint(domain_port_block(6))


def test_a_bound_port_of_the_block_marks_the_domain_in_use(lock_dir: Path) -> None:
    d, e = _free_others(2)
    assert not domain_in_use(d)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 7400 + 250 * d + 10 + 2 * 3))  # participant 3's discovery port
        assert domain_in_use(d)
        assert pick_free_domain([d, e], rng=_InOrder()) == e  # d is tried first and found busy
    assert not domain_in_use(d)


def test_a_claimed_domain_is_skipped_without_any_port_bound(lock_dir: Path) -> None:
    d, e = _free_others(2)
    assert claim_domain(d)
    assert not claim_domain(d)  # one claim per domain, also within a process
    assert not domain_in_use(d)  # nothing bound yet: only the claim keeps the next picker away
    assert pick_free_domain([d, e], rng=_InOrder()) == e
    release_domain(d)
    assert pick_free_domain([d], rng=_InOrder()) == d


def _spawn(code: str, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _wait_for_line(proc: subprocess.Popen[str], text: str, timeout: float) -> list[str]:
    """Read ``proc``'s output (on a thread, so nothing here blocks) until a line equal to ``text``.

    Other lines (Fast DDS logs to stdout, e.g. a shared-memory port warning) are kept and returned;
    raises AssertionError with them when ``text`` does not come within ``timeout`` seconds.
    """
    import queue
    import threading

    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.1)
        except queue.Empty:
            if proc.poll() is not None and lines.empty():
                break
            continue
        seen.append(line)
        if line.strip() == text:
            return seen
    raise AssertionError(f"no line {text!r} within {timeout} s; output: {''.join(seen)[-2000:]}")


def _stop(proc: subprocess.Popen[str]) -> None:
    """End a child of this test: close its stdin (it exits by itself), else kill it."""
    try:
        if proc.stdin is not None:
            proc.stdin.close()
        proc.wait(timeout=20)
    except (subprocess.TimeoutExpired, OSError):
        proc.kill()
        proc.wait(timeout=10)


@pytest.mark.ros
def test_picker_skips_a_domain_with_a_running_participant(lock_dir: Path) -> None:
    """A ROS 2 node on this process's test domain (a real Fast DDS participant in another process):
    its domain counts as in use and is never picked, although nobody holds its lock here."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(TEST_DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    node = _spawn("import sys, rclpy\nrclpy.init()\nn = rclpy.create_node('domain_probe')\n"
                  "print('up', flush=True)\nsys.stdin.read()\nn.destroy_node()\nrclpy.shutdown()\n", env)
    try:
        _wait_for_line(node, "up", timeout=60.0)
        deadline = time.monotonic() + 10.0
        while not domain_in_use(TEST_DOMAIN_ID) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert domain_in_use(TEST_DOMAIN_ID), "the participant's ports were not seen in /proc/net/udp*"
        others = _free_others(1)
        picked = pick_free_domain([TEST_DOMAIN_ID, *others], rng=_InOrder())  # the busy one is tried first
        assert picked == others[0]
        assert TEST_DOMAIN_ID not in domains.held_domains()  # claimed, found busy, released again
        with pytest.raises(DomainError, match="no free DDS domain"):
            pick_free_domain([TEST_DOMAIN_ID])
    finally:
        _stop(node)


_PICKER = """
import os, random, sys, time
from mpc_privacy_cloud.ros.domains import pick_free_domain

class InOrder(random.Random):
    def shuffle(self, x):
        return None

go = sys.argv[1]
while not os.path.exists(go):  # start together: every picker tries the same first candidate at once
    time.sleep(0.0005)
print(pick_free_domain([int(a) for a in sys.argv[2:]], rng=InOrder()), flush=True)
sys.stdin.read()  # hold the claim until the test has seen every answer
"""


def test_concurrent_pickers_get_different_domains(lock_dir: Path, tmp_path: Path) -> None:
    candidates = _free_others(3, at_least=2)  # as many pickers as candidates: each must get a different one
    go = tmp_path / "go"
    env = dict(os.environ)
    procs = [subprocess.Popen([sys.executable, "-c", _PICKER, str(go), *map(str, candidates)], env=env,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in candidates]
    try:
        time.sleep(1.0)  # every picker imported and waiting
        go.touch()
        picked = []
        for p in procs:
            assert p.stdout is not None
            line = p.stdout.readline().strip()
            assert line, p.stderr.read() if p.stderr else ""
            picked.append(int(line))
        assert sorted(picked) == sorted(candidates)  # all different although all tried the same first
        # while they hold their claims, this process finds none of those domains free
        with pytest.raises(DomainError):
            pick_free_domain(candidates)
    finally:
        for p in procs:
            _stop(p)
    # claims end with their processes
    assert pick_free_domain(candidates[:1]) == candidates[0]


def test_resolve_reuses_the_domain_it_picked_for_this_process(lock_dir: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    monkeypatch.setenv(FREE_DOMAINS_ENV, ",".join(map(str, _free_others(2))))
    first = resolve_domain_id()
    assert first in domains.held_domains()
    assert resolve_domain_id() == first
    release_domain(first)
    assert first not in domains.held_domains()


def _bag_sizes(bag: Path) -> dict[str, set[tuple[int, int]]]:
    """(key_id, size) of every structure (n_vars) and instance (len f) message in a bag, undecoded by
    the session reader (which would leave foreign sizes out)."""
    from rosbags.highlevel import AnyReader

    out: dict[str, set[tuple[int, int]]] = {"structure": set(), "instance": set()}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages(connections=reader.connections):
            if conn.topic == "/cloud/qp_structure":
                msg = reader.deserialize(raw, conn.msgtype)
                out["structure"].add((int(msg.key_id), int(msg.n_vars)))
            elif conn.topic == "/cloud/qp_instance":
                msg = reader.deserialize(raw, conn.msgtype)
                out["instance"].add((int(msg.key_id), len(msg.f)))
    return out


@pytest.mark.ros
@pytest.mark.slow
def test_two_sessions_started_at_once_without_a_domain_never_meet(tmp_path: Path) -> None:
    """Two ``mpc-privacy session`` runs at once, no ``--domain-id``, no ``ROS_DOMAIN_ID``: each picks a
    free domain of its own; each bag holds only its own structure size (N·m) and key, no fallback."""
    from mpc_privacy_plant.models import load_model

    if len([d for d in candidate_domains() if d != TEST_DOMAIN_ID]) < 2:
        pytest.skip("needs two candidate domains besides this process's")
    m = load_model().m
    cli = Path(sys.prefix) / "bin" / "mpc-privacy"
    env = {k: v for k, v in os.environ.items() if k not in ("ROS_DOMAIN_ID", "MPC_PRIVACY_TEST_DOMAIN")}
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    horizons = {"a": 5, "b": 8}
    procs = {name: subprocess.Popen([str(cli), "session", "--horizon", str(N), "--steps", "40", "--seed", str(N),
                                     "--out", str(tmp_path / name)], env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, N in horizons.items()}
    outs = {name: p.communicate(timeout=600) for name, p in procs.items()}
    for name, p in procs.items():
        assert p.returncode == 0, outs[name][1][-3000:]
    summaries = {name: json.loads((tmp_path / name / "summary.json").read_text()) for name in horizons}
    assert summaries["a"]["domain_id"] != summaries["b"]["domain_id"]
    assert TEST_DOMAIN_ID not in {s["domain_id"] for s in summaries.values()}  # claimed by this test run
    keys: dict[str, set[int]] = {}
    for name, N in horizons.items():
        s = summaries[name]
        assert s["steps"] == 40 and s["fallbacks"] == 0 and s["faults"]["cloud_rejected_messages"] == 0
        assert s["callback_errors"] == {}
        sizes = _bag_sizes(tmp_path / name / "bag" / "cloud")
        assert {n for _, n in sizes["structure"]} == {N * m}, sizes["structure"]
        assert {n for _, n in sizes["instance"]} == {N * m}
        keys[name] = {k for k, _ in sizes["structure"] | sizes["instance"]}
    if 0 not in keys["a"] | keys["b"]:  # key identifiers, where the proxy issues them
        assert keys["a"].isdisjoint(keys["b"])


def test_the_test_domain_is_claimed_for_the_whole_run() -> None:
    """conftest claims this pytest process's domain: a second test run (another process) picking a free
    domain cannot get it, so two `make test` runs on one host never share a domain."""
    if TEST_DOMAIN_ID not in domains.held_domains():
        pytest.skip(f"domain {TEST_DOMAIN_ID} is pinned and claimed by another process")
    code = ("import sys\nfrom mpc_privacy_cloud.ros.domains import DomainError, pick_free_domain\n"
            f"try:\n    print(pick_free_domain([{TEST_DOMAIN_ID}]))\nexcept DomainError:\n    print('refused')\n")
    env = {k: v for k, v in os.environ.items() if k != LOCK_DIR_ENV}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "refused", out.stderr


@pytest.mark.parametrize("command", ["session", "figures", "bench"])
def test_every_command_that_starts_nodes_takes_domain_id(command: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from mpc_privacy_attack.system.cli import build_parser, main

    args = build_parser().parse_args([command, "--out", str(tmp_path / "o"), "--domain-id", "46"])
    assert args.domain_id == 46
    assert build_parser().parse_args([command, "--out", str(tmp_path / "o")]).domain_id is None
    # an id outside 0–232 is refused before any node starts: one line, exit 2, no traceback
    assert main([command, "--out", str(tmp_path / "o"), "--domain-id", "300"]) == 2
    err = capsys.readouterr().err
    assert "0–232" in err and "Traceback" not in err


def test_no_command_or_script_hard_codes_a_domain() -> None:
    """The Makefile and CI leave the domain to the caller or the picker; the bench and the figures
    have no domain table of their own (issue 12: DOMAIN_IDS 60–69, domain_base 76, 42, 77)."""
    import inspect
    import re

    import mpc_privacy_attack.studies.bench as bench
    from mpc_privacy_attack.studies.figures import run_figures

    root = Path(__file__).resolve().parents[2]
    for script in ("Makefile", ".ci/run"):
        text = (root / script).read_text()
        assert not re.search(r"^\s*(export\s+)?ROS_DOMAIN_ID\s*[:?]?=", text, re.M), script
        assert not re.search(r"ROS_DOMAIN_ID:-", text), script
        assert "ROS_AUTOMATIC_DISCOVERY_RANGE" in text  # the network rule stays
    assert not hasattr(bench, "DOMAIN_IDS")
    assert "domain_base" not in inspect.signature(run_figures).parameters
    assert "domain_id" in inspect.signature(run_figures).parameters
    assert "domain_id" in inspect.signature(bench.run_bench).parameters
