"""The privacy boundary in the ROS graph (issue 14): the cloud's domain carries only the cloud topics.

Before issue 14 every node of a session shared one domain, and a subscriber on it received every
plant state and input (the issue: 60 of 60 of each in a 60-step session; reproduced here on the
single-domain layout as the control). Now the proxy is the gateway between the *plant domain*
(plant, proxy, plant-side recorder; LOCALHOST, no static peer) and the *cloud domain* (the proxy's
cloud-facing node, cloud, eavesdropper, cloud-side recorder).

* :func:`test_each_context_keeps_its_own_discovery_settings` proves that rcl reads
  ``ROS_AUTOMATIC_DISCOVERY_RANGE`` and ``ROS_STATIC_PEERS`` per context, when the context is
  initialised (``rcl_init``), so one process can hold a LOCALHOST-only plant context and a cloud
  context with static peers: a context made with range ``OFF`` is invisible to a third context of
  the same domain while a LOCALHOST one is seen, and a capture on ``lo`` (AF_PACKET) shows
  discovery traffic to a static peer (127.0.0.5) only on the ports of the context that has it.
* :func:`test_a_spy_on_the_cloud_domain_sees_only_the_cloud_topics` runs spies as separate
  processes during a gateway session and during a single-domain one, and compares the two
  sessions' closed loops and attack figures.

Domains: ``MPC_PRIVACY_TEST_DOMAIN`` (plant side) and the next one (cloud side), as the test
process was given (here 155 and 156).
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.domains import domain_port_block

pytestmark = pytest.mark.ros

PLANT_DOMAIN = TEST_DOMAIN_ID
CLOUD_DOMAIN = TEST_DOMAIN_ID + 1 if TEST_DOMAIN_ID < 232 else TEST_DOMAIN_ID - 1
STEPS = 60
HORIZON = 10
#: What a node on the cloud domain may see in the graph (issue 14).
ALLOWED_TOPICS = {*topics.CLOUD_TOPICS, topics.ATTACK_ESTIMATE, "/rosout", "/parameter_events"}

#: A spy node, run as a process of its own: every topic it sees in the graph is subscribed (best
#: effort, so it matches any writer) with its type; plus /plant/state and /plant/control whatever
#: the graph says. Prints "ready", "matched TOPIC" when a subscription first matches a publisher,
#: then at the end (stop file or timeout) one JSON line.
_SPY = r"""
import importlib, json, os, sys, time
from collections import Counter
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy
domain, stop_file, timeout = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
rclpy.init(domain_id=domain)
node = Node("spy")
qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.BEST_EFFORT,
                 durability=DurabilityPolicy.VOLATILE)
received, by_type, subs, topics_seen, nodes_seen, services = Counter(), Counter(), {}, {}, set(), set()
matched = set()
def cls(t):
    pkg, _, name = t.split("/")
    return getattr(importlib.import_module(pkg + ".msg"), name)
def subscribe(topic, t):
    if (topic, t) in subs:
        return
    def cb(msg, topic=topic, t=t):
        received[topic] += 1
        by_type[t] += 1
    subs[(topic, t)] = node.create_subscription(cls(t), topic, cb, qos, raw=True)
subscribe("/plant/state", "mpc_privacy_msgs/msg/PlantState")
subscribe("/plant/control", "mpc_privacy_msgs/msg/ControlInput")
print("ready", flush=True)
end = time.monotonic() + timeout
while time.monotonic() < end and not os.path.exists(stop_file):
    rclpy.spin_once(node, timeout_sec=0.02)
    for topic, types in node.get_topic_names_and_types():
        others = [i for i in node.get_publishers_info_by_topic(topic) + node.get_subscriptions_info_by_topic(topic)
                  if i.node_name != "spy"]
        if others:  # a topic some other node has (the spy's own /plant/* subscriptions are not evidence)
            topics_seen.setdefault(topic, set()).update(types)
        for t in types:
            if "/msg/" in t:
                subscribe(topic, t)
    for name, ns in node.get_node_names_and_namespaces():
        nodes_seen.add(ns.rstrip("/") + "/" + name)
    for name, _types in node.get_service_names_and_types():
        services.add(name)
    for (topic, _t), sub in subs.items():
        if topic not in matched and sub.get_publisher_count() > 0:
            matched.add(topic)
            print("matched", topic, flush=True)
until = time.monotonic() + 0.5
while time.monotonic() < until:
    rclpy.spin_once(node, timeout_sec=0.02)
print(json.dumps({"received": received, "by_type": by_type,
                  "topics": {k: sorted(v) for k, v in topics_seen.items()},
                  "nodes": sorted(nodes_seen), "services": sorted(services)}), flush=True)
"""


class _Spy:
    """A spy process and the lines it printed (read by a thread of its own)."""

    def __init__(self, domain: int, stop_file: Path) -> None:
        self.proc = _start_spy(domain, stop_file)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.strip())

    def matched(self, topic: str) -> bool:
        return f"matched {topic}" in self.lines

    def report(self) -> dict:
        self.proc.wait(timeout=60)
        self._reader.join(timeout=10)
        assert self.proc.stderr is not None
        assert self.proc.returncode == 0, self.proc.stderr.read()[-2000:]
        return json.loads(self.lines[-1])


def _start_spy(domain: int, stop_file: Path) -> subprocess.Popen:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("ROS_STATIC_PEERS", None)
    proc = subprocess.Popen([sys.executable, "-c", _SPY, str(domain), str(stop_file), "300"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    assert line == "ready", (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


def _session_with_spies(tmp_path: Path, name: str, spy_domains: dict[str, int], **kw) -> tuple[dict, dict]:
    from mpc_privacy_attack.system.session import SessionConfig, run_session

    stop = tmp_path / f"{name}.stop"
    spies = {label: _Spy(domain, stop) for label, domain in spy_domains.items()}
    nodes: dict = {}

    def wait_for_spies(_nodes: dict) -> None:
        """Before step 0: every spy has matched the publisher it would read (a state on the plant
        domain, an instance on the cloud domain), so that it could receive the whole session."""
        want = {label: topics.QP_INSTANCE if domain == kw.get("cloud_domain_id") else topics.PLANT_STATE
                for label, domain in spy_domains.items()}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not all(spies[k].matched(t) for k, t in want.items()):
            time.sleep(0.05)
        assert all(spies[k].matched(t) for k, t in want.items()), {k: spies[k].lines for k in spies}
        time.sleep(0.5)  # and the session's writers have matched the spies' readers (the other direction)

    try:
        summary = run_session(SessionConfig(horizon=HORIZON, steps=STEPS, seed=5, domain_id=PLANT_DOMAIN,
                                            progress=False, **kw), tmp_path / name, before_start=wait_for_spies,
                              observer=lambda n: nodes.update(y=np.array(n["plant"].log.y), eig={
                                  a: e.eigenvalues.copy() for a, e in n["eavesdropper"].core.latest.items()}))
    finally:
        stop.touch()
    reports = {label: spy.report() for label, spy in spies.items()}
    summary["_nodes"] = nodes
    return summary, reports


def test_a_spy_on_the_cloud_domain_sees_only_the_cloud_topics(tmp_path):
    from mpc_privacy_attack.bag import read_session
    from mpc_privacy_attack.studies.analyze import analyze_bag
    from mpc_privacy_plant.models import load_model

    # Control (the finding, the layout before issue 14): one domain, a spy on it reads the loop.
    single, single_spy = _session_with_spies(tmp_path, "single", {"shared": PLANT_DOMAIN}, single_domain=True)
    # The gateway: a spy on the cloud domain, and (control) one on the plant domain.
    gateway, spies = _session_with_spies(tmp_path, "gateway", {"cloud": CLOUD_DOMAIN, "plant": PLANT_DOMAIN},
                                         cloud_domain_id=CLOUD_DOMAIN)
    cloud, plant, shared = spies["cloud"], spies["plant"], single_spy["shared"]
    figures = {
        "single_domain_spy_received": {t: shared["received"].get(t, 0) for t in (topics.PLANT_STATE,
                                                                               topics.PLANT_CONTROL)},
        "plant_domain_spy_received": {t: plant["received"].get(t, 0) for t in (topics.PLANT_STATE,
                                                                             topics.PLANT_CONTROL)},
        "cloud_domain_spy_received": cloud["received"], "cloud_domain_spy_by_type": cloud["by_type"],
        "cloud_domain_topics": sorted(cloud["topics"]), "cloud_domain_nodes": cloud["nodes"],
        "domains": {"plant": gateway["domain_id"], "cloud": gateway["cloud_domain_id"]},
    }
    print("boundary:", json.dumps(figures, indent=2))
    assert gateway["domain_id"] == PLANT_DOMAIN and gateway["cloud_domain_id"] == CLOUD_DOMAIN
    assert single["callback_errors"] == {} and gateway["callback_errors"] == {}
    # The spies can read the loop where it runs: they would see a leak.
    for report in (shared, plant):
        assert report["received"].get(topics.PLANT_STATE, 0) >= STEPS - 1, figures
        assert report["received"].get(topics.PLANT_CONTROL, 0) >= STEPS - 1, figures
    # On the cloud domain: only the cloud topics exist, and no state or input arrives.
    assert set(cloud["topics"]) <= ALLOWED_TOPICS, figures
    assert topics.QP_INSTANCE in cloud["topics"] and topics.QP_SOLUTION in cloud["topics"], figures
    assert cloud["received"].get(topics.QP_INSTANCE, 0) >= STEPS - 1, figures  # the spy does receive there
    for msgtype in ("mpc_privacy_msgs/msg/PlantState", "mpc_privacy_msgs/msg/ControlInput"):
        assert cloud["by_type"].get(msgtype, 0) == 0, figures
        assert not any(msgtype in types for types in cloud["topics"].values()), figures
    assert not any(t.startswith("/plant/") or t in topics.STATUS_TOPICS for t in cloud["topics"]), figures
    # The proxy's cloud-facing node has no service there: its lifecycle and parameters are on the plant domain.
    assert not [s for s in cloud["services"] if s.startswith("/proxy/")], cloud["services"]
    assert "/proxy/change_state" in plant["services"] and "/proxy/get_parameters" in plant["services"]
    assert "/plant" not in cloud["nodes"] and "/proxy" in cloud["nodes"], cloud["nodes"]

    # The loop and the attack are those of the single-domain session (same seed, same data): the closed
    # loop equals the plain one to the accuracy of test_system_session (1e-6), and the two sessions'
    # outputs and eavesdropper estimates are identical (the same key, instances and solver runs).
    for s in (single, gateway):
        assert s["steps"] == STEPS and s["fallbacks"] == 0 and s["max_abs_dy_vs_plain"] < 1e-6, s
    assert np.array_equal(single["_nodes"]["y"], gateway["_nodes"]["y"])
    assert set(single["_nodes"]["eig"]) == set(gateway["_nodes"]["eig"]) and gateway["_nodes"]["eig"]
    for attack, eig in gateway["_nodes"]["eig"].items():
        assert np.array_equal(np.sort_complex(eig), np.sort_complex(single["_nodes"]["eig"][attack])), attack
    assert gateway["attack"]["eig_rel_error"] == single["attack"]["eig_rel_error"]

    # Recording: the cloud-side bag holds exactly the cloud's traffic, the plant-side bag the loop.
    bag = tmp_path / "gateway" / "bag"
    cloud_bag, plant_bag = read_session(bag / "cloud"), read_session(bag / "plant")
    assert set(cloud_bag.counts) <= {*topics.CLOUD_TOPICS, topics.ATTACK_ESTIMATE}
    assert cloud_bag.counts[topics.QP_INSTANCE] == STEPS and cloud_bag.counts[topics.QP_SOLUTION] == STEPS
    assert plant_bag.counts == {topics.PLANT_STATE: STEPS, topics.PLANT_CONTROL: STEPS}
    # The analysis of the cloud-side bag alone reproduces the live eavesdropper; with the plant-side bag
    # it adds the recorded loop (the truth) and the same attack figures.
    model = load_model()
    alone = analyze_bag(bag / "cloud", tmp_path / "a_cloud", figures=False)
    both = analyze_bag([bag / "cloud", bag / "plant"], tmp_path / "a_both", truth=model, figures=False)
    assert alone["live_comparison"]["matches_live"] and both["live_comparison"]["matches_live"]
    assert "rmse" not in alone and both["rmse"] == pytest.approx(gateway["rmse"], rel=1e-12)
    assert {k: v["eig_est"] for k, v in alone["attacks"].items()} == {k: v["eig_est"] for k, v in
                                                                      both["attacks"].items()}
    assert alone["truth_source"] == "none" and both["truth_source"] == "plant-side bag + model"
    # The command line takes both bags too (the cloud host's and the plant host's).
    from mpc_privacy_attack.system.cli import main as cli_main

    assert cli_main(["analyze", str(bag / "cloud"), str(bag / "plant"), "--out", str(tmp_path / "a_cli")]) == 0
    assert json.loads((tmp_path / "a_cli" / "report.json").read_text())["bags"]["plant_side"] == [str(bag / "plant")]


def _lo_sniffer(seen: list[tuple[str, int]], halt: threading.Event) -> threading.Thread:
    """Record (destination address, destination port) of every IPv4 UDP packet on ``lo`` until ``halt``."""
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))  # ETH_P_ALL
    sock.bind(("lo", 0))
    sock.settimeout(0.1)

    def run() -> None:
        with sock:
            while not halt.is_set():
                try:
                    frame = sock.recv(65535)
                except TimeoutError:
                    continue
                ip = frame[14:]
                if len(ip) < 28 or ip[0] >> 4 != 4 or ip[9] != 17:  # IPv4, UDP
                    continue
                ihl = (ip[0] & 0x0F) * 4
                seen.append((socket.inet_ntoa(ip[16:20]), struct.unpack("!H", ip[ihl + 2:ihl + 4])[0]))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_each_context_keeps_its_own_discovery_settings():
    import rclpy
    from rclpy.node import Node

    from mpc_privacy_cloud.ros.domains import init_context, plant_context

    # 1. The range: an OFF context and a LOCALHOST context on one domain, seen from a third one.
    hidden = init_context(PLANT_DOMAIN, discovery_range="OFF")
    shown = plant_context(PLANT_DOMAIN)
    probe = plant_context(PLANT_DOMAIN)
    made = [Node("hidden_by_off", context=hidden), Node("shown_localhost", context=shown),
            Node("probe", context=probe)]
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and "shown_localhost" not in made[2].get_node_names():
            time.sleep(0.1)
        time.sleep(1.0)  # as long again for the OFF one, had it been discoverable
        names = made[2].get_node_names()
        assert "shown_localhost" in names and "hidden_by_off" not in names, names
    finally:
        for node in made:
            node.destroy_node()
        for ctx in (hidden, shown, probe):
            rclpy.shutdown(context=ctx)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"  # restored after each context

    # 2. The static peers: only the context made with one sends discovery to it.
    if os.geteuid() != 0:
        pytest.skip("capturing on lo needs root (AF_PACKET)")
    seen: list[tuple[str, int]] = []
    halt = threading.Event()
    sniffer = _lo_sniffer(seen, halt)
    with_peer = init_context(CLOUD_DOMAIN, discovery_range="LOCALHOST", static_peers="127.0.0.5")
    without = plant_context(PLANT_DOMAIN)
    nodes = [Node("with_peer", context=with_peer), Node("without_peer", context=without)]
    try:
        time.sleep(3.0)
    finally:
        halt.set()
        sniffer.join()
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=with_peer)
        rclpy.shutdown(context=without)
    to_peer = Counter((p - 7400) // 250 for a, p in seen if a == "127.0.0.5")
    cloud_block, plant_block = domain_port_block(CLOUD_DOMAIN), domain_port_block(PLANT_DOMAIN)
    print("packets to the static peer 127.0.0.5 by domain:", dict(to_peer),
          "; to 127.0.0.1 in the plant block:", sum(1 for a, p in seen if a == "127.0.0.1" and p in plant_block))
    assert sum(1 for a, p in seen if a == "127.0.0.5" and p in cloud_block) > 0, to_peer
    assert sum(1 for a, p in seen if a == "127.0.0.5" and p in plant_block) == 0, to_peer
    assert "ROS_STATIC_PEERS" not in os.environ or os.environ["ROS_STATIC_PEERS"] != "127.0.0.5"


_PACKAGES = {"cloud": "mpc_privacy_cloud", "proxy": "mpc_privacy_plant", "plant": "mpc_privacy_plant",
             "eavesdropper": "mpc_privacy_attack", "recorder": "mpc_privacy_attack"}


def _start_process(exe: str, log: Path, env: dict[str, str], *overrides: str) -> subprocess.Popen:
    """``exe`` from its installed location with its package's YAML file, ``-p`` overrides and ``env``."""
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    pkg = _PACKAGES[exe]
    cmd = [str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe), "--ros-args",
           "--params-file", str(Path(get_package_share_directory(pkg)) / "config" / f"{exe}.yaml")]
    for o in overrides:
        cmd += ["-p", o]
    with log.open("wb") as out:
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


@pytest.mark.slow
def test_the_proxy_executable_is_the_gateway(tmp_path):
    """The executables as on the two hosts of plant_host/cloud_host.launch.py, on one host: the proxy
    takes its plant domain from ``plant_domain_id`` (its environment says the cloud domain and names a
    static peer, both ignored on the plant side), its cloud side from ``cloud_domain_id``; its
    lifecycle services answer on the plant domain only; a spy node on the cloud domain finds no plant
    topic, no status topic and no proxy service; the two recorders' bags together are the session."""
    import rclpy
    from lifecycle_msgs.srv import GetState
    from process_helpers import stop_process
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from mpc_privacy_attack.bag import read_session
    from mpc_privacy_attack.studies.analyze import analyze_bag
    from mpc_privacy_cloud.ros.domains import plant_context

    K, bag = 30, tmp_path / "bag"
    base = {k: v for k, v in os.environ.items() if k not in ("ROS_STATIC_PEERS",)}
    plant_env = dict(base, ROS_DOMAIN_ID=str(PLANT_DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    cloud_env = dict(base, ROS_DOMAIN_ID=str(CLOUD_DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    # The proxy's own environment points at the cloud domain and a (loopback) static peer: the plant side
    # must come from plant_domain_id and stay LOCALHOST without peers anyway.
    proxy_env = dict(cloud_env, ROS_STATIC_PEERS="127.0.0.5")
    specs = {
        "cloud": (cloud_env, []), "eavesdropper": (cloud_env, []),
        "recorder_cloud": (cloud_env, [f"bag_path:={bag}", "side:=cloud"]),
        "proxy": (proxy_env, ["horizon:=5", f"plant_domain_id:={PLANT_DOMAIN}", f"cloud_domain_id:={CLOUD_DOMAIN}"]),
        "recorder_plant": (plant_env, [f"bag_path:={bag}", "side:=plant"]),
        "plant": (plant_env, [f"steps:={K}", "wait_for_recorder:=true"]),
    }
    logs = {name: tmp_path / f"{name}.log" for name in specs}
    procs: dict[str, subprocess.Popen] = {}
    codes: dict[str, int] = {}
    contexts = {"plant": plant_context(PLANT_DOMAIN), "cloud": plant_context(CLOUD_DOMAIN)}
    spies = {side: Node("spy", context=ctx) for side, ctx in contexts.items()}
    try:
        for name, (env, overrides) in specs.items():
            procs[name] = _start_process(name.split("_")[0], logs[name], env, *overrides)
        # Lifecycle: /proxy/get_state answers on the plant domain ("active" once autostart is done).
        client = spies["plant"].create_client(GetState, "/proxy/get_state")
        executor = SingleThreadedExecutor(context=contexts["plant"])
        deadline, state = time.monotonic() + 60, ""
        while time.monotonic() < deadline and state != "active":
            if client.wait_for_service(timeout_sec=0.5):
                future = client.call_async(GetState.Request())
                rclpy.spin_until_future_complete(spies["plant"], future, executor=executor, timeout_sec=5)
                state = future.result().current_state.label if future.result() else ""
        assert state == "active", logs["proxy"].read_text(errors="replace")[-3000:]
        codes["plant"] = procs["plant"].wait(timeout=120)
        cloud_topics = {t for t, _ in spies["cloud"].get_topic_names_and_types()}
        cloud_services = {s for s, _ in spies["cloud"].get_service_names_and_types()}
        plant_services = {s for s, _ in spies["plant"].get_service_names_and_types()}
        time.sleep(0.5)  # the recorders take the last messages
        for name in ("eavesdropper", "cloud", "proxy", "recorder_plant", "recorder_cloud"):
            codes[name] = stop_process(procs[name])
    finally:
        for proc in procs.values():
            stop_process(proc)
        for side, node in spies.items():
            node.destroy_node()
            rclpy.shutdown(context=contexts[side])
    text = {name: path.read_text(errors="replace") for name, path in logs.items()}
    print("gateway processes:", json.dumps({"cloud_domain_topics": sorted(cloud_topics),
                                            "cloud_domain_proxy_services": sorted(s for s in cloud_services
                                                                                  if s.startswith("/proxy/")),
                                            "exit_codes": codes}, indent=2))
    assert codes == dict.fromkeys(codes, 0), (codes, {n: t[-1500:] for n, t in text.items()})
    for name, log in text.items():
        assert "Traceback" not in log and "[ERROR]" not in log, (name, log[-3000:])
    assert f"gateway: plant domain {PLANT_DOMAIN} (this host only), cloud domain {CLOUD_DOMAIN}" in text["proxy"]
    assert f"plant finished {K} steps (0 held inputs)" in text["plant"], text["plant"]
    assert "/proxy/change_state" in plant_services and not any(s.startswith("/proxy/") for s in cloud_services)
    assert cloud_topics <= ALLOWED_TOPICS and topics.QP_INSTANCE in cloud_topics, cloud_topics
    data = read_session(bag)  # both sides, merged
    assert [s["step"] for s in data.states] == list(range(K)) and [u["step"] for u in data.inputs] == list(range(K))
    assert data.counts[topics.QP_INSTANCE] == K and data.counts[topics.QP_SOLUTION] == K
    assert set(read_session(bag / "cloud").counts) <= {*topics.CLOUD_TOPICS, topics.ATTACK_ESTIMATE}
    report = analyze_bag(bag, tmp_path / "analysis", figures=False)
    assert report["truth_source"] == "plant-side bag" and report["instances"] == K


def test_the_bench_reports_the_gateway_cost(tmp_path):
    """The bench section ``gateway``: one domain and two domains, same sessions, side by side (issue 14)."""
    from dataclasses import replace

    from mpc_privacy_attack.studies.bench import BenchConfig, format_table, run_bench

    results = run_bench(tmp_path / "b.json", config=replace(BenchConfig.quick(), sections=("gateway",)),
                        log=lambda _msg: None, domain_id=PLANT_DOMAIN)
    assert results["errors"] == {}, results["errors"]
    sec = results["gateway"]
    print("gateway bench (quick):", json.dumps({k: sec[k] for k in ("one_domain", "two_domains",
                                                                     "added_ms_per_step")}))
    for layout in ("one_domain", "two_domains"):
        assert len(sec["runs"][layout]) == sec["rounds"]
        assert all(r["steps"] == sec["steps"] and r["fallbacks"] == 0 for r in sec["runs"][layout]), sec
        assert sec[layout]["n"] == sec["rounds"] * sec["steps"] and sec[layout]["median"] > 0
    assert sec["added_ms_per_step"] == pytest.approx(sec["two_domains"]["median"] - sec["one_domain"]["median"])
    assert "The two-domain gateway" in format_table(results) and "added median ms/step" in format_table(results)
