"""Every key has a public random identifier, and sessions on one DDS domain never disturb each other
(issue 12: "Sessions that disturb each other, and a key identity that repeats").

The defects: a second session's structure replaced the first one's at its cloud (which then
answered every instance with INVALID_INPUT), and the key epoch restarted at 0 after the proxy's
cleanup → configure, so one bag held two keys under one label. The fix: every key epoch gets a
64-bit identifier from OS entropy (``secrets``, never from the key seed) that travels in the
structure, the instance and the solution; the cloud keeps structures by identifier; the proxy
ignores answers for identifiers it did not issue and publishes its structure (and the instance)
again when the cloud reports a mismatch for its own key.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_cloud.service import NO_STRUCTURE, CloudService
from mpc_privacy_plant.mechanisms import epochs
from mpc_privacy_plant.models import PlantModel, load_model
from mpc_privacy_plant.plant_sim import PlantSimulator
from mpc_privacy_plant.proxy_core import (
    FOREIGN_KEY,
    KEY_MISMATCH,
    SCREEN_DECIDE,
    SCREEN_IGNORE,
    SCREEN_RESEND,
    SOURCE_MPC,
    UNEXPECTED,
    ProxyCore,
)

X = np.array([0.5, -0.3, 0.2, 0.1])  # a state of the quadruple tank inside its bounds


@pytest.fixture(scope="module")
def model() -> PlantModel:
    return load_model()


def _solve(service: CloudService, inst) -> object:
    """The cloud's answer to a cloud-visible instance (dense or separate form)."""
    if hasattr(inst, "x_tilde"):
        return service.solve(inst.index, inst.epoch, None, None, inst.x_tilde, key_id=inst.key_id)
    return service.solve(inst.index, inst.epoch, inst.f, inst.e, inst.x0, key_id=inst.key_id)


def _adopt(service: CloudService, structure, N: int) -> None:
    if hasattr(structure, "M"):  # a separate-form handshake
        service.set_handshake(structure, N)
    else:
        service.set_structure(structure.epoch, structure.H, structure.G, F=structure.F, W=structure.W,
                              O=structure.O, key_id=structure.key_id)


# -- (a) the identifier --------------------------------------------------------------------------


@pytest.mark.parametrize("mechanism", ["affine_permuted_rekeyed", "separate_rekeyed"])
def test_every_key_epoch_has_its_own_nonzero_64_bit_identifier(model, mechanism):
    proxy = ProxyCore(model, 5, mechanism, rekey_every=1, seed=4)
    ids = []
    for k in range(12):
        structure, instance = proxy.request(k, X)
        if structure is None:  # the first epoch's structure is the initial one
            structure = proxy.current_structure()
        assert structure.key_id == instance.key_id == proxy.key_id  # one label for structure and instance
        ids.append(instance.key_id)
    assert len(set(ids)) == 12  # a fresh identifier per epoch (rekeyed every instance)
    assert all(0 < i < 2**64 for i in ids)
    assert all(proxy.owns(i) for i in ids)
    assert [proxy.mechanism.key_id_of(k) for k in range(12)] == ids


def test_the_identifier_comes_from_os_entropy_not_from_the_seed(model, monkeypatch):
    a = ProxyCore(model, 5, "affine_permuted", seed=7)
    b = ProxyCore(model, 5, "affine_permuted", seed=7)
    # The same seed gives the same key (reproducible experiments) ...
    assert np.array_equal(a.current_structure().H, b.current_structure().H)
    # ... but never the same identifier: it is drawn from OS entropy for every key.
    assert a.key_id != b.key_id
    assert not a.owns(b.key_id) and not b.owns(a.key_id)
    # The draw is secrets.randbits(64), and 0 ("none given" on the wire) is never issued.
    draws = iter([0, 12345, 67890])
    monkeypatch.setattr(epochs.secrets, "randbits", lambda bits: next(draws) if bits == 64 else None)
    c = ProxyCore(model, 5, "affine_permuted_rekeyed", rekey_every=1, seed=7)
    assert c.key_id == 12345
    c.request(0, X)
    c.request(1, X)  # rekeys
    assert c.key_id == 67890


def test_the_identifier_travels_in_every_message(model):
    from mpc_privacy_cloud.ros.msg_convert import (
        answer_to_msg,
        handshake_from_msg,
        handshake_to_msg,
        instance_from_msg,
        instance_to_msg,
        structure_from_msg,
        structure_to_msg,
    )

    dense = ProxyCore(model, 5, "affine_permuted", seed=1)
    structure, instance = dense.request(0, X)
    structure = structure or dense.current_structure()
    s_msg, i_msg = structure_to_msg(structure), instance_to_msg(instance)
    assert s_msg.key_id == i_msg.key_id == dense.key_id
    back = structure_from_msg(s_msg)
    assert back.key_id == dense.key_id and np.array_equal(back.H, structure.H)
    assert instance_from_msg(i_msg).key_id == dense.key_id
    cloud = CloudService()
    cloud.adopt(back)
    answer = _solve(cloud, instance)
    assert answer.ok and answer.key_id == dense.key_id
    assert answer_to_msg(answer).key_id == dense.key_id

    separate = ProxyCore(model, 5, "separate", seed=1)
    hs, inst = separate.request(0, X)
    hs = hs or separate.current_structure()
    hs_back = handshake_from_msg(handshake_to_msg(hs))
    assert hs_back.key_id == hs.key_id == separate.key_id and hs_back.horizon == 5
    assert instance_to_msg(inst).key_id == separate.key_id


# -- (b) the cloud keeps structures by identifier ------------------------------------------------


def test_cloud_keeps_two_structures_and_routes_each_instance_by_its_key(model):
    """The issue's case: a 40-variable and a 100-variable structure on one cloud, instances of the
    same number k from both proxies; each is solved with its own structure."""
    a = ProxyCore(model, 20, "affine_permuted", seed=3)
    b = ProxyCore(model, 50, "affine_permuted", seed=3)
    shared = CloudService()
    lone = {a.key_id: CloudService(), b.key_id: CloudService()}
    for proxy, N in ((a, 20), (b, 50)):
        _adopt(shared, proxy.current_structure(), N)
        _adopt(lone[proxy.key_id], proxy.current_structure(), N)
    assert sorted(shared.held_keys) == sorted([a.key_id, b.key_id])
    for k in range(3):
        for proxy, nv in ((a, 40), (b, 100)):
            _, inst = proxy.request(k, X)
            got, ref = _solve(shared, inst), _solve(lone[proxy.key_id], inst)
            assert got.ok, got.message
            assert got.key_id == proxy.key_id and got.instance == k and got.zeta.size == nv
            # Same structure, same data, same solver settings: the shared cloud's answer is the
            # lone cloud's (both are the solver's deterministic output for identical input).
            assert np.array_equal(got.zeta, ref.zeta)
            assert proxy.answer(k, got.zeta, duals=got.duals).source == SOURCE_MPC
    # An instance of a key the cloud never got: NO_STRUCTURE, with the identifier echoed.
    c = ProxyCore(model, 20, "affine_permuted", seed=3)
    _, inst = c.request(0, X)
    missing = _solve(shared, inst)
    assert missing.status == NO_STRUCTURE and missing.key_id == c.key_id
    assert f"epoch {inst.epoch}" in missing.message and missing.zeta.size == 0


def test_cloud_forgets_the_least_recently_used_key_first(model):
    proxies = [ProxyCore(model, 5, "affine_permuted", seed=s) for s in range(3)]
    cloud = CloudService(keep_keys=2)
    _adopt(cloud, proxies[0].current_structure(), 5)
    _adopt(cloud, proxies[1].current_structure(), 5)
    _, inst0 = proxies[0].request(0, X)
    assert _solve(cloud, inst0).ok  # key 0 used: now the most recent
    _adopt(cloud, proxies[2].current_structure(), 5)  # evicts key 1, the least recently used
    assert cloud.held_keys == [proxies[0].key_id, proxies[2].key_id] and cloud.evicted == 1
    _, inst1 = proxies[1].request(0, X)
    assert _solve(cloud, inst1).status == NO_STRUCTURE
    _adopt(cloud, proxies[1].current_structure(), 5)  # what the proxy does on NO_STRUCTURE
    assert _solve(cloud, inst1).ok


def test_one_cloud_serves_a_dense_and_a_separate_form_proxy(model):
    dense = ProxyCore(model, 5, "affine_permuted", seed=2)
    separate = ProxyCore(model, 5, "separate", seed=2)
    cloud = CloudService()
    _adopt(cloud, dense.current_structure(), 5)
    _adopt(cloud, separate.current_structure(), 5)
    assert cloud.is_separate(separate.key_id) and not cloud.is_separate(dense.key_id)
    for proxy in (dense, separate):
        _, inst = proxy.request(0, X)
        answer = _solve(cloud, inst)
        assert answer.ok and answer.key_id == proxy.key_id
        states = answer.states if answer.states.size else None
        assert proxy.answer(0, answer.zeta, states=states, duals=answer.duals).source == SOURCE_MPC


# -- the proxy: the key check comes before the step check ----------------------------------------


def test_proxy_ignores_answers_for_keys_it_did_not_issue(model):
    a = ProxyCore(model, 5, "affine_permuted", seed=9)
    b = ProxyCore(model, 5, "affine_permuted", seed=9)  # same key (seed), other identifier
    cloud = CloudService()
    _adopt(cloud, a.current_structure(), 5)
    _adopt(cloud, b.current_structure(), 5)
    _, ia = a.request(0, X)
    _, ib = b.request(0, 0.5 * X)  # both at step 0: the instance numbers collide
    answer_b = _solve(cloud, ib)
    assert answer_b.ok
    # b's answer for instance 0 reaches a, which awaits instance 0: ignored on its key alone.
    screening = a.screen(0, answer_b.key_id, awaited=True)
    assert screening.action == SCREEN_IGNORE and screening.reason == FOREIGN_KEY
    assert a.counters.rejections[FOREIGN_KEY] == 1 and sum(a.counters.decisions.values()) == 0
    answer_a = _solve(cloud, ia)
    assert a.screen(0, answer_a.key_id, awaited=True).action == SCREEN_DECIDE
    assert a.answer(0, answer_a.zeta, duals=answer_a.duals).source == SOURCE_MPC
    # A second answer of a's own key for the same instance (a second cloud): not awaited any more.
    assert a.screen(0, answer_a.key_id, awaited=False).reason == UNEXPECTED
    assert a.counters.decisions == {SOURCE_MPC: 1}  # nothing above fell back


def test_proxy_republishes_on_a_mismatch_of_its_own_key(model):
    proxy = ProxyCore(model, 5, "affine_permuted_rekeyed", rekey_every=1, seed=5)
    proxy.request(0, X)
    _, inst = proxy.request(1, X)
    assert proxy.screen(1, proxy.mechanism.key_id_of(0), awaited=True).reason == KEY_MISMATCH
    first = proxy.screen(1, inst.key_id, awaited=True, mismatch=True)
    assert first.action == SCREEN_RESEND and first.instance is inst
    assert first.structure.key_id == inst.key_id and first.structure.epoch == inst.epoch
    assert proxy.counters.republished == 1
    # Once per instance: a second mismatch is decided (the fallback of a failed answer).
    assert proxy.screen(1, inst.key_id, awaited=True, mismatch=True).action == SCREEN_DECIDE
    # A solved answer of our key with the wrong number of entries is a mismatch too (the cloud
    # solved with another structure than ours); the right number is decided.
    _, inst2 = proxy.request(2, X)
    assert proxy.screen(2, inst2.key_id, awaited=True, size=proxy.answer_size(2) + 1).action == SCREEN_RESEND
    _, inst3 = proxy.request(3, X)
    assert proxy.screen(3, inst3.key_id, awaited=True, size=proxy.answer_size(3)).action == SCREEN_DECIDE
    assert proxy.counters.republished == 2 and sum(proxy.counters.decisions.values()) == 0


def test_two_proxies_share_one_cloud_and_both_loops_equal_their_lone_loops(model):
    """Two plants, two proxies (N = 20 and N = 50, one key seed), one cloud, every answer delivered
    to both proxies: both loops close from the cloud at every step, as if each were alone."""

    def run(horizons: tuple[int, ...], steps: int = 15) -> list[np.ndarray]:
        cloud = CloudService()
        proxies = [ProxyCore(model, N, "affine_permuted", seed=1) for N in horizons]
        plants = [PlantSimulator(model) for _ in horizons]
        for proxy, N in zip(proxies, horizons):
            _adopt(cloud, proxy.current_structure(), N)
        ys = [[plant.y.copy()] for plant in plants]
        for k in range(steps):
            answers = [_solve(cloud, proxy.request(k, plant.x)[1]) for proxy, plant in zip(proxies, plants)]
            for proxy, plant, y in zip(proxies, plants, ys):
                decided = None
                for answer in reversed(answers):  # the other proxy's answer first
                    screening = proxy.screen(k, answer.key_id, awaited=decided is None)
                    if screening.action == SCREEN_DECIDE:
                        decided = proxy.answer(k, answer.zeta, ok=answer.ok, duals=answer.duals)
                assert decided is not None and decided.source == SOURCE_MPC
                plant.step(decided.u)
                y.append(plant.y.copy())
        if len(proxies) == 2:
            assert all(p.counters.rejections == {FOREIGN_KEY: steps} for p in proxies)
        return [np.array(y) for y in ys]

    together = run((20, 50))
    for i, N in enumerate((20, 50)):
        (alone,) = run((N,))
        assert np.array_equal(together[i], alone)  # deterministic: the same QPs, solved alike


# -- over ROS --------------------------------------------------------------------------------


def _lifecycle_label(node) -> str:
    return node._state_machine.current_state[1]


@pytest.mark.ros
def test_a_restarted_proxy_never_reuses_a_key_identifier(ros_context, model):
    """cleanup → configure restarts the epoch count at 0; the identifiers never repeat."""
    from mpc_privacy_plant.proxy_node import ProxyNode

    node = ProxyNode(model=model, seed=3, context=ros_context)
    try:
        ids, epochs_seen = [], []
        for _ in range(3):
            if _lifecycle_label(node) == "unconfigured":
                node.trigger_configure()
            assert node.core is not None
            ids.append(node.core.key_id)
            epochs_seen.append(node.core.mechanism.epoch)
            if _lifecycle_label(node) == "active":
                node.trigger_deactivate()
            previous = node.core
            node.trigger_cleanup()
            assert node.core is None
        assert epochs_seen == [0, 0, 0]  # the epoch labels repeat ...
        assert len(set(ids)) == 3 and 0 not in ids  # ... the key identifiers do not
        assert not previous.owns(ids[0]) and not previous.owns(ids[1])
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_one_cloud_node_answers_two_proxies_with_colliding_instance_numbers(ros_context, model):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from ros_helpers import spin_until

    from mpc_privacy_cloud.cloud_node import CloudNode
    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_cloud.ros.msg_convert import instance_to_msg, structure_to_msg
    from mpc_privacy_msgs.msg import QPInstance, QPSolution, QPStructure

    cloud = CloudNode(context=ros_context)
    proxies = {N: ProxyCore(model, N, "affine_permuted", seed=6) for N in (20, 50)}
    src = Node("two_proxies", context=ros_context)
    answers: list[QPSolution] = []
    src.create_subscription(QPSolution, topics.QP_SOLUTION, answers.append, topics.stream_qos())
    # One structure publisher per proxy (transient_local keeps each one's last structure).
    pub_s = {N: src.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.structure_qos()) for N in proxies}
    pub_i = src.create_publisher(QPInstance, topics.QP_INSTANCE, topics.stream_qos())
    executor = SingleThreadedExecutor(context=ros_context)
    for n in (cloud, src):
        executor.add_node(n)
    try:
        assert spin_until(executor, lambda: pub_i.get_subscription_count() >= 1
                          and all(p.get_subscription_count() >= 1 for p in pub_s.values()))
        for N, proxy in proxies.items():
            pub_s[N].publish(structure_to_msg(proxy.current_structure()))
        assert spin_until(executor, lambda: len(cloud.service.held_keys) == 2)
        for k in range(4):
            for proxy in proxies.values():
                pub_i.publish(instance_to_msg(proxy.request(k, X)[1]))
        assert spin_until(executor, lambda: len(answers) >= 8, timeout=20.0)
        by_key = {proxy.key_id: 2 * N for N, proxy in proxies.items()}
        for a in answers:
            assert a.status == QPSolution.STATUS_SOLVED, a.message
            assert len(a.zeta) == by_key[a.key_id]  # each solved with its own key's structure
        assert sorted((a.key_id, a.instance) for a in answers) == sorted(
            (key, k) for key in by_key for k in range(4))
        assert cloud.rejected == 0
    finally:
        executor.shutdown()
        for n in (cloud, src):
            n.destroy_node()


_RUNNER = textwrap.dedent('''
    import json, sys, time
    from pathlib import Path

    tag, out, horizon, steps, seed, domain, barrier = sys.argv[1:8]
    # Global ROS arguments of the session's context (rclpy.init reads sys.argv): this session's
    # plant and proxy talk on /<tag>/plant/*, a link of their own; the /cloud/* topics are the
    # domain's, heard by both sessions' clouds and proxies.
    sys.argv = [sys.argv[0], "--ros-args", "-r", f"/plant/state:=/{tag}/plant/state",
                "-r", f"/plant/control:=/{tag}/plant/control"]
    from mpc_privacy_attack.system.session import SessionConfig, run_session

    Path(barrier, tag).touch()  # start together: wait until both sessions are ready to run
    deadline = time.monotonic() + 60
    while len(list(Path(barrier).iterdir())) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    seen = {}

    def keep(nodes):
        seen["y"] = [[float(v) for v in y] for y in nodes["plant"].log.y]
        seen["sources"] = list(nodes["plant"].log.source)
        seen["key_id"] = nodes["proxy"].core.key_id
        seen["held"] = nodes["cloud"].service.held_keys
        seen["callback_errors"] = {n: dict(getattr(nodes[n], "callback_errors", {})) for n in ("proxy", "cloud")}

    # solution_timeout 5 s: a step waits that long before its fallback, so that a CPU stall of a
    # loaded test machine is not counted as a fallback; the other session's answers never wait.
    config = SessionConfig(mechanism="affine_permuted", horizon=int(horizon), steps=int(steps), seed=int(seed),
                           domain_id=int(domain), progress=False, record=False, eavesdrop=False,
                           solution_timeout=5.0, single_domain=True)  # both sessions on one domain: the old layout
    summary = run_session(config, out, observer=keep)
    Path(out, "result.json").write_text(json.dumps({"summary": summary, **seen}))
''')


@pytest.mark.ros
def test_two_sessions_on_one_domain_close_their_loops_as_if_alone(tmp_path, model):
    """Two complete sessions (plant, proxy, cloud each) at the same time on ONE DDS domain, N = 20
    and N = 50 (the issue's 40 and 100 variables): each cloud hears both proxies' structures and
    instances, each proxy both clouds' answers. Both loops close from the cloud at every step, equal
    to the same session run alone."""
    from mpc_privacy_attack.system.session import SessionConfig, run_session

    steps, seed = 120, 21
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    env = dict(os.environ, ROS_DOMAIN_ID=str(TEST_DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    runs = {}
    for tag, N in (("s20", 20), ("s50", 50)):
        out = tmp_path / tag
        out.mkdir()
        runs[tag] = (N, out, subprocess.Popen(
            [sys.executable, "-c", _RUNNER, tag, str(out), str(N), str(steps), str(seed), str(TEST_DOMAIN_ID),
             str(barrier)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    results, logs = {}, {}
    for tag, (_, out, proc) in runs.items():
        try:
            logs[tag], _ = proc.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            proc.kill()
            logs[tag], _ = proc.communicate()
        assert proc.returncode == 0, logs[tag][-3000:]
        results[tag] = json.loads((out / "result.json").read_text())
    key_ids = {tag: r["key_id"] for tag, r in results.items()}
    assert key_ids["s20"] != key_ids["s50"]
    for tag, r in results.items():
        s = r["summary"]
        assert s["steps"] == steps
        assert s["fallbacks"] == 0 and s["plant_holds"] == 0, (tag, s["rejections"], logs[tag][-3000:])
        assert s["constraint_violations"] == 0
        assert all(src == 0 for src in r["sources"])  # ControlInput.SOURCE_MPC at every step
        assert not any(r["callback_errors"].values()), r["callback_errors"]
        assert s["callback_errors"] == {}
        # They did run at the same time: this session's proxy heard the other session's answers and
        # ignored them, and its cloud held both sessions' structures.
        assert s["rejections"].get(FOREIGN_KEY, 0) > 0, s["rejections"]
        assert set(key_ids.values()) <= set(r["held"])
    # Each loop equals the same session run alone (afterwards, on the same domain): same model, seed
    # and solver, and the proxy polishes every recovered plan on the plain problem's active set,
    # so the outputs agree to rounding (‖x‖ ≤ 10, cond of the polished KKT system ≲ 1e3).
    for tag, r in results.items():
        N = runs[tag][0]
        lone: dict = {}
        config = SessionConfig(mechanism="affine_permuted", horizon=N, steps=steps, seed=seed,
                               domain_id=TEST_DOMAIN_ID, progress=False, record=False, eavesdrop=False,
                               solution_timeout=5.0)
        alone = run_session(config, tmp_path / f"alone_{tag}",
                            observer=lambda nodes, lone=lone: lone.update(y=np.array(nodes["plant"].log.y)))
        assert alone["fallbacks"] == 0 and alone["callback_errors"] == {}
        assert np.max(np.abs(np.array(r["y"]) - lone["y"])) < 1e-9

