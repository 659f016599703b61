"""The cloud service holds instances that arrive before their structure (issue 13 item 3), without ROS.

The structure and instance topics are not ordered with respect to each other; the service holds
an early instance until its structure is adopted, or answers NO_STRUCTURE once it waited too long
(the proxy then sends the structure again). The clock is the test's.
"""

from __future__ import annotations

import numpy as np

from mpc_privacy_cloud.service import MAX_EARLY, NO_STRUCTURE, CloudService
from mpc_privacy_plant.mechanisms.dense import DenseMechanism
from mpc_privacy_plant.models import load_model

MODEL = load_model()
WAIT = 0.5


def _mech(seed: int) -> DenseMechanism:
    return DenseMechanism("affine_permuted", MODEL.dense(5), seed=seed)


def _hold(cloud: CloudService, inst, now: float) -> bool:
    return cloud.hold(inst, now=now)


def test_an_early_instance_is_answered_when_its_structure_arrives() -> None:
    mech = _mech(1)
    structure, inst = mech.structure(), mech.instance(0, MODEL.x0)
    cloud = CloudService()
    assert _hold(cloud, inst, now=0.0) and cloud.early == 1
    assert cloud.release(0.1, WAIT) == []  # no structure yet, not expired: still held
    cloud.set_structure(structure.epoch, structure.H, structure.G, key_id=structure.key_id)
    (answer,) = cloud.release(0.2, WAIT)
    assert answer.ok and answer.instance == 0 and answer.key_id == structure.key_id
    # the same answer as an instance solved directly once the structure is held
    direct = cloud.solve(inst.index, inst.epoch, inst.f, inst.e, key_id=inst.key_id)
    np.testing.assert_array_equal(answer.zeta, direct.zeta)
    assert cloud.early == 0 and cloud.early_expired == 0


def test_an_instance_whose_structure_is_held_is_not_held() -> None:
    mech = _mech(2)
    structure, inst = mech.structure(), mech.instance(0, MODEL.x0)
    cloud = CloudService()
    cloud.set_structure(structure.epoch, structure.H, structure.G, key_id=structure.key_id)
    assert not _hold(cloud, inst, now=0.0) and cloud.early == 0


def test_an_instance_that_waited_too_long_gets_no_structure() -> None:
    inst = _mech(3).instance(0, MODEL.x0)
    cloud = CloudService()
    assert _hold(cloud, inst, now=1.0)
    assert cloud.next_expiry(WAIT) == 1.0 + WAIT
    assert cloud.release(1.0 + WAIT, WAIT) == []  # exactly at the limit: still waiting
    (answer,) = cloud.release(1.0 + WAIT + 1e-3, WAIT)
    assert answer.status == NO_STRUCTURE and not answer.ok and answer.key_id == inst.key_id
    assert cloud.early == 0 and cloud.early_expired == 1 and cloud.next_expiry(WAIT) is None


def test_only_the_instances_of_the_adopted_key_are_released() -> None:
    a, b = _mech(4), _mech(5)
    sa = a.structure()
    ia, ib = a.instance(0, MODEL.x0), b.instance(0, MODEL.x0)
    cloud = CloudService()
    assert _hold(cloud, ib, now=0.0) and _hold(cloud, ia, now=0.1)
    cloud.set_structure(sa.epoch, sa.H, sa.G, key_id=sa.key_id)
    (answer,) = cloud.release(0.2, WAIT)
    assert answer.ok and answer.key_id == ia.key_id
    assert cloud.early == 1  # b's instance keeps waiting for b's structure
    assert cloud.next_expiry(WAIT) == 0.0 + WAIT


def test_at_most_max_early_instances_are_held() -> None:
    mech = _mech(6)
    cloud = CloudService()
    held = [_hold(cloud, mech.instance(k, MODEL.x0), now=0.0) for k in range(MAX_EARLY + 3)]
    assert held == [True] * MAX_EARLY + [False] * 3  # the rest is answered at once by the caller
    assert cloud.early == MAX_EARLY
    answers = cloud.release(10.0, WAIT)
    assert [a.instance for a in answers] == list(range(MAX_EARLY))  # in arrival order
    assert all(a.status == NO_STRUCTURE for a in answers)
