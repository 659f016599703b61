"""Faults on the plant–cloud link change nothing the plant relies on (issue 7)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.bag import read_session
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.protocol import AnswerStatus
from mpc_privacy_cloud.ros import topics
from mpc_privacy_plant.models import load_model

pytestmark = pytest.mark.ros


def _run(tmp_path, **kw):
    base = {"mechanism": "affine_permuted", "horizon": 5, "seed": 5, "domain_id": TEST_DOMAIN_ID,
            "progress": False, "solution_timeout": 0.2}
    base.update(kw)
    summary = run_session(SessionConfig(**base), tmp_path)
    # faults are lost messages, outages and late joins, never an exception in a callback
    assert summary["callback_errors"] == {}
    return summary, read_session(tmp_path / "bag")


def _inputs_inside_bounds(data, model) -> None:
    u = np.array([i["u"] for i in data.inputs])
    assert np.isfinite(u).all()
    assert np.all(u >= model.u_min) and np.all(u <= model.u_max)


def test_dropped_instances_become_counted_fallbacks(tmp_path):
    model = load_model()
    summary, data = _run(tmp_path, steps=200, drop_fraction=0.05, drop_seed=3)
    dropped = summary["faults"]["dropped_instances"]
    assert dropped > 0
    assert summary["steps"] == 200
    assert summary["fallbacks"] == dropped  # every lost instance, and nothing else, fell back
    assert summary["plant_holds"] == 0
    assert summary["constraint_violations"] == 0
    _inputs_inside_bounds(data, model)
    sources = [i["source"] for i in data.inputs]
    assert sources.count(1) == dropped  # ControlInput.SOURCE_FALLBACK
    assert data.counts[topics.QP_SOLUTION] == 200 - dropped


def test_cloud_restart_mid_session_resumes_the_loop(tmp_path):
    model = load_model()
    summary, data = _run(tmp_path, steps=80, cloud_outage=(30, 40))
    assert summary["faults"]["cloud_restarts"] == 1
    assert summary["steps"] == 80
    # About ten steps had no cloud; each is a counted fallback, none reached the plant as a hold.
    assert 10 <= summary["fallbacks"] <= 12
    assert summary["plant_holds"] == 0
    sources = [i["source"] for i in data.inputs]
    assert all(s == 0 for s in sources[:29]) and all(s == 0 for s in sources[-30:])
    _inputs_inside_bounds(data, model)


def test_late_eavesdropper_and_recorder_still_get_the_structure(tmp_path):
    summary, data = _run(tmp_path, steps=60, late_join_step=20, horizon=10)  # N >= 2n+1 for n unknown
    assert data.counts[topics.QP_STRUCTURE] == 1  # transient_local delivered it on joining
    assert data.counts[topics.PLANT_STATE] < 60
    assert summary["attack"]["name"] == "exact_spectrum"
    assert summary["attack"]["eig_rel_error"] < 1e-8


def test_a_solver_over_its_time_budget_only_causes_fallbacks(tmp_path):
    model = load_model()
    summary, data = _run(tmp_path, steps=20, cloud_time_budget=1e-7)
    assert summary["steps"] == 20
    assert summary["fallbacks"] == 20
    assert summary["plant_holds"] == 0
    assert all(s.status is AnswerStatus.MAX_TIME for s in data.solutions)
    _inputs_inside_bounds(data, model)
