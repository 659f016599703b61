"""Dense-form privacy mechanisms (eq:gen_aff, eq:comp_trans, eq:gen_trans_param, Section 4 variants).

Reference solutions are *certified*: the plain QP is solved by Clarabel and polished, and the
test checks the KKT conditions itself with a non-negative least-squares multiplier fit
(independent of the polish code). A strictly convex QP has exactly one KKT point, so the
comparisons below measure the mechanism, not the reference solver (plain Clarabel alone is
only accurate to ~5e−6 at N = 50, which would mask the 1e−9 requirement).
"""

from __future__ import annotations

import logging
import pickle
import re
import warnings
from functools import lru_cache

import numpy as np
import pytest
from mechanism_helpers import CertifiedPlain
from scipy.optimize import nnls

from mpc_privacy_cloud.protocol import cloud_qp_data
from mpc_privacy_cloud.qp import ClarabelQPSolver, solve_qp
from mpc_privacy_plant.closed_loop import ControlStep, run_closed_loop
from mpc_privacy_plant.mechanisms import (
    DENSE_VARIANTS,
    DenseMechanism,
    DenseMechanismError,
    KKTPolisher,
    MechanismError,
    UnknownInstanceError,
    make_mechanism,
    relative_error,
)
from mpc_privacy_plant.models import load_model

MODEL = load_model()
HORIZONS = (5, 20, 50)
# Tolerances of the issue. The polished plan is a KKT solve of the plain problem (cond of the
# KKT matrix ≲ 1e4 here, rounding ≲ 1e−12), so both bounds have orders of margin.
TOL = {"paper": 1e-6, "orthogonal": 1e-9}


def states(count: int, seed: int = 0) -> list[np.ndarray]:
    """The scenario's x0 (inputs saturate) plus random states in the tank operating range."""
    rng = np.random.default_rng(seed)
    return [MODEL.x0, *[rng.uniform(-3, 3, MODEL.n) for _ in range(count - 1)]]


def assert_kkt(H, q, G, b, z, tol=1e-9) -> int:
    """Check z is the optimiser of min ½zᵀHz + qᵀz s.t. Gz ≤ b; return the number of active rows."""
    b_scale = max(1.0, np.abs(b).max(initial=0.0))
    slack = b - G @ z
    assert slack.min(initial=0.0) >= -tol * b_scale, "primal infeasible"
    act = slack <= 1e-7 * b_scale
    grad = H @ z + q
    if act.any():
        _, res = nnls(-G[act].T, grad, maxiter=10 * G.shape[1])
    else:
        res = np.linalg.norm(grad)
    assert res <= tol * max(1.0, np.abs(q).max(), np.abs(H).max() * np.abs(z).max()), "not stationary"
    return int(act.sum())


@lru_cache(maxsize=8)
def _dense(N: int):
    mpc = MODEL.dense(N)
    return mpc, KKTPolisher(mpc.H, mpc.G)


def certified_plain(N: int, x: np.ndarray) -> np.ndarray:
    """The plain optimiser z*(x), certified by assert_kkt."""
    mpc, pol = _dense(N)
    q, b = mpc.linear_term(x), mpc.rhs(x)
    res = solve_qp(mpc.H, q, mpc.G, b)
    assert res.ok
    pr = pol.polish(res.x, q, b)
    assert pr.refined
    assert_kkt(mpc.H, q, mpc.G, b, pr.z)
    return pr.z


def solve_as_cloud(mech: DenseMechanism, k: int, x: np.ndarray, solvers: dict) -> np.ndarray:
    """One round trip: instance → cloud QP from cloud-visible data only → ζ*."""
    inst = mech.instance(k, x)
    st = mech.structure()
    if st.epoch not in solvers:
        solvers.clear()
        solvers[st.epoch] = ClarabelQPSolver(st.H, st.G)
    _, q, _, b = cloud_qp_data(st, inst)
    res = solvers[st.epoch].solve(q, b)
    assert res.ok, res.status
    return res.x


@pytest.mark.parametrize("distribution", ["paper", "orthogonal"])
@pytest.mark.parametrize("N", HORIZONS)
@pytest.mark.parametrize("name", sorted(DENSE_VARIANTS))
def test_recovered_solution_matches_plain(name: str, N: int, distribution: str) -> None:
    mech = make_mechanism(name, MODEL, N, distribution=distribution, seed=11)
    solvers: dict = {}
    active_total = 0
    for k, x in enumerate(states(4)):
        zeta = solve_as_cloud(mech, k, x, solvers)
        rec = mech.recover(k, zeta)
        z_ref = certified_plain(N, x)
        mpc, _ = _dense(N)
        active_total += assert_kkt(mpc.H, mpc.linear_term(x), mpc.G, mpc.rhs(x), z_ref)
        assert rec.refine is not None and rec.refine.refined
        assert relative_error(rec.z, z_ref) <= TOL[distribution]
        np.testing.assert_array_equal(rec.u0, rec.z[:MODEL.m])
    assert active_total > 0  # the instances exercise the constraints, not only the unconstrained optimum


def test_paper_keys_need_the_polish() -> None:
    """Without the polish the paper's keys give errors far above 1e−6 (the issue's motivation),
    the orthogonal keys far smaller; the polish removes both."""
    N = 50
    x = MODEL.x0
    z_ref = certified_plain(N, x)
    errs = {}
    for dist in ("paper", "orthogonal"):
        mech = make_mechanism("affine_permuted", MODEL, N, distribution=dist, seed=5, refine=False)
        rec = mech.recover(0, solve_as_cloud(mech, 0, x, {}))
        assert rec.refine is None
        errs[dist] = relative_error(rec.z, z_ref)
    assert errs["paper"] > 1e-6
    assert errs["orthogonal"] < errs["paper"] / 100


def test_transformed_problem_formulas() -> None:
    """eq:gen_trans_param: H̃ = RᵀHR, G̃ = PGR, f̃ = Rᵀ(Fᵀx + Hr), ẽ = P(W + Ox − Gr), and the
    transformed objective/constraints equal the plain ones at z = Rζ + r."""
    N = 5
    mech = make_mechanism("affine_permuted", MODEL, N, seed=3, refine=False)
    mpc, _ = _dense(N)
    x = MODEL.x0
    st, inst = mech.structure(), mech.instance(0, x)
    H, q, G, b = cloud_qp_data(st, inst)
    rng = np.random.default_rng(0)
    zeta = rng.standard_normal(mpc.H.shape[0])
    z = mech.recover(0, zeta).z  # z = Rζ + r (no polish)
    plain_obj = 0.5 * z @ mpc.H @ z + mpc.linear_term(x) @ z
    tr_obj = 0.5 * zeta @ H @ zeta + q @ zeta
    # The two objectives differ by the constant ½rᵀHr + rᵀFᵀx, the same for every ζ.
    zeta2 = rng.standard_normal(mpc.H.shape[0])
    z2 = mech.recover(0, zeta2).z
    d1 = plain_obj - tr_obj
    d2 = (0.5 * z2 @ mpc.H @ z2 + mpc.linear_term(x) @ z2) - (0.5 * zeta2 @ H @ zeta2 + q @ zeta2)
    assert abs(d1 - d2) <= 1e-9 * max(1.0, abs(plain_obj), abs(tr_obj))
    # Constraint slacks are the plain ones, permuted: same multiset.
    s_plain = np.sort(mpc.rhs(x) - mpc.G @ z)
    s_tr = np.sort(b - G @ zeta)
    np.testing.assert_allclose(s_tr, s_plain, atol=1e-9 * max(1.0, np.abs(b).max()))
    assert not np.allclose(b - G @ zeta, mpc.rhs(x) - mpc.G @ z)  # … but in another order


def test_send_variants_and_unconstrained() -> None:
    N = 20
    x = MODEL.x0
    full = make_mechanism("dense_full", MODEL, N, seed=1)
    st = full.structure()
    mpc, _ = _dense(N)
    assert st.F is not None and st.W is not None and st.O is not None
    np.testing.assert_array_equal(st.H, mpc.H)
    np.testing.assert_array_equal(st.F, mpc.F)
    inst = full.instance(0, x)
    assert inst.f is None and inst.e is None and np.array_equal(inst.x0, x)
    # dense_permuted with F sent (Thm 4): F and x0 visible, constraints permuted.
    pf = make_mechanism("dense_permuted", MODEL, N, seed=1, send_F=True)
    st, inst = pf.structure(), pf.instance(0, x)
    assert st.F is not None and st.W is None and inst.x0 is not None and inst.e is not None
    assert not np.array_equal(st.G, mpc.G)
    np.testing.assert_array_equal(np.sort(st.G, axis=0), np.sort(mpc.G, axis=0))
    # Thm 3: H and x0ᵀF only.
    d = make_mechanism("dense", MODEL, N, seed=1)
    st, inst = d.structure(), d.instance(0, x)
    assert st.F is None and inst.x0 is None
    np.testing.assert_allclose(inst.f, mpc.F.T @ x)
    # Without constraints: nothing about G reaches the cloud, the plan is the unconstrained optimum.
    u = make_mechanism("affine", MODEL, N, seed=1, constrained=False)
    st = u.structure()
    assert st.n_constraints == 0
    rec = u.recover(0, solve_as_cloud(u, 0, x, {}))
    z_unc = np.linalg.solve(mpc.H, -mpc.linear_term(x))
    assert relative_error(rec.z, z_unc) <= 1e-9
    with pytest.raises(DenseMechanismError, match="send_F"):
        make_mechanism("affine", MODEL, N, send_F=True)


def test_rekeying_renews_and_never_repeats() -> None:
    N = 5
    mech = make_mechanism("affine_permuted_rekeyed", MODEL, N, seed=2, rekey_every=3)
    epochs, Hs, keys = [], [], []
    x = MODEL.x0
    for k in range(30):
        inst = mech.instance(k, x)
        epochs.append(inst.epoch)
        if k % 3 == 0:
            Hs.append(mech.structure().H)
            keys.append(mech._epochs[mech.epoch].key)
    assert epochs == [k // 3 for k in range(30)]
    # Fresh keys: no entry of R, r shared between any two epochs, no two permutations equal.
    for i in range(len(keys)):
        for j in range(i):
            assert not np.isin(keys[i].R, keys[j].R).any()
            assert not np.isin(keys[i].r, keys[j].r).any()
            assert not np.array_equal(keys[i].perm, keys[j].perm)
            assert not np.allclose(Hs[i], Hs[j])
    # An answer for an instance of the previous epoch is still mapped with its own key.
    solvers: dict = {}
    zeta = solve_as_cloud(mech, 30, x, solvers)  # epoch 10
    for k in (31, 32, 33):
        mech.instance(k, x)  # moves to epoch 11
    assert mech.epoch == 11
    rec = mech.recover(30, zeta)
    assert rec.epoch == 10 and rec.refine.refined
    assert relative_error(rec.z, certified_plain(N, x)) <= 1e-6
    # Manual rekey: new epoch and new structure.
    before = mech.structure()
    after = mech.rekey()
    assert after.epoch == before.epoch + 1 and not np.allclose(after.H, before.H)


def test_default_rekey_period_of_time_varying_mechanism() -> None:
    mech = make_mechanism("affine_permuted_rekeyed", MODEL, 5, seed=4)
    assert [mech.instance(k, MODEL.x0).epoch for k in range(4)] == [0, 1, 2, 3]


def test_rekey_cost_at_N50() -> None:
    mech = make_mechanism("affine_permuted_rekeyed", MODEL, 50, seed=6)
    for _ in range(10):
        mech.rekey()
    cost_ms = 1e3 * float(np.median(mech.rekey_seconds))
    print(f"\nrekey cost N=50 (median of {len(mech.rekey_seconds)}): {cost_ms:.2f} ms")
    assert cost_ms < 500  # sanity bound for a shared 2-core machine; the measured figure is printed


def test_bad_use_raises_clear_errors() -> None:
    mech = make_mechanism("affine_permuted", MODEL, 5, seed=1)
    with pytest.raises(UnknownInstanceError):
        mech.recover(99, np.zeros(10))
    mech.instance(0, MODEL.x0)
    with pytest.raises(DenseMechanismError, match="entries"):
        mech.recover(0, np.zeros(3))
    with pytest.raises(DenseMechanismError, match="x_k"):
        mech.instance(1, np.zeros(3))
    with pytest.raises(MechanismError, match="unknown mechanism"):
        make_mechanism("rot13", MODEL, 5)
    with pytest.raises(DenseMechanismError, match="rekey_every"):
        make_mechanism("affine", MODEL, 5, rekey_every=0)


def _leaks(text: str, entries: np.ndarray) -> bool:
    tokens = [float(t) for t in re.findall(r"[-+]?\d+\.\d*(?:[eE][-+]?\d+)?|[-+]?\d+[eE][-+]?\d+", text)]
    return any(np.any(np.abs(entries - t) <= 1e-4 * np.abs(entries)) for t in tokens)


def _message_arrays(*objs) -> np.ndarray:
    vals = []
    for o in objs:
        for v in vars(o).values():
            if isinstance(v, np.ndarray) and v.dtype.kind == "f":
                vals.append(v.ravel())
    return np.concatenate(vals)


@pytest.mark.parametrize("name", ["affine", "affine_permuted", "affine_permuted_rekeyed"])
def test_no_key_entry_in_messages_logs_or_errors(name: str, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    texts: list[str] = []
    mech = make_mechanism(name, MODEL, 5, seed=8)
    messages = []
    with warnings.catch_warnings(record=True) as warned:
        warnings.simplefilter("always")
        for k in range(3):
            inst = mech.instance(k, MODEL.x0)
            st = mech.structure()
            messages += [st, inst]
            rec = mech.recover(k, solve_as_cloud(mech, k, MODEL.x0, {}))
            texts += [repr(rec), repr(mech)]
        mech.recover(2, np.full(10, 1e9))  # far-off answer: still certified (the polish is global)
        mech.recover(2, np.full(10, np.nan))  # broken answer: fallback with a warning log
        for bad in (lambda: mech.recover(77, np.zeros(10)), lambda: mech.recover(2, np.zeros(2)),
                    lambda: pickle.dumps(mech), lambda: mech.instance(9, [np.nan] * 4)):
            with pytest.raises(Exception) as info:
                bad()
            texts.append(str(info.value))
    texts += [r.getMessage() for r in caplog.records] + [str(w.message) for w in warned]
    assert any("fell back" in t for t in texts)
    keys = [ep.key for ep in mech._epochs.values()]
    entries = np.concatenate([k.entries() for k in keys])
    entries = entries[np.abs(entries) > 1e-3]
    for t in texts:
        assert not _leaks(t, entries), t
    # The cloud-visible arrays never carry the offset r verbatim. (They do carry R: G = col(I, −I, …)
    # makes the first rows of G̃ = PGR the rows of ±R — Proposition 1, the weakness the paper proves,
    # asserted in test_proposition_1_rows_of_R_are_visible.)
    r_entries = np.concatenate([k.r for k in keys])
    assert not np.isin(_message_arrays(*messages), r_entries).any()
    # … nor the permutation in order.
    for k in keys:
        if k.perm is not None:
            assert all(" ".join(map(str, k.perm[:6])) not in t for t in texts)


def test_proposition_1_rows_of_R_are_visible() -> None:
    """Prop 1 (prp:key_rev): with G = col(I, −I, 𝓖, −𝓖) the cloud reads R off G̃ = GR;
    with the permutation it still sees R's rows, in unknown order and sign."""
    mech = make_mechanism("affine", MODEL, 5, seed=1)
    R = mech._epochs[mech.epoch].key.R
    np.testing.assert_array_equal(mech.structure().G[: R.shape[0]], R)
    perm = make_mechanism("affine_permuted", MODEL, 5, seed=1)
    R = perm._epochs[perm.epoch].key.R
    rows = {tuple(row) for row in perm.structure().G}
    assert all(tuple(row) in rows and tuple(-row) in rows for row in R)


def test_conditioning_diagnostic() -> None:
    for dist in ("paper", "orthogonal"):
        c = make_mechanism("affine_permuted", MODEL, 20, distribution=dist, seed=1).conditioning()
        assert c.cond_H >= 1 and c.cond_H_tilde >= 1
        mpc, _ = _dense(20)
        assert c.cond_H == pytest.approx(np.linalg.cond(mpc.H))
    # cond(H̃) ≤ cond(H)·cond(R)² and the orthogonal keys have cond(R) ≤ 10.
    c = make_mechanism("affine_permuted", MODEL, 20, distribution="orthogonal", seed=1).conditioning()
    assert c.cond_H_tilde <= c.cond_H * 100 * (1 + 1e-9)


# --- closed loops ----------------------------------------------------------------------------


class MechanismController:
    """Proxy + cloud in one callable: (k, x_k) → u_k through the mechanism."""

    def __init__(self, mech: DenseMechanism) -> None:
        self.mech = mech
        self.solvers: dict = {}
        self.fallbacks = 0
        self.errors: list[float] = []

    def __call__(self, k: int, x: np.ndarray) -> ControlStep:
        rec = self.mech.recover(k, solve_as_cloud(self.mech, k, x, self.solvers))
        self.fallbacks += rec.fallback
        return ControlStep(u=rec.u0, fallback=rec.fallback)


@lru_cache(maxsize=4)
def plain_loop(N: int):
    return run_closed_loop(MODEL, N, 500, controller=CertifiedPlain(MODEL, N))


@pytest.mark.parametrize("N", [5, 20, pytest.param(50, marks=pytest.mark.slow)])
def test_closed_loop_affine_permuted_paper_keys(N: int) -> None:
    ref = plain_loop(N)
    ctrl = MechanismController(make_mechanism("affine_permuted", MODEL, N, distribution="paper", seed=100 + N))
    out = run_closed_loop(MODEL, N, 500, controller=ctrl)
    assert ctrl.fallbacks == 0
    # 1e−6 is the bound; the polished inputs are exact to rounding, so Δy stays ~1e−13.
    assert np.abs(out.y - ref.y).max() <= 1e-6
    # The loop is not trivial: inputs saturate and the disturbance is rejected.
    assert out.max_abs_u == pytest.approx(1.0, abs=1e-9)


def test_closed_loop_rekeyed_every_step() -> None:
    N = 20
    ref = plain_loop(N)
    ctrl = MechanismController(make_mechanism("affine_permuted_rekeyed", MODEL, N, rekey_every=1, seed=7))
    out = run_closed_loop(MODEL, N, 500, controller=ctrl)
    assert ctrl.mech.epoch == 499
    assert np.abs(out.y - ref.y).max() <= 1e-6
