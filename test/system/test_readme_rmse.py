"""The README's closed-loop RMSE numbers are what `mpc-privacy session` gives (issue 12).

The README line used to come from ``ClosedLoopResult.rmse`` (y_1 … y_K), while the session's
``summary.json`` (the command a reader runs) and ``mpc-privacy analyze`` average y_0 … y_{K−1}:
for the ``authors`` scenario (x₀ ≠ 0) they differ in the third decimal. These tests pin the README
line to the session's definition and pin the relation between the three paths.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.models import load_model

README = Path(__file__).resolve().parents[2] / "README.md"
HORIZONS = (5, 20, 50)


def _section() -> str:
    text = README.read_text()
    start = text.index("## Closed-loop RMSE")
    return text[start:text.index("\n## ", start + 1)]


def _numbers(pattern: str) -> list[str]:
    match = re.search(pattern, " ".join(_section().split()))
    assert match, f"README's Closed-loop RMSE section does not match {pattern!r}"
    return list(match.groups())


def _session_rmse(y: np.ndarray, K: int) -> float:
    """The session's e_K = ‖(y_0 … y_{K−1})‖₂ / √K (session.build_summary, analyze.analyze_bag)."""
    return float(np.linalg.norm(y[:K]) / math.sqrt(K))


def test_readme_names_the_command() -> None:
    section = _section()
    assert "mpc-privacy session --scenario authors --horizon N --steps 500" in section
    assert "Σ_{k=0}^{K−1}" in section


@pytest.mark.slow
def test_readme_rmse_line_is_the_sessions_definition() -> None:
    num = r"(\d\.\d{4})"
    line = _numbers(rf"`authors` {num} / {num} / {num}, `paper` {num} / {num} / {num}")
    authors_code = _numbers(r"with it, (\d\.\d{3}) / (\d\.\d{3}) / (\d\.\d{3}) \(`authors`\) and "
                            r"(\d\.\d{3}) / (\d\.\d{3}) / (\d\.\d{3}) \(`paper`\)")
    ours, theirs = [], []
    for scenario in ("authors", "paper"):
        model = load_model(scenario=scenario)
        for N in HORIZONS:
            res = run_closed_loop(model, N, 500)
            ours.append(f"{_session_rmse(res.y, 500):.4f}")
            theirs.append(f"{res.rmse_authors:.3f}")
    assert line == ours
    assert authors_code == theirs


@pytest.mark.ros
def test_session_analyze_and_core_rmse_relation(tmp_path) -> None:
    """The session, the analysis of its bag and the core closed loop: one trajectory, two windows."""
    from mpc_privacy_attack.studies.analyze import analyze_bag
    from mpc_privacy_attack.system.session import SessionConfig, run_session

    K, N = 40, 5
    model = load_model(scenario="authors")
    summary = run_session(SessionConfig(scenario="authors", horizon=N, steps=K, seed=4, domain_id=TEST_DOMAIN_ID,
                                        progress=False), tmp_path / "s")
    assert summary["callback_errors"] == {}
    report = analyze_bag(tmp_path / "s" / "bag", tmp_path / "a", figures=False)
    plain = run_closed_loop(model, N, K)
    # The bag's states are the plant's log: the analysis computes the same number from them
    # (the same K float64 outputs, summed in the same order).
    assert report["rmse"] == pytest.approx(summary["rmse"], rel=1e-12)
    # The loop over ROS equals the plain closed loop to the solver's accuracy (|Δy| < 1e-6 on outputs
    # of order 1, test_system_session), so the RMSE agrees to 1e-6 relative.
    assert summary["rmse"] == pytest.approx(_session_rmse(plain.y, K), rel=1e-6)
    # The core's rmse property is the window one step later: K e_core² = K e_session² − ‖y_0‖² + ‖y_K‖².
    shifted = math.sqrt((K * summary["rmse"] ** 2 - plain.y[0] @ plain.y[0] + plain.y[K] @ plain.y[K]) / K)
    assert plain.rmse == pytest.approx(shifted, rel=1e-6)
    # ... which differs visibly for this scenario (y_0 = C x_0 ≠ 0): the README's old number.
    assert abs(plain.rmse - summary["rmse"]) > 1e-3
