"""Plant models and model files (mpc_privacy_plant.models)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from mpc_privacy_cloud.mpc.lti import is_controllable, is_observable, is_schur_stable, transmission_zeros
from mpc_privacy_plant.models import (
    ModelFileError,
    dump_model,
    load_model,
    model_from_dict,
    quadruple_tank,
    quadruple_tank_continuous,
    random_stable_model,
)

# Section 6 quotes the values truncated (not rounded) to three decimals:
# 0.96875 → 0.968, 0.96492 → 0.964; "to three decimals" = within one unit of the 3rd decimal.
PAPER_SPECTRUM = [0.968, 0.978, 0.950, 0.964]
PAPER_ZEROS = [1.02, 0.89]


def test_default_spectrum_matches_paper() -> None:
    model = load_model()
    eig = np.linalg.eigvals(model.A)
    assert np.all(np.abs(eig.imag) == 0)          # upper-triangular structure: real eigenvalues
    got = np.sort(eig.real)
    np.testing.assert_allclose(got, np.sort(PAPER_SPECTRUM), atol=1e-3)
    np.testing.assert_array_equal(np.floor(got * 1000) / 1000, np.sort(PAPER_SPECTRUM))


def test_default_transmission_zeros_near_paper() -> None:
    model = load_model()
    zeros = transmission_zeros(model.A, model.B, model.C)
    assert zeros.size == 2 and np.all(zeros.imag == 0)
    got = np.sort(zeros.real)[::-1]
    # Quoted to two decimals (again truncated): 1.0259 → 1.02, 0.8935 → 0.89.
    np.testing.assert_allclose(got, PAPER_ZEROS, atol=1e-2)
    assert got[0] > 1.0                          # non-minimum phase: outside the unit disc
    # Continuous model: the non-minimum-phase zero at s = 0.013 quoted in Section 6.
    Ac, Bc, Cc = quadruple_tank_continuous()
    zc = transmission_zeros(Ac, Bc, Cc)
    assert np.max(zc.real) == pytest.approx(0.013, abs=1e-3)


def test_zoh_discretisation_is_computed() -> None:
    """A, B equal scipy.signal.cont2discrete's ZOH (the model computes the block exponential with
    scipy.linalg.expm itself, to keep scipy.signal out of every node's start-up)."""
    import scipy.signal as sig

    model = load_model()
    Ac, Bc, Cc = quadruple_tank_continuous()
    A, B, _, _, _ = sig.cont2discrete((Ac, Bc, Cc, np.zeros((2, 2))), 2.0, method="zoh")
    # expm of a 6×6 matrix with ‖M·Ts‖ < 1: accurate to ~1e-15 either way.
    np.testing.assert_allclose(model.A, A, atol=1e-12)
    np.testing.assert_allclose(model.B, B, atol=1e-12)
    np.testing.assert_array_equal(model.C, Cc)
    assert model.Ts == 2.0


def test_default_cost_bounds_and_scenario() -> None:
    model = load_model()
    assert (model.n, model.m, model.p) == (4, 2, 2)
    np.testing.assert_array_equal(model.Q, 2 * np.eye(4))
    np.testing.assert_array_equal(model.R, np.eye(2))
    np.testing.assert_array_equal(model.P, np.zeros((4, 4)))
    np.testing.assert_array_equal(model.u_min, [-1, -1])
    np.testing.assert_array_equal(model.u_max, [1, 1])
    np.testing.assert_array_equal(model.y_min, [-2, -2])
    np.testing.assert_array_equal(model.y_max, [2, 2])
    assert model.scenario.name == "authors"
    np.testing.assert_array_equal(model.x0, [2, -2, -1, 2])
    np.testing.assert_array_equal(model.disturbance(99), [0, 0])
    np.testing.assert_array_equal(model.disturbance(100), [3, -3])
    np.testing.assert_allclose(model.disturbance(150), np.array([3, -3]) * 0.99**50, rtol=1e-14)


def test_presets_and_override() -> None:
    paper = load_model(scenario="paper")
    assert paper.scenario.name == "paper"
    np.testing.assert_array_equal(paper.x0, np.zeros(4))
    np.testing.assert_array_equal(paper.disturbance(199), [0, 0])
    np.testing.assert_array_equal(paper.disturbance(200), [3, -3])
    d = paper.scenario.disturbances(400)
    np.testing.assert_allclose(d[250], paper.disturbance(250), rtol=1e-14)
    assert not d[:200].any()
    authors = paper.with_scenario("authors")
    np.testing.assert_array_equal(authors.x0, [2, -2, -1, 2])
    np.testing.assert_array_equal(authors.A, paper.A)   # the plant is unchanged
    assert quadruple_tank().scenario.name == "authors"


def test_quadruple_tank_parameters_move_the_zero() -> None:
    """Johansson's tank is minimum phase iff γ1 + γ2 > 1: both discrete zeros then lie inside |z| < 1."""
    model = quadruple_tank(gamma1=0.7, gamma2=0.6)
    zeros = transmission_zeros(model.A, model.B, model.C)
    assert np.max(np.abs(zeros)) < 1.0
    assert not np.allclose(model.B, load_model().B)


def test_random_stable_model_properties() -> None:
    for seed in range(5):
        model = random_stable_model(4, 2, 3, rng=np.random.default_rng(seed))
        assert is_schur_stable(model.A)
        assert is_controllable(model.A, model.B) and is_observable(model.A, model.C)
        assert abs(np.linalg.det(model.A)) > 0
        assert (model.n, model.m, model.p) == (4, 2, 3)


def test_random_mimo_model_file_round_trip(tmp_path: Path) -> None:
    model = random_stable_model(3, 2, 2, rng=np.random.default_rng(7))
    path = dump_model(model, tmp_path / "plant.yaml")
    # YAML stores floats by repr, so the round trip is exact.
    loaded = load_model(path)
    for name in ("A", "B", "C", "Q", "R", "P", "u_min", "u_max", "y_min", "y_max", "x0"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name), err_msg=name)
    assert loaded.name == model.name and loaded.Ts == model.Ts
    dense = loaded.dense(4)
    assert dense.H.shape == (8, 8) and dense.G.shape[0] == 2 * 4 * (2 + 2)


def test_hand_written_discrete_file_with_defaults(tmp_path: Path) -> None:
    path = tmp_path / "two_state.yaml"
    path.write_text(
        "discrete:\n  A: [[0.9, 0.1], [0.0, 0.8]]\n  B: [[0.0], [1.0]]\n  C: [[1.0, 0.0]]\n"
        "bounds: {u_min: -0.5, u_max: 0.5}\n"
        "scenario: {x0: [1.0, 0.0], disturbance: {start: 3, amplitude: [0.2], decay: 0.5}}\n",
        encoding="utf-8",
    )
    model = load_model(path)
    np.testing.assert_array_equal(model.Q, 2 * np.eye(2))
    np.testing.assert_array_equal(model.u_max, [0.5])
    assert np.all(np.isinf(model.y_max))                          # no output bounds given
    np.testing.assert_allclose(model.disturbance(4), [0.1], rtol=1e-15)
    assert model.dense(3).G.shape == (6, 3)                       # infinite output rows dropped


_GOOD = {"A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]}
_SCEN = {"x0": [0.0, 0.0]}


def _disc(**over: object) -> dict:
    return {"discrete": {**_GOOD, **over}, "scenario": _SCEN}


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ([1, 2], "mapping at top level"),
        ({"cost": {}}, "exactly one of"),
        ({"discrete": _GOOD, "quadruple_tank": {}, "scenario": _SCEN}, "exactly one of"),
        ({"discrete": {"B": [[1.0]], "C": [[1.0]]}}, r"discrete\.A: missing"),
        (_disc(A=[[0.9, 0.1]]), r"discrete\.A: must have shape \(1, 1\)"),
        (_disc(A=[[0.9, 0.1], [0.0]]), r"discrete\.A: rows have different"),
        (_disc(B=[[1.0]]), r"discrete\.B: must have 2 rows"),
        (_disc(C=[[1.0, 0.0, 0.0]]), r"discrete\.C: must have 2 columns"),
        (_disc(A=[[0.9, float("nan")], [0.0, 0.8]]), r"discrete\.A: contains non-finite"),
        (_disc(B=[[float("inf")], [1.0]]), r"discrete\.B: contains non-finite"),
        (_disc(A=[["a", 0.1], [0.0, 0.8]]), r"discrete\.A: entries must be numbers"),
        (_disc(B=[[1.0], [0.0]], A=[[0.9, 0.0], [0.0, 0.8]]), r"discrete\.B: .*not controllable"),
        (_disc(C=[[0.0, 1.0]]), r"discrete\.C: .*not observable"),
        (_disc(A=[[0.9, 0.1], [0.0, 0.0]]), r"discrete\.A: is singular .*A_inv"),
        (_disc(Ts=0.0), r"discrete\.Ts: sampling period must be positive"),
        ({**_disc(), "bounds": {"u_min": 1.0, "u_max": -1.0}}, r"bounds\.u_min/u_max: need u_min < u_max"),
        ({**_disc(), "bounds": {"y_min": [0.0], "y_max": [0.0]}}, r"bounds\.y_min/y_max"),
        ({**_disc(), "bounds": {"u_max": [1.0, 2.0]}}, r"bounds\.u_max: must have 1 entries"),
        ({**_disc(), "bounds": {"u_max": float("nan")}}, r"bounds\.u_max: contains non-finite"),
        ({**_disc(), "bounds": {"umax": 1.0}}, r"bounds: unknown key\(s\) umax"),
        ({**_disc(), "cost": {"Q": [[1.0, 0.5], [0.0, 1.0]]}}, r"cost\.Q: must be symmetric"),
        ({**_disc(), "cost": {"R": [[0.0]]}}, r"cost\.R: must be positive definite"),
        ({**_disc(), "cost": {"P": [[1.0]]}}, r"cost\.P: must have shape \(2, 2\)"),
        ({**_disc(), "cost": {"P": [[1.0, 0.0], [0.0, -1.0]]}}, r"cost\.P: must be positive semidefinite"),
        ({"quadruple_tank": {"gamma3": 0.5}}, r"quadruple_tank: unknown key\(s\) gamma3"),
        ({"quadruple_tank": {"gamma1": 1.2}}, r"quadruple_tank\.gamma1: valve ratio"),
        ({"quadruple_tank": {"A1": -28}}, r"quadruple_tank\.A1: must be a positive"),
        ({"quadruple_tank": {"T1": "63"}}, r"quadruple_tank\.T1: must be a number"),
        ({"quadruple_tank": {"Ts": -2}}, r"quadruple_tank\.Ts: sampling period"),
        ({"discrete": _GOOD}, r"scenario: preset 'authors' fits the quadruple tank"),
        ({"discrete": _GOOD, "scenario": "nominal"}, r"scenario: unknown preset 'nominal'"),
        ({"discrete": _GOOD, "scenario": {"x0": [1.0]}}, r"scenario\.x0: must have 2 entries"),
        ({"discrete": _GOOD, "scenario": {"disturbance": {"start": -1}}}, r"scenario\.disturbance\.start"),
        ({"discrete": _GOOD, "scenario": {"disturbance": {"amplitude": [1, 2]}}},
         r"scenario\.disturbance\.amplitude: must have 1 entries"),
        ({"discrete": _GOOD, "scenario": {"disturbance": {"decay": -0.5}}}, r"scenario\.disturbance\.decay"),
    ],
)
def test_each_validation_error_names_field(data: object, match: str) -> None:
    with pytest.raises(ModelFileError, match=match):
        model_from_dict(data)


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"discrete": {**_GOOD, "A": [[0.9, 0.1], [0.0, 0.0]]}, "scenario": _SCEN}))
    with pytest.raises(ModelFileError, match=r"bad\.yaml: discrete\.A: is singular"):
        load_model(bad)
    broken = tmp_path / "broken.yaml"
    broken.write_text("discrete: [unclosed\n")
    with pytest.raises(ModelFileError, match=r"broken\.yaml: not valid YAML"):
        load_model(broken)
    with pytest.raises(ModelFileError, match="cannot read model file"):
        load_model(tmp_path / "missing.yaml")
    with pytest.raises(ModelFileError, match="unknown preset"):
        load_model(scenario="nominal")
