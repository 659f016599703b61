"""The eavesdropper's core on streams a real session produces (issue 12): gaps in the instance
stream, keys that share an epoch number, refusals that are recorded, and Theorem 2 live."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from test_attacks_support import AffinePermutedController, random_invertible

from mpc_privacy_attack.attacks import Theorem6Stream, eig_error
from mpc_privacy_attack.eavesdropper_core import GAP_PATIENCE, EavesdropperCore, Estimate, Refusal, key_identity
from mpc_privacy_cloud.protocol import AnswerStatus, CloudAnswer, QPInstance, QPStructure
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.models import PlantModel, load_model

N = 5


@pytest.fixture(scope="module")
def model() -> PlantModel:
    return load_model()


@dataclass
class KeyStream:
    """What the cloud saw under one key (R, r, P) of affine_permuted: structure, instances, answers."""

    structure: QPStructure
    instances: list[QPInstance]
    solutions: list[CloudAnswer]


def _key_stream(model: PlantModel, K: int, seed: int, *, key_id: int = 0, epoch: int = 0,
                first_index: int = 0) -> KeyStream:
    """``K`` closed-loop steps under a fresh random key, as the protocol's objects (key entries in ±1e3)."""
    rng = np.random.default_rng(seed)
    d = model.dense(N)
    Nm = N * model.m
    ctrl = AffinePermutedController(d, random_invertible(rng, Nm, scale=1e3, max_cond=1e4),
                                    rng.uniform(-1e3, 1e3, Nm), rng.permutation(d.G.shape[0]))
    run_closed_loop(model, N, K, controller=ctrl)
    assert all(ctrl.ok)
    structure = QPStructure(mechanism="affine_permuted", epoch=epoch, horizon=N, H=ctrl.Ht, G=ctrl.Gt, key_id=key_id)
    instances = [QPInstance(index=first_index + i, epoch=epoch, key_id=key_id, f=f, e=e)
                 for i, (f, e) in enumerate(zip(ctrl.f, ctrl.e))]
    solutions = [CloudAnswer(instance=first_index + i, key_epoch=epoch, key_id=key_id, zeta=z,
                             status=AnswerStatus.SOLVED) for i, z in enumerate(ctrl.z)]
    return KeyStream(structure, instances, solutions)


def _feed(core: EavesdropperCore, stream: KeyStream, indices: list[int] | None = None, *,
          structure: bool = True, drop_instances: set[int] = frozenset()) -> tuple[list[Estimate], list[Refusal]]:
    """Feed the structure and the (instance, answer) pairs at positions ``indices`` in order."""
    estimates: list[Estimate] = []
    if structure:
        estimates += core.on_structure(stream.structure)
    for i in range(len(stream.instances)) if indices is None else indices:
        if i not in drop_instances:
            estimates += core.on_instance(stream.instances[i])
        estimates += core.on_solution(stream.solutions[i])
    return estimates, core.take_refusals()


def _t6(estimates: list[Estimate]) -> list[Estimate]:
    return [e for e in estimates if e.attack == "theorem6"]


def test_a_gap_keeps_the_collected_columns_and_estimates_resume(model):
    """The proxy stops serving for 30 steps; after it the plant rests at an equilibrium (the same
    instance and answer again and again). Before the fix the restarted Theorem 6 window held only
    those zero differences and refused every update with "rank < 0"; now the chain restarts and the
    columns collected before the gap are kept, so the estimate is published again at once."""
    s = _key_stream(model, 70, seed=1)
    core = EavesdropperCore()
    before, _ = _feed(core, s, list(range(40)))
    last_before = _t6(before)[-1]
    # after the gap: the plant at rest, instance indices continuing
    rest = s.instances[39]
    answer = s.solutions[39]
    after: list[Estimate] = []
    for k in range(70, 70 + 3 * GAP_PATIENCE):
        after += core.on_instance(replace(rest, index=k))
        after += core.on_solution(replace(answer, instance=k))
    refusals = core.take_refusals()
    assert not [r for r in refusals if "< 0" in r.reason or "rank -" in r.reason], refusals
    resumed = _t6(after)
    # every pair after the patience window gives an estimate (GAP_PATIENCE pairs wait for the missing ones)
    assert len(resumed) == 3 * GAP_PATIENCE
    assert [e.last_instance for e in resumed] == list(range(70, 70 + 3 * GAP_PATIENCE))
    assert resumed[-1].residuals["gaps"] == 1
    # resting adds zero differences only: the Gram sums, hence the estimate, are unchanged (bit for bit)
    assert np.array_equal(resumed[-1].eigenvalues, last_before.eigenvalues)


def test_a_gap_followed_by_a_moving_plant_still_estimates_the_spectrum(model):
    """Instances 30–49 never reach the cloud: no column straddles the gap and the estimate stays good."""
    s = _key_stream(model, 120, seed=2)
    core = EavesdropperCore()
    estimates, _ = _feed(core, s, list(range(30)) + list(range(50, 120)))
    after = [e for e in _t6(estimates) if e.last_instance >= 50]
    assert after and after[-1].last_instance == 119
    assert after[-1].instances_used == 100 and after[-1].residuals["gaps"] == 1
    # the library stream fed the same two chains gives the same estimate, bit for bit
    ref = Theorem6Stream()
    for chain in (range(30), range(50, 120)):
        for i in chain:
            ref.update(s.instances[i].f, s.solutions[i].zeta)
        ref.break_chain()
    assert np.array_equal(after[-1].eigenvalues, ref.estimate().estimates["eigenvalues"])
    # Section 6 claims an approximate spectrum; measured ≈ 5 % for N = 5 (see test_attacks_theorem6).
    assert eig_error(np.linalg.eigvals(model.A), after[-1].eigenvalues) < 0.15


def test_an_answer_whose_instance_was_lost_does_not_stall_theorem6(model):
    """The eavesdropper missed instance 20 but saw its answer: after GAP_PATIENCE complete pairs the
    attack gives the missing pair up (before the fix it waited for it until the instance window
    was pruned, 256 instances later)."""
    s = _key_stream(model, 60, seed=3)
    core = EavesdropperCore()
    estimates, _ = _feed(core, s, drop_instances={20})
    late = [e.last_instance for e in _t6(estimates) if e.last_instance > 20]
    assert late and late[-1] == 59
    assert late[0] == 21  # paired (late) as soon as GAP_PATIENCE pairs were complete
    assert min(late) <= 20 + GAP_PATIENCE


def test_two_keys_with_the_same_epoch_are_never_mixed(model):
    """Proxy cleanup → configure: a second key, also epoch 0, with its own key_id. Each key's
    attacks run on its own data; before the fix the second structure was ignored and its
    instances went into the first key's Theorem 6 stream."""
    a = _key_stream(model, 40, seed=4, key_id=0x1234_5678_9ABC_DEF0)
    b = _key_stream(model, 40, seed=5, key_id=0x0FED_CBA9_8765_4321, first_index=40)
    assert key_identity(a.structure) != key_identity(b.structure)
    core = EavesdropperCore()
    first, _ = _feed(core, a)
    second, refused = _feed(core, b)
    assert {e.key_id for e in first} == {a.structure.key_id}
    assert {e.key_id for e in second} == {b.structure.key_id}
    # key b gets its own exact-spectrum attempt (refused here: N = 5 < 2n + 1) and its own
    # Theorem 6 stream, counted from 1
    assert any(r.attack == "exact_spectrum" and r.key_id == b.structure.key_id for r in refused)
    t6 = _t6(second)
    assert t6 and t6[-1].instances_used == 40
    alone = EavesdropperCore()
    only_b, _ = _feed(alone, b)
    assert np.array_equal(_t6(only_b)[-1].eigenvalues, t6[-1].eigenvalues)
    # without key_id (older bags) the epoch is the identity, as before
    assert key_identity(QPInstance(index=0, epoch=3)) == key_identity(replace(a.structure, epoch=3, key_id=0)) \
        == key_identity(CloudAnswer(instance=0, key_epoch=3, status=AnswerStatus.SOLVED)) == ("epoch", 3)


def test_late_traffic_of_a_forgotten_key_is_dropped_not_orphaned(model):
    s = [_key_stream(model, 3, seed=10 + i, key_id=100 + i, epoch=i) for i in range(5)]
    core = EavesdropperCore()
    for stream in s:
        _feed(core, stream)
    assert core.on_instance(s[0].instances[0]) == []
    assert not core._orphans  # key 100 was forgotten (KEEP_KEYS); its traffic is not kept for later


def test_refusals_are_recorded_with_status_reason_and_key(model):
    s = _key_stream(model, 12, seed=6, key_id=77)
    core = EavesdropperCore()
    _, refusals = _feed(core, s)
    t6 = [r for r in refusals if r.attack == "theorem6"]
    # the first instances cannot certify the rank (I >= n+3): "collecting", not a failure
    assert t6 and all(r.collecting and r.condition == "I >= n+3" for r in t6)
    assert all(r.key_id == 77 and r.mechanism == "affine_permuted" and r.reason for r in refusals)
    assert core.take_refusals() == []  # taken once
    # a horizon too short for the exact spectrum is a refusal (N = 5 < 2n + 1): not collecting once retried
    exact = [r for r in refusals if r.attack == "exact_spectrum"]
    if exact:
        assert exact[-1].instances_used == 2 and not exact[-1].collecting


def test_theorem6_on_a_resting_plant_names_the_missing_excitation():
    """Zero differences of f̃: the refusal says so (before: "rank < 0")."""
    stream = Theorem6Stream()
    f, z = np.arange(10.0), np.ones(10)
    for _ in range(6):
        stream.update(f, z)
    with pytest.raises(Exception, match="no excitation") as info:
        stream.estimate()
    assert "< 0" not in str(info.value)
    with pytest.raises(ValueError, match="n must be >= 1"):
        Theorem6Stream(n=0)


def test_dense_full_runs_theorem2_live(model):
    """dense_full sends (H, F, G, W, O): Theorem 2 runs on the structure alone and recovers A
    exactly (n is the number of rows of F; before the fix the core passed n= and Theorem 2
    raised TypeError)."""
    from mpc_privacy_plant.mechanisms import make_mechanism

    N_full = 6  # Theorem 2 needs N > n = 4
    st = make_mechanism("dense_full", model, N_full, seed=1).structure()
    view = replace(st, key_id=9)
    for n in (None, model.n):  # with or without the side knowledge n
        core = EavesdropperCore(n=n)
        out = core.on_structure(view)
        assert [e.attack for e in out] == ["theorem2"], core.refusals
        est = out[0]
        assert est.claims_A and est.key_id == 9
        # exact up to rounding: measured 9e-16; the solve with col(CA, …) has condition ≈ 20 here
        assert np.linalg.norm(est.A_hat - model.A) / np.linalg.norm(model.A) < 1e-9


def test_two_handshakes_with_the_same_epoch_are_both_attacked(model):
    """Separate form, proxy cleanup → configure: a second handshake, epoch 0 again, another key_id."""
    from mpc_privacy_plant.mechanisms import make_mechanism

    core = EavesdropperCore()
    out: list[Estimate] = []
    for seed, key_id in ((1, 11), (2, 22)):
        hs = make_mechanism("separate", model, N, seed=seed).handshake()
        assert hs.epoch == 0
        view = replace(hs, key_id=key_id)
        out += core.on_handshake(view)
        assert core.on_handshake(view) == []  # the same key again (latched, re-delivered): once
    assert [(e.attack, e.key_id) for e in out] == [("theorem1", 11), ("theorem1", 22)]
    for e in out:  # Theorem 1 gives TAT⁻¹ exactly: the spectrum to rounding (measured ~1e-15; cond(T)·eps bound)
        assert eig_error(np.linalg.eigvals(model.A), e.eigenvalues) < 1e-9


def test_messages_without_key_id_go_to_the_newest_key_of_their_epoch(model):
    """A sender that fills no key_id (0) on instances and answers: paired with the structure of its epoch."""
    s = _key_stream(model, 20, seed=8, key_id=55)
    core = EavesdropperCore()
    core.on_structure(s.structure)
    out: list[Estimate] = []
    for inst, sol in zip(s.instances, s.solutions):
        out += core.on_instance(replace(inst, key_id=0))
        out += core.on_solution(replace(sol, key_id=0))
    assert _t6(out) and _t6(out)[-1].instances_used == 20 and _t6(out)[-1].key_id == 55


def test_an_exact_spectrum_estimate_carries_its_verification(model):
    """The exact-spectrum attack checks its answer against G̃ (precondition data_reproduced): the
    live estimate says so (verified, with the residual of the check within its bound), while an
    attack that does not verify (Theorem 6) publishes verified=False and a NaN residual."""
    core = EavesdropperCore(n=model.n)  # N = 5 < 2n + 1: the order must be side knowledge here
    estimates, _ = _feed(core, _key_stream(model, 30, seed=4, key_id=5))
    exact = [e for e in estimates if e.attack == "exact_spectrum"]
    assert exact, core.refusals
    assert all(e.verified and np.isfinite(e.verification_residual) for e in exact)
    assert all(e.verification_residual <= e.residuals["verification_bound"] for e in exact)
    t6 = _t6(estimates)
    assert t6 and not any(e.verified for e in t6) and all(np.isnan(e.verification_residual) for e in t6)


def test_a_one_instance_answer_is_confirmed_by_the_next_instance(model):
    """Issue 16: the exact answer of the first instance is checked against every later instance of
    the key (its input rows' bounds must not vary); the first agreement republishes it with
    instances_confirmed = 1 and the check residual (≤ 1: within the rounding bound of ẽ)."""
    core = EavesdropperCore(n=model.n)
    estimates, _ = _feed(core, _key_stream(model, 4, seed=7, key_id=9))
    exact = [e for e in estimates if e.attack == "exact_spectrum"]
    assert len(exact) == 2, core.refusals
    assert exact[0].instances_used == 1 and exact[0].residuals["instances_confirmed"] == 0
    assert exact[1].residuals["instances_confirmed"] == 1
    assert 0.0 <= exact[1].residuals["instance_check_residual"] <= 1.0
    assert eig_error(np.linalg.eigvals(model.A), exact[1].eigenvalues) < 1e-8 or \
        eig_error(np.linalg.eigvals(model.A), -exact[1].eigenvalues) < 1e-8
    # instances 3 and 4 agree too: counted, not republished
    assert core.latest["exact_spectrum"] is exact[1]


def test_a_contradicted_answer_is_withdrawn_and_revisited(model, monkeypatch):
    """An answer whose split a later instance contradicts (an "input" row whose bound varies) is
    not kept for the epoch: the attack runs again on more instances and its answer replaces it."""
    from mpc_privacy_attack.attacks.exact_spectrum import exact_spectrum_attack

    def wrong_on_one_instance(G, es, **kw):
        res = exact_spectrum_attack(G, es, **kw)
        if len(es) == 1:  # what a wrong split verified on one instance would look like
            res.estimates["input_rows"] = np.arange(G.shape[0])  # output rows too: their bounds vary
            res.estimates["eigenvalues"] = np.array([0.0, 0.0, 0.841, 0.974], dtype=complex)
        return res

    monkeypatch.setattr(EavesdropperCore, "_exact_attack", staticmethod(lambda mechanism: wrong_on_one_instance))
    core = EavesdropperCore(n=model.n)
    estimates, _ = _feed(core, _key_stream(model, 3, seed=8, key_id=11))
    exact = [e for e in estimates if e.attack == "exact_spectrum"]
    # 1: the wrong answer; 2: revised on instances 1 and 2; then instance 3 confirms the revision
    assert [e.instances_used for e in exact] == [1, 2, 2]
    assert exact[1].residuals["revised_after_contradiction"] == 1
    assert exact[1].residuals["instances_confirmed"] == 0 and exact[2].residuals["instances_confirmed"] == 1
    lam = np.linalg.eigvals(model.A)
    assert min(eig_error(lam, exact[1].eigenvalues), eig_error(lam, -exact[1].eigenvalues)) < 1e-8
    assert core.latest["exact_spectrum"] is exact[-1]
