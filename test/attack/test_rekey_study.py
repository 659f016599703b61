"""Rekey study (issue 9, "The defence"): output structure and the security facts that must hold.

Quick mode (N = 10, 40 steps) with rekey periods 1 and 5. No timing assertions: the times are
measured on a shared machine; only their presence and sign are checked.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from mpc_privacy_attack.studies.rekey import (
    FIXED_KEY,
    PLAIN,
    QUICK_HORIZONS,
    QUICK_STEPS,
    RekeyStudyError,
    format_table,
    main,
    rekey_study,
    run_rekey_study,
)
from mpc_privacy_plant.models import load_model

PERIODS = (1, 5)
#: The proxy's KKT polish returns the certified optimum of the plain problem, so the recovered
#: plan matches the certified plain solve to rounding (plain H at N = 10 has cond ~1e3: ~1e-13).
#: 1e-6 is the issue's accuracy bar; without the polish, Rζ* + r with the paper's keys
#: (entries up to 1e3, cond(R) ~1e4) is off by ~1e-2 here, so the bound can fail.
ACCURACY = 1e-6


@pytest.fixture(scope="module")
def study() -> dict[str, Any]:
    return run_rekey_study(periods=PERIODS, seed=3, quick=True)


def _rows(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    (horizon,) = result["horizons"]
    return {row["label"]: row for row in horizon["rows"]}


def test_structure_of_the_output(study: dict[str, Any]) -> None:
    assert study["config"]["horizons"] == list(QUICK_HORIZONS)
    assert study["config"]["steps"] == QUICK_STEPS
    (horizon,) = study["horizons"]
    assert horizon["N"] == QUICK_HORIZONS[0]
    rows = _rows(study)
    assert list(rows) == [f"k={k}" for k in PERIODS] + [FIXED_KEY, PLAIN]
    steps = QUICK_STEPS
    for k in PERIODS:
        assert rows[f"k={k}"]["period"] == k
        assert rows[f"k={k}"]["epochs"] == math.ceil(steps / k)
    assert rows[FIXED_KEY]["period"] is None and rows[FIXED_KEY]["epochs"] == 1
    assert "attack" not in rows[PLAIN]
    for label, row in rows.items():
        assert row["steps_ok"] == steps, (label, row["failures"])
        assert row["accuracy_steps"] == steps - horizon["reference_failures"]
        for key in ("proxy_ms", "cloud_ms", "cloud_solve_ms", "total_ms"):
            dist = row[key]
            assert dist["count"] == steps
            assert 0.0 <= dist["median"] <= dist["p95"] <= dist["max"]
        assert row["total_vs_fixed_key"]["of_means"] > 0.0
    # every epoch costs the cloud a new solver: one adoption per epoch
    for k in PERIODS:
        assert rows[f"k={k}"]["cloud_adopt_ms"]["count"] == rows[f"k={k}"]["epochs"]
        assert rows[f"k={k}"]["rekey_ms"]["count"] == rows[f"k={k}"]["epochs"] - 1
    assert rows[FIXED_KEY]["rekey_ms"]["count"] == 0
    json.dumps(study, allow_nan=False)  # JSON-serialisable as is (no NaN/Inf, no numpy scalars)


def test_per_instance_keys_do_not_defeat_the_exact_spectrum_attack(study: dict[str, Any]) -> None:
    att = _rows(study)["k=1"]["attack"]
    assert att["epochs_with_3_instances"] == 0
    # One instance per key suffices: ẽ_a + ẽ_b of a ± row pair is the box width (tank: u 2, y 4),
    # which separates input from output rows; every epoch is broken to rounding (~1e-12 here).
    epochs = _rows(study)["k=1"]["epochs"]
    assert att["exact_spectrum_runs"] == epochs and att["exact_spectrum_broken"] == epochs
    assert att["exact_spectrum_worst_error_broken"] < 1e-8
    assert att["probe_broken"] == epochs and att["probe_refused"] == {}
    assert att["theorem6_estimates"] == 0  # Theorem 6 needs I >= n + 3 instances of one key


def test_period_five_is_broken(study: dict[str, Any]) -> None:
    rows = _rows(study)
    for label in ("k=5", FIXED_KEY):
        att = rows[label]["attack"]
        assert att["exact_spectrum_broken"] >= 1, (label, att["refusals"])
        assert att["exact_spectrum_worst_error_broken"] < 1e-8


def test_accuracy_for_every_period(study: dict[str, Any]) -> None:
    for label, row in _rows(study).items():
        assert row["accuracy_max"] is not None and row["accuracy_max"] < ACCURACY, label


def test_table_and_main(study: dict[str, Any], tmp_path, capsys) -> None:
    table = format_table(study)
    lines = [line for line in table.splitlines() if line.startswith("|")]
    assert len(lines) == 2 + len(PERIODS) + 2  # header, separator, one line per row
    assert len({line.count("|") for line in lines}) == 1
    out = tmp_path / "rekey.json"
    assert main(["--quick", "--periods", "1", "5", "--out", str(out)]) == 0
    assert "affine_permuted" in capsys.readouterr().out
    assert json.loads(out.read_text())["config"]["periods"] == [1, 5]


def test_the_result_file_carries_date_machine_and_commit(study: dict[str, Any], tmp_path) -> None:
    """`make rekey-study` writes doc/results/rekey-study.md (issue 13): header, then the table."""
    from mpc_privacy_attack.studies import render

    machine = study["environment"]["machine"]
    assert machine["cores"] and machine["cpu"] and machine["date"]
    stored = tmp_path / "rekey.json"
    stored.write_text(json.dumps(study))
    md = tmp_path / "rekey-study.md"
    assert render.main(["rekey-study", str(stored), str(md)]) == 0
    text = md.read_text()
    assert text.startswith("# Rekey study")
    for needle in (f"- date: {machine['date']}", f"{machine['cores']} logical cores", str(machine["git_commit"]),
                   "make rekey-study"):
        assert needle in text, needle
    assert format_table(study) in text


@pytest.mark.parametrize("kwargs", [{"periods": ()}, {"periods": (0,)}, {"periods": (2, 2)},
                                    {"horizons": ()}, {"steps": 2}])
def test_bad_parameters_are_refused(kwargs: dict[str, Any]) -> None:
    with pytest.raises(RekeyStudyError):
        run_rekey_study(**kwargs)


def test_rekey_study_with_the_proxy_mechanism() -> None:
    # Moved here from test_attacks_exact_spectrum.py (issue 13: the experiment lives in the rekey
    # study and runs through the in-process pipeline). The proxy's own affine_permuted mechanism
    # ("paper" keys): a fresh key per instance leaves one instance per epoch, and the tank's bound
    # widths (u: 2, y: 4) break every one of them. 1e-8: the attack is exact up to rounding
    # (observed ~1e-12 on the tank's well separated spectrum), as BROKEN_TOL.
    rows = rekey_study(load_model(), 8, periods=(1, 2), steps=6, seed=3)
    by_period = {row["period"]: row for row in rows}
    assert by_period[1]["epochs"] == 6
    assert by_period[1]["broken"] == 6 and by_period[1]["refusals"] == {}
    assert by_period[1]["max_eig_rel_error"] < 1e-8
    assert by_period[2]["epochs"] == 3 and by_period[2]["broken"] == 3
    assert by_period[2]["max_eig_rel_error"] < 1e-8
