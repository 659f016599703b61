"""A recorded instance is kept when it carries what its structure needs (issue 13, item 1).

Before, the bag reader compared the sizes of ``f`` and ``e`` with the structure's variables and
rows only, so every ``dense_full`` instance (only ``x0``: the cloud forms ``Fᵀx0`` and
``W + Ox0``, eq:LQ_merged) and every ``send_F`` instance (``x0`` and ``e``) was skipped as
"f, e: 0 and 0 entries". Now such an instance is checked against the structure's ``F`` and ``O``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpc_privacy_attack.bag import SessionData, _consistent
from mpc_privacy_cloud.ros import topics
from mpc_privacy_plant.mechanisms import DenseMechanism
from mpc_privacy_plant.models import load_model

N = 6
MODEL = load_model()


@pytest.mark.parametrize(("name", "opts"), [("dense_full", {}), ("dense", {"send_F": True}),
                                            ("affine_permuted", {}), ("affine", {"constrained": False})])
def test_instances_that_fit_their_structure_are_kept(name, opts):
    mech = DenseMechanism(name, MODEL.dense(N), seed=1, **opts)
    records = [(topics.QP_STRUCTURE, mech.structure())]
    records += [(topics.QP_INSTANCE, mech.instance(k, MODEL.x0 * (1 + k))) for k in range(3)]
    data = SessionData()
    assert _consistent(data, records) == records
    assert data.skipped == {}


def test_instances_that_do_not_fit_are_still_skipped():
    mech = DenseMechanism("dense_full", MODEL.dense(N), seed=1)
    good = mech.instance(0, MODEL.x0)
    assert good.x0 is not None
    short = dataclasses.replace(good, index=1, x0=good.x0[:-1])  # one state missing
    dense = DenseMechanism("affine_permuted", MODEL.dense(N), seed=1).instance(2, MODEL.x0)
    wrong = dataclasses.replace(dense, f=dense.f[:-1])  # f of another horizon
    records = [(topics.QP_STRUCTURE, mech.structure()), (topics.QP_INSTANCE, good), (topics.QP_INSTANCE, short),
               (topics.QP_INSTANCE, wrong)]
    data = SessionData()
    kept = _consistent(data, records)
    assert [v for _, v in kept] == [records[0][1], good]
    nv, c = mech.structure().n_variables, mech.structure().n_constraints
    assert data.skipped == {topics.QP_INSTANCE: {
        f"f, e: 0 and 0 entries, the structure of epoch 0 has {nv} and {c}": 1,
        f"f, e: {nv - 1} and {c} entries, the structure of epoch 0 has {nv} and {c}": 1}}
    assert np.array_equal(kept[1][1].x0, MODEL.x0)
