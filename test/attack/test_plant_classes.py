"""Issue 16: no exact attack presents a wrong answer as exact, on random plants of every class.

The plants come from the one generator of the project (``studies.plant_classes``: distinct / equal
/ partially equal box widths with m = p and m != p, asymmetric boxes, CB = 0, CB = CAB = 0,
repeated, clustered, Jordan and complex poles, marginally stable, non-minimal); the runs and the
scoring from ``studies.exact_sweep`` (the exact-spectrum attack on ``affine_permuted`` data and the
row-scaled attack on ``affine_permuted_scaled`` data, one and three instances of one key, the
order unknown and given). An answer is wrong when its spectrum is not the plant's minimal
spectrum up to the global sign within ``EXACT_TOL`` (a wrong number of eigenvalues scores inf);
the justification of that bound is in ``exact_sweep``. The larger sweep:
``python -m mpc_privacy_attack.studies.exact_sweep --trials 10``.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_attack.studies.exact_sweep import CONFIGS, ClassRow, format_table, run_config
from mpc_privacy_attack.studies.plant_classes import PLANT_CLASSES

TRIALS = 1  # plants per configuration and attack (the run-time budget of the suite)
GENERIC = ("random_stable", "random_stable_m_ne_p", "complex_pairs", "non_minimal", "asymmetric_boxes")


@pytest.fixture(scope="module")
def rows() -> list[ClassRow]:
    rng = np.random.default_rng(16)
    out = [run_config(name, m, p, TRIALS, rng, attacks=("exact_spectrum",)) for name, m, p in CONFIGS]
    # The row-scaled attack with the order unknown (the live default), every configuration.
    out += [run_config(name, m, p, TRIALS, rng, attacks=("scaled_exact_spectrum",), orders=("unknown",))
            for name, m, p in CONFIGS]
    for r in out[len(CONFIGS):]:
        r.label = f"{r.label} [scaled]"
    print("\n" + format_table(out))
    return out


def test_every_class_is_covered(rows: list[ClassRow]) -> None:
    covered = {r.label.split(" ")[0] for r in rows if r.trials}
    assert covered == set(PLANT_CLASSES)


def test_no_wrong_answer_is_labelled_exact(rows: list[ClassRow]) -> None:
    wrong = [f"{r.label}: {case}" for r in rows for case in r.wrong_cases]
    assert not wrong, "\n".join(wrong)


def test_the_attacks_still_answer(rows: list[ClassRow]) -> None:
    # Zero wrong answers must not come from refusing everything: on generic plants (distinct
    # widths) the exact-spectrum attack answers every run exactly.
    for r in rows[:len(CONFIGS)]:
        if r.label in GENERIC:
            assert r.exact == r.runs, f"{r.label}: {r.exact} exact of {r.runs} ({dict(r.refused)})"
