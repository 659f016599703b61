"""The proxy core decides when an answer is late, given the time (issue 13 item 3), without ROS.

The clock is the test's: times are plain numbers, so every deadline case is exact and instant.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.proxy_core import (
    SCREEN_DECIDE,
    SCREEN_IGNORE,
    SOURCE_FALLBACK,
    SOURCE_MPC,
    UNEXPECTED,
    ProxyCore,
)

MODEL = load_model()
N = 5
TIMEOUT = 1.0


def _core() -> ProxyCore:
    return ProxyCore(MODEL, N, "affine_permuted", seed=11)


def _cloud_answer(core: ProxyCore, structure, instance) -> tuple[np.ndarray, np.ndarray]:
    cloud = CloudService()
    cloud.set_structure(structure.epoch, structure.H, structure.G, key_id=structure.key_id)
    ans = cloud.solve(instance.index, instance.epoch, instance.f, instance.e, key_id=instance.key_id)
    assert ans.ok
    return ans.zeta, ans.duals


def test_an_instance_is_awaited_until_its_deadline() -> None:
    core = _core()
    core.request(0, MODEL.x0, now=10.0)
    assert core.awaiting(0) and core.waiting == 1
    assert core.overdue(10.0 + TIMEOUT, TIMEOUT) == []  # exactly at the deadline: not late yet
    assert core.awaiting(0)
    (late,) = core.overdue(10.0 + TIMEOUT + 1e-6, TIMEOUT)
    assert late.step == 0 and late.source == SOURCE_FALLBACK and late.reason == "no answer by the deadline"
    assert not core.awaiting(0) and core.waiting == 0
    assert core.overdue(1e9, TIMEOUT) == []  # decided once, never twice
    assert core.counters.decisions[SOURCE_FALLBACK] == 1


def test_overdue_instances_come_oldest_first_and_the_others_wait() -> None:
    core = _core()
    x = MODEL.x0
    core.request(2, x, now=5.0)
    core.request(0, x, now=3.0)
    core.request(1, x, now=4.0)
    core.request(3, x, now=9.5)
    late = core.overdue(9.6, TIMEOUT)
    assert [d.step for d in late] == [0, 1, 2]  # by send time: 3.0, 4.0, 5.0
    assert core.awaiting(3) and core.waiting == 1


def test_an_answer_ends_the_wait_and_a_late_answer_is_ignored() -> None:
    core = _core()
    structure, instance = core.request(0, MODEL.x0, now=0.0)
    zeta, duals = _cloud_answer(core, structure, instance)
    assert core.screen(0, instance.key_id, awaited=core.awaiting(0)).action == SCREEN_DECIDE
    decision = core.answer(0, zeta, duals=duals)
    assert decision.source == SOURCE_MPC
    assert not core.awaiting(0)
    assert core.overdue(100.0, TIMEOUT) == []  # answered: no fallback later

    # step 1 times out; its answer then arrives and is ignored (counted), never applied
    _, inst1 = core.request(1, MODEL.x0, now=200.0)
    (late,) = core.overdue(202.0, TIMEOUT)
    assert late.step == 1
    screening = core.screen(1, inst1.key_id, awaited=core.awaiting(1))
    assert screening.action == SCREEN_IGNORE and screening.reason == UNEXPECTED
    assert core.counters.rejections[UNEXPECTED] == 1


def test_a_failed_answer_also_ends_the_wait() -> None:
    core = _core()
    core.request(0, MODEL.x0, now=0.0)
    decision = core.answer(0, None, ok=False, reason="cloud status 3")
    assert decision.source == SOURCE_FALLBACK
    assert not core.awaiting(0) and core.overdue(50.0, TIMEOUT) == []


def test_no_deadline_without_a_time_and_forget_waiting() -> None:
    core = _core()
    core.request(0, MODEL.x0)  # in-process use: no deadline kept
    assert not core.awaiting(0) and core.overdue(1e12, 0.0) == []
    core.request(1, MODEL.x0, now=0.0)
    core.forget_waiting()  # deactivated: nothing is awaited, no decision made
    assert core.waiting == 0 and core.overdue(1e12, 0.0) == []
    assert sum(core.counters.decisions.values()) == 0


@pytest.mark.parametrize("timeout", [-1.0, float("nan"), float("inf")])
def test_a_bad_timeout_is_refused(timeout: float) -> None:
    core = _core()
    core.request(0, MODEL.x0, now=0.0)
    with pytest.raises(ValueError, match="timeout"):
        core.overdue(1.0, timeout)
    assert core.awaiting(0)
