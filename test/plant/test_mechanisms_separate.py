"""Separate-form mechanisms (Section 3) and the cloud's own MPC from the handshake.

The cloud side (SeparateCloudMPC) sees only the handshake and x̃_k; the proxy maps ũ back by
eq:T_input. References are certified KKT points of the plain problem (see
test_mechanisms_dense.py for why Clarabel alone is not a 1e−9 reference).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import pickle
import re
from functools import lru_cache

import numpy as np
import pytest
from scipy.optimize import nnls

from mpc_privacy_cloud.mpc.lti import is_observable
from mpc_privacy_cloud.mpc.separate import SeparateCloudMPC, SeparateMPCError, monomials
from mpc_privacy_cloud.qp import solve_qp
from mpc_privacy_plant.closed_loop import ControlStep, DenseMPCController, run_closed_loop
from mpc_privacy_plant.mechanisms import (
    SEPARATE_VARIANTS,
    KKTPolisher,
    SeparateMechanism,
    SeparateMechanismError,
    UnknownInstanceError,
    make_mechanism,
    relative_error,
)
from mpc_privacy_plant.mechanisms.separate import monomial_substitution
from mpc_privacy_plant.models import load_model

MODEL = load_model()
# Issue tolerances; the polished plan is a KKT solve of the plain problem (rounding ≲ 1e−12).
TOL = {"paper": 1e-6, "orthogonal": 1e-9}


@lru_cache(maxsize=8)
def _dense(N: int):
    mpc = MODEL.dense(N)
    return mpc, KKTPolisher(mpc.H, mpc.G)


def certified_plain(N: int, x: np.ndarray) -> np.ndarray:
    """Plain optimiser, KKT-checked here with an NNLS multiplier fit (independent of the polish)."""
    mpc, pol = _dense(N)
    q, b = mpc.linear_term(x), mpc.rhs(x)
    pr = pol.polish(solve_qp(mpc.H, q, mpc.G, b).x, q, b)
    assert pr.refined
    z = pr.z
    b_scale = max(1.0, np.abs(b).max())
    slack = b - mpc.G @ z
    assert slack.min() >= -1e-9 * b_scale
    act = slack <= 1e-7 * b_scale
    grad = mpc.H @ z + q
    res = nnls(-mpc.G[act].T, grad)[1] if act.any() else np.linalg.norm(grad)
    assert res <= 1e-9 * max(1.0, np.abs(q).max(), np.abs(mpc.H).max() * np.abs(z).max())
    return z


class SeparateLoop:
    """Proxy + cloud for the separate form: (k, x_k) → u_k."""

    def __init__(self, mech: SeparateMechanism) -> None:
        self.mech = mech
        self.cloud: SeparateCloudMPC | None = None
        self.fallbacks = 0
        self.builds = 0
        self.cloud_failures = 0

    def recovered(self, k: int, x: np.ndarray):
        inst = self.mech.instance(k, x)
        hs = self.mech.handshake()
        if self.cloud is None or self.cloud.handshake.epoch != hs.epoch:
            self.cloud = SeparateCloudMPC(hs, self.mech.N)  # built from the handshake alone
            self.builds += 1
        sol = self.cloud.solve(inst)
        # A cloud status other than SOLVED is tolerated: the proxy's polish certifies (or rejects)
        # the mapped-back plan on the plain problem whatever the cloud reported.
        self.cloud_failures += not sol.status.ok
        return self.mech.recover(k, sol)

    def __call__(self, k: int, x: np.ndarray) -> ControlStep:
        rec = self.recovered(k, x)
        self.fallbacks += rec.fallback
        return ControlStep(u=rec.u0, fallback=rec.fallback)


def _states(count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    return [MODEL.x0, *[rng.uniform(-3, 3, MODEL.n) for _ in range(count - 1)]]


@pytest.mark.parametrize("distribution", ["paper", "orthogonal"])
@pytest.mark.parametrize("N", [5, 20, 50])
@pytest.mark.parametrize("name", sorted(SEPARATE_VARIANTS))
def test_cloud_solution_maps_back_to_plain(name: str, N: int, distribution: str) -> None:
    loop = SeparateLoop(make_mechanism(name, MODEL, N, distribution=distribution, seed=21))
    for k, x in enumerate(_states(3)):
        rec = loop.recovered(k, x)
        assert rec.refine is not None and rec.refine.refined
        assert relative_error(rec.z, certified_plain(N, x)) <= TOL[distribution]


def _simulate(mech: SeparateMechanism, steps: int = 6):
    """Plain trajectory under random inputs and its transformed image (current key)."""
    rng = np.random.default_rng(2)
    x = MODEL.x0.copy()
    rows = []
    for k in range(steps):
        u = rng.uniform(-1, 1, MODEL.m)
        xt = mech.instance(k, x).x_tilde
        rows.append((x.copy(), u, xt, mech.transform_input(x, u)))
        x = MODEL.A @ x + MODEL.B @ u
    return rows


@pytest.mark.parametrize("name", sorted(SEPARATE_VARIANTS))
def test_handshake_reproduces_transformed_dynamics_and_cost(name: str) -> None:
    """eq:lin_transformed / eq:aff_tr_system / eq:sys_T_high / eq:non_tr_system and the costs
    eq:mod_cost / eq:aff_tr_cost / eq:cost_T_high / eq:non_tr_cost, checked on a trajectory."""
    mech = make_mechanism(name, MODEL, 5, distribution="paper", seed=3, rekey_every=10**6)
    hs = mech.handshake()
    rows = _simulate(mech)
    for (x, u, xt, ut), (_, _, xt1, _) in itertools.pairwise(rows):
        Z = monomials(xt, hs.degree) if hs.degree > 1 else np.zeros(0)
        pred = hs.A @ xt + hs.B @ ut + hs.E_z @ Z + hs.c_x
        # Entries of x̃ are up to ~1e4 (keys up to 1e3); rounding of the products ~1e−16·1e4·cond.
        atol = 1e-7 * max(1.0, np.abs(xt1).max())
        if name == "structured_noise":
            # x̃ carries noise in ker T̄ˡ, which the cloud's model annihilates (Ã = T̄ATˡ, C̃ = S̄CT̄ˡ).
            np.testing.assert_allclose(hs.A @ (pred - xt1), 0.0, atol=atol)
            np.testing.assert_allclose(hs.C @ (pred - xt1), 0.0, atol=atol)
        else:
            np.testing.assert_allclose(pred, xt1, atol=atol)
        y_t = hs.C @ xt + hs.c_y
        np.testing.assert_allclose(y_t, mech.output_map(MODEL.C @ x), atol=1e-7 * max(1.0, np.abs(y_t).max()))
        psi = np.concatenate([xt, ut, Z, [1.0]])
        plain_stage = x @ MODEL.Q @ x + u @ MODEL.R @ u
        assert psi @ hs.M @ psi == pytest.approx(plain_stage, rel=1e-6, abs=1e-6)
        xa = np.append(xt, 1.0)
        assert xa @ hs.P @ xa == pytest.approx(x @ MODEL.P @ x, abs=1e-6)
        # Bound maps: each row is a positive multiple of the plain u and y.
        w = hs.Ex @ xt + hs.Eu @ ut + hs.EZ @ Z + hs.e0
        # Bound maps: each row is a positive affine image d(·) + c of the plain u and y, the same
        # map as the bounds' (recover d, c from the two bounds).
        d = (hs.hi - hs.lo) / (MODEL.u_max - MODEL.u_min)
        np.testing.assert_allclose((w - hs.lo) / d + MODEL.u_min, u, atol=1e-6)
        v = hs.Cy @ xt + hs.cy0
        d = (hs.y_hi - hs.y_lo) / (MODEL.y_max - MODEL.y_min)
        np.testing.assert_allclose((v - hs.y_lo) / d + MODEL.y_min, MODEL.C @ x, atol=1e-6)


@pytest.mark.parametrize("name", ["separate", "separate_affine", "separate_rekeyed", "polynomial"])
def test_transformed_pair_stays_observable(name: str) -> None:
    """Remark "Loss of observability": the key generation keeps (Ã, C̃) observable."""
    mech = make_mechanism(name, MODEL, 5, seed=4)
    for _ in range(10):
        hs = mech.rekey()
        assert is_observable(hs.A, hs.C)


def test_block_diagonal_side_knowledge_forces_F_zero() -> None:
    """Remark "Treatment of side-knowledge": F = 0, so M̃ is block diagonal."""
    mech = make_mechanism("separate", MODEL, 5, seed=5, block_diagonal=True)
    hs = mech.handshake()
    n, m = hs.n, hs.m
    cross = hs.M[:n, n:n + m]
    assert np.abs(cross).max() <= 1e-12 * np.abs(hs.M).max()
    loose = make_mechanism("separate", MODEL, 5, seed=5).handshake()
    assert np.abs(loose.M[:n, n:n + m]).max() > 1e-6 * np.abs(loose.M).max()


def test_lifted_dimensions_and_spectrum() -> None:
    """eq:T_high: the cloud's model is larger; Corollary 2 — its nonzero spectrum is that of A
    when F̄ = 0 (structured_noise), and that of A − BḠˡF̄ in general."""
    mech = make_mechanism("structured_noise", MODEL, 5, seed=6)
    hs = mech.handshake()
    assert hs.n == MODEL.n + 2 and hs.m == MODEL.m + 1 and hs.C.shape[0] == MODEL.p + 1
    eig = np.linalg.eigvals(hs.A)
    nonzero = np.sort_complex(eig[np.abs(eig) > 1e-6])
    np.testing.assert_allclose(nonzero, np.sort_complex(np.linalg.eigvals(MODEL.A)), rtol=1e-6)


def test_structured_noise_signal_privacy() -> None:
    """eq:high_C_input / eq:lin_trans_high: ũ = Ḡu + b_k with b_k ∈ ker Ḡˡ; the cloud's immersed
    system driven by noisy ũ produces ỹ = S̄y exactly, and Ḡˡũ = u."""
    mech = make_mechanism("structured_noise", MODEL, 5, seed=7)
    hs = mech.handshake()
    rng = np.random.default_rng(0)
    x = MODEL.x0.copy()
    xt = mech.instance(0, x).x_tilde
    for _ in range(20):
        u = rng.uniform(-1, 1, MODEL.m)
        ut = mech.encode_input(u)
        ut2 = mech.encode_input(u)
        assert not np.allclose(ut, ut2)  # fresh noise every time …
        np.testing.assert_allclose(mech.decode_input(ut), u, atol=1e-9)  # … removed exactly
        assert np.abs(ut - ut2).max() > 1e-3 * np.abs(ut).max()  # the noise is not negligible
        xt = hs.A @ xt + hs.B @ ut
        x = MODEL.A @ x + MODEL.B @ u
        y_t = hs.C @ xt
        np.testing.assert_allclose(y_t, mech.output_map(MODEL.C @ x), atol=1e-6 * max(1, np.abs(y_t).max()))


def test_separate_rekeying_renews_and_never_repeats() -> None:
    mech = make_mechanism("separate_lifted_rekeyed", MODEL, 5, seed=8)
    loop = SeparateLoop(mech)
    keys = []
    for k in range(12):
        loop.recovered(k, MODEL.x0)
        keys.append(mech._epochs[mech.epoch][0])
    assert [key.epoch for key in keys] == list(range(12))
    assert loop.builds == 12  # the cloud rebuilt its MPC from each new handshake
    for i in range(len(keys)):
        for j in range(i):
            assert not np.isin(keys[i].T, keys[j].T).any()
            assert not np.isin(keys[i].r2, keys[j].r2).any()
    slow = make_mechanism("separate", MODEL, 5, seed=8, rekey_every=4)
    assert [slow.instance(k, MODEL.x0).epoch for k in range(9)] == [0, 0, 0, 0, 1, 1, 1, 1, 2]


def test_polynomial_reduction_is_checked() -> None:
    """The cloud removes the polynomial term only when it lies in the range of B̃."""
    mech = make_mechanism("polynomial", MODEL, 5, seed=9)
    hs = mech.handshake()
    assert hs.z == len(monomials(np.ones(MODEL.n), 2)) == 10
    SeparateCloudMPC(hs, 5)
    rng = np.random.default_rng(0)
    bad = dataclasses.replace(hs, E_z=rng.standard_normal(hs.E_z.shape) * np.abs(hs.E_z).max())
    with pytest.raises(SeparateMPCError, match="range"):
        SeparateCloudMPC(bad, 5)


def test_monomial_substitution() -> None:
    rng = np.random.default_rng(1)
    M = rng.standard_normal((4, 4))
    x = rng.standard_normal(4)
    for d in (2, 3):
        np.testing.assert_allclose(monomials(M @ x, d), monomial_substitution(M, d) @ monomials(x, d), rtol=1e-10)


def test_bad_use_raises_clear_errors() -> None:
    mech = make_mechanism("separate", MODEL, 5, seed=1)
    with pytest.raises(UnknownInstanceError):
        mech.recover(3, np.zeros(10))
    mech.instance(0, MODEL.x0)
    with pytest.raises(SeparateMechanismError, match="entries"):
        mech.recover(0, np.zeros(3))
    with pytest.raises(SeparateMechanismError, match="x_k"):
        mech.instance(1, np.zeros(2))
    with pytest.raises(SeparateMechanismError, match="lift"):
        make_mechanism("separate_lifted", MODEL, 5, lift=(0, 1, 1))
    cloud = SeparateCloudMPC(mech.handshake(), 5)
    from mpc_privacy_cloud.mpc.separate import SeparateInstance

    with pytest.raises(SeparateMPCError, match="epoch"):
        cloud.solve(SeparateInstance(index=0, epoch=5, x_tilde=np.zeros(4)))


def _leaks(text: str, entries: np.ndarray) -> bool:
    tokens = [float(t) for t in re.findall(r"[-+]?\d+\.\d*(?:[eE][-+]?\d+)?|[-+]?\d+[eE][-+]?\d+", text)]
    return any(np.any(np.abs(entries - t) <= 1e-4 * np.abs(entries)) for t in tokens)


@pytest.mark.parametrize("name", sorted(SEPARATE_VARIANTS))
def test_no_key_entry_in_messages_logs_or_errors(name: str, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    mech = make_mechanism(name, MODEL, 5, seed=10)
    loop = SeparateLoop(mech)
    texts, messages = [], []
    for k in range(2):
        rec = loop.recovered(k, MODEL.x0)
        messages += [mech.handshake(), mech.instance(k + 10, MODEL.x0)]
        texts += [repr(rec), repr(mech), repr(mech.handshake().mechanism)]
    mech.recover(1, np.full(loop.cloud.handshake.m * 5, np.nan))  # broken answer → fallback log
    for bad in (lambda: mech.recover(99, np.zeros(4)), lambda: pickle.dumps(mech),
                lambda: mech.instance(0, np.zeros(1))):
        with pytest.raises(Exception) as info:
            bad()
        texts.append(str(info.value))
    texts += [r.getMessage() for r in caplog.records]
    assert any("fell back" in t for t in texts)
    keys = [key for key, _ in mech._epochs.values()]
    entries = np.concatenate([key.entries() for key in keys])
    entries = entries[(np.abs(entries) > 1e-3) & (np.abs(np.abs(entries) - 1) > 1e-12)]
    for t in texts:
        assert not _leaks(t, entries), t
    # Handshakes and instances carry no key entry verbatim (bound maps are row-scaled).
    arrays = np.concatenate([v.ravel() for msg in messages for v in vars(msg).values()
                             if isinstance(v, np.ndarray) and v.dtype.kind == "f"])
    assert not np.isin(arrays, entries).any()


# --- closed loops ----------------------------------------------------------------------------

@lru_cache(maxsize=2)
def plain_loop(N: int):
    ctrl = DenseMPCController(MODEL, N)
    pol = KKTPolisher(ctrl.dense.H, ctrl.dense.G)

    def certified(k: int, x: np.ndarray) -> np.ndarray:
        pr = pol.polish(ctrl.solve(x).x, ctrl.dense.linear_term(x), ctrl.dense.rhs(x))
        assert pr.refined
        return pr.z[:MODEL.m]

    return run_closed_loop(MODEL, N, 500, controller=certified)


_SLOW = {"separate_rekeyed", "separate_lifted_rekeyed"}  # the cloud rebuilds its MPC every step


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in _SLOW else n
                                  for n in sorted(SEPARATE_VARIANTS)])
def test_closed_loop_matches_plain(name: str) -> None:
    N = 20
    loop = SeparateLoop(make_mechanism(name, MODEL, N, distribution="paper", seed=31))
    out = run_closed_loop(MODEL, N, 500, controller=loop)
    assert loop.fallbacks == 0
    # Polished inputs are exact to rounding, so Δy is ~1e−13; 1e−6 is the dense-form bound.
    assert np.abs(out.y - plain_loop(N).y).max() <= 1e-6
