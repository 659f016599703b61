"""A malicious cloud over ROS (issue 15): certified-looking answers to another problem are never applied.

The cloud node of the session is replaced by one whose service answers honestly for the first
``HONEST`` instances and then lies with a *genuine* KKT pair of another problem (refined and
certified by the cloud's own refinement, so primal and duals are consistent to rounding):

* ``other linear term``: the optimum of ``f̃ + δ`` (feasible for the instance, not optimal for it);
* ``another instance``: the optimum of the previous instance's data (optimal for another state).

Over the topics, the proxy must refuse every lie (fallback counted as ``uncertified_<reason>``),
and the plant must receive exactly the fallback input: the next block of the last certified plan
(the last block once the plan is used up), projected into the input box.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud import cloud_node
from mpc_privacy_cloud.service import CloudAnswer, CloudService
from mpc_privacy_plant.models import load_model

pytestmark = pytest.mark.ros

STEPS = 24
HONEST = 8
HORIZON = 10


class LyingService(CloudService):
    """A CloudService that answers instance ``k ≥ honest`` with the certified optimum of another problem."""

    def __init__(self, mode: str, honest: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.mode, self.honest = mode, honest
        self.lies: list[CloudAnswer] = []
        self._previous: tuple[Any, Any, Any] | None = None
        self._w: np.ndarray | None = None

    def solve(self, instance: int, key_epoch: int, f: Any, e: Any, x0: Any = None, *,
              key_id: int = 0) -> CloudAnswer:
        previous, self._previous = self._previous, (f, e, x0)
        if instance < self.honest:
            return super().solve(instance, key_epoch, f, e, x0, key_id=key_id)
        if self.mode == "other linear term":
            f_ = np.asarray(f, dtype=np.float64)
            if self._w is None:
                w = np.random.default_rng(3).standard_normal(f_.size)
                self._w = w / np.abs(w).max()
            # 1e-6 of the linear term's size: a lie far below what a back-end's tolerance would show
            answer = super().solve(instance, key_epoch, f_ + 1e-6 * float(np.abs(f_).max()) * self._w, e, x0,
                                   key_id=key_id)
        else:  # the optimum of the previous instance, labelled as this one
            assert previous is not None
            answer = super().solve(instance, key_epoch, *previous, key_id=key_id)
        self.lies.append(answer)
        return answer


@pytest.mark.parametrize("solver", ["clarabel", "daqp"])
@pytest.mark.parametrize("mode", ["other linear term", "another instance"])
def test_malicious_answers_are_never_applied(mode: str, solver: str, tmp_path, monkeypatch) -> None:
    class LyingCloud(cloud_node.CloudNode):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.service = LyingService(mode, HONEST, backend=self.params["solver"])

    monkeypatch.setattr(cloud_node, "CloudNode", LyingCloud)
    model = load_model()
    seen: dict[str, Any] = {}

    def keep(nodes: dict[str, Any]) -> None:
        seen["decisions"] = list(nodes["proxy"].decisions)
        seen["u"] = [u.copy() for u in nodes["plant"].log.u]
        seen["lies"] = list(nodes["cloud"].service.lies)
        seen["rejections"] = dict(nodes["proxy"].core.counters.rejections)

    config = SessionConfig(mechanism="affine_permuted", horizon=HORIZON, steps=STEPS, seed=5, domain_id=TEST_DOMAIN_ID,
                           progress=False, record=False, eavesdrop=False, cloud_solver=solver)
    summary = run_session(config, tmp_path, observer=keep)
    decisions = sorted(seen["decisions"], key=lambda d: d.step)
    assert [d.step for d in decisions] == list(range(STEPS))
    # the lies are real KKT pairs of another problem (the cloud's own refinement certified them)
    assert len(seen["lies"]) == STEPS - HONEST and all(a.ok and a.certified for a in seen["lies"])
    honest, lied = decisions[:HONEST], decisions[HONEST:]
    assert all(d.source == "mpc" and d.certified for d in honest)
    assert all(d.source == "fallback" and d.reason.startswith("uncertified_") for d in lied)
    uncertified = {k: v for k, v in seen["rejections"].items() if k.startswith("uncertified_")}
    assert sum(uncertified.values()) == STEPS - HONEST
    assert summary["certified_fraction"] == pytest.approx(HONEST / STEPS)
    assert summary["fallbacks"] == STEPS - HONEST
    # the plant received exactly the fallback: the next block of the last certified plan, in the box
    z, m, last = honest[-1].z, model.m, honest[-1].step
    for d, u in zip(lied, seen["u"][HONEST:], strict=True):
        offset = min(d.step - last, HORIZON - 1)
        expected = np.clip(z[offset * m:(offset + 1) * m], model.u_min, model.u_max)
        assert np.array_equal(u, expected)
        assert np.array_equal(d.u, expected)
    # the applied plans (the honest ones) are exact; the lies were never applied
    assert summary["solution_error"] is not None and summary["solution_error"] <= 1e-8
