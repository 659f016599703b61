"""Proposition 1: the key (R, (L⊗I)r) of eq:gen_aff from G̃ and ẽ; r itself for a symmetric box."""

from __future__ import annotations

import numpy as np
import pytest
from test_attacks_support import random_invertible

from mpc_privacy_attack.attacks import AttackRefused, proposition1_key, relative_error
from mpc_privacy_plant.models import load_model, random_stable_model

# G̃'s first rows *are* R (a copy) and the r formulas are sums/differences of ẽ entries of
# size ~1e3 with bounds ~1: rounding ~1e3·eps ≈ 1e-13 relative.
TOL = 1e-8


@pytest.mark.parametrize("mdl", [load_model(), random_stable_model(3, 2, 1, rng=np.random.default_rng(1)),
                                 random_stable_model(5, 1, 2, rng=np.random.default_rng(2))],
                         ids=lambda m: m.name)
@pytest.mark.parametrize("N", [5, 20])
def test_proposition1_recovers_key(mdl, N):
    d = mdl.dense(N)
    Nm = N * mdl.m
    rng = np.random.default_rng(N)
    R = random_invertible(rng, Nm, scale=1e3, max_cond=1e4)
    r = rng.uniform(-1e3, 1e3, Nm)
    x0 = rng.standard_normal(mdl.n)
    res = proposition1_key(d.G @ R, d.W + d.O @ x0 - d.G @ r, N, mdl.m, mdl.p,
                           u_center=0.5 * (mdl.u_max + mdl.u_min), row_blocks=d.row_blocks)
    L = np.eye(N) - np.ones((N, N)) / N
    assert relative_error(R, res.estimates["R"]) < TOL
    assert relative_error(np.kron(L, np.eye(mdl.m)) @ r, res.estimates["Lr"]) < TOL
    assert relative_error(r, res.estimates["r"]) < TOL  # sharper: r itself with a known box centre
    assert np.allclose(res.estimates["u_width"], mdl.u_max - mdl.u_min)


def test_proposition1_refuses_permuted_constraints():
    mdl = load_model()
    N = 5
    d = mdl.dense(N)
    rng = np.random.default_rng(3)
    R = random_invertible(rng, N * mdl.m)
    perm = rng.permutation(d.G.shape[0])
    with pytest.raises(AttackRefused) as err:
        proposition1_key((d.G @ R)[perm], (d.W - d.G @ np.ones(N * mdl.m))[perm], N, mdl.m, mdl.p)
    assert err.value.condition == "constraints unpermuted"


def test_proposition1_refuses_singular_key():
    mdl = load_model()
    N = 4
    d = mdl.dense(N)
    R = np.zeros((N * mdl.m, N * mdl.m))
    with pytest.raises(AttackRefused) as err:
        proposition1_key(d.G @ R, d.W, N, mdl.m, mdl.p)
    assert err.value.condition == "R invertible"
