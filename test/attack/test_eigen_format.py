"""Complex eigenvalues are printed as complex numbers everywhere (issue 12): report.md, report.json,
the command's output and the figures' legends, all through mpc_privacy_attack.eigen_format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.eigen_format import eig_pairs, format_complex, format_eigenvalues, from_pairs
from mpc_privacy_attack.studies import plots

#: A plant with a complex pair 0.95 ± 0.25j and a real eigenvalue 0.8; CB = 2 ≠ 0 (n = 3: the exact
#: spectrum attack needs N >= 2n + 1 = 7).
MODEL_YAML = """\
discrete:
  A: [[0.95, 0.25, 0.0], [-0.25, 0.95, 0.0], [0.0, 0.0, 0.8]]
  B: [[1.0], [0.5], [1.0]]
  C: [[1.0, 0.0, 1.0]]
  Ts: 1.0
bounds: {u_min: [-1.0], u_max: [1.0], y_min: [-2.0], y_max: [2.0]}
scenario:
  name: spiral
  x0: [1.0, -1.0, 0.5]
  disturbance: {start: 10, amplitude: [0.5], decay: 0.9}
"""
TRUE_LINE = "0.95000 + 0.25000j, 0.95000 - 0.25000j, 0.80000"


def test_format_complex_shows_the_imaginary_part_and_reals_as_reals() -> None:
    assert format_complex(0.95 + 0.25j) == "0.95000 + 0.25000j"
    assert format_complex(0.95 - 0.25j) == "0.95000 - 0.25000j"
    assert format_complex(0.8) == "0.80000"
    assert format_complex(0.8 + 0j) == "0.80000"
    # An imaginary part that rounds to 0 at the printed precision adds nothing visible ...
    assert format_complex(0.8 + 4e-6j) == "0.80000"
    # ... any larger one is shown, however small.
    assert format_complex(0.8 + 6e-6j) == "0.80000 + 0.00001j"
    assert format_complex(-0.5 - 0.125j, 3) == "-0.500 - 0.125j"
    assert format_complex(complex(0.5, float("nan"))) == "0.50000 + nanj"


def test_format_eigenvalues_reads_complex_arrays_and_json_pairs_alike() -> None:
    eig = np.linalg.eigvals(np.array([[0.95, 0.25, 0.0], [-0.25, 0.95, 0.0], [0.0, 0.0, 0.8]]))
    assert format_eigenvalues(eig, sort=True) == TRUE_LINE
    pairs = eig_pairs(eig)
    assert all(isinstance(v, float) for p in pairs for v in p)
    assert format_eigenvalues(pairs, sort=True) == TRUE_LINE
    assert np.array_equal(from_pairs(pairs), eig)
    assert format_eigenvalues([]) == "none"
    assert format_eigenvalues([0.5, 0.25]) == "0.50000, 0.25000"  # order kept unless sort
    assert format_eigenvalues([[0.5, 0.0], [0.9, 0.0]], sort=True) == "0.90000, 0.50000"


def _capture_figures(monkeypatch) -> list:
    figs: list = []
    real_save = plots._save

    def save(fig, path):
        figs.append(fig)
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    return figs


def _legend_texts(fig) -> list[str]:
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return [t.get_text() for leg in legends for t in leg.get_texts()]


def test_figure_legends_give_complex_values(monkeypatch, tmp_path) -> None:
    figs = _capture_figures(monkeypatch)
    true = np.array([0.95 + 0.25j, 0.95 - 0.25j, 0.8])
    plots.eigenvalues_unit_circle(true, {"exact_spectrum": -true}, tmp_path / "e.png")
    texts = "\n".join(_legend_texts(figs[-1]))
    assert "true λ(A):\n0.950 + 0.250j, 0.950 - 0.250j\n0.800" in texts
    assert "exact_spectrum:\n-0.950 + 0.250j, -0.950 - 0.250j\n-0.800" in texts
    plots.zeros_vs_horizon([5, 10], [np.array([0.5 + 0.1j]), np.array([0.52 + 0.1j])], np.array([0.5 + 0.1j]),
                           tmp_path / "z.png")
    assert any("= 0.500 + 0.100j" in t for t in _legend_texts(figs[-1]))


@pytest.mark.ros
def test_session_and_report_show_imaginary_parts(tmp_path, capsys) -> None:
    from mpc_privacy_attack.system.cli import main as cli_main

    model = tmp_path / "spiral.yaml"
    model.write_text(MODEL_YAML)
    out = tmp_path / "s"
    assert cli_main(["session", "--model", str(model), "--mechanism", "affine_permuted", "--horizon", "8",
                     "--steps", "30", "--seed", "3", "--domain-id", str(TEST_DOMAIN_ID), "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["callback_errors"] == {}
    printed = capsys.readouterr().out
    assert f"true spectrum:      {TRUE_LINE}" in printed
    est_line = next(line for line in printed.splitlines() if line.strip().startswith("estimated spectrum:"))
    assert est_line.count("j") == 2, est_line  # the estimate of the pair is printed as a complex pair

    md = (out / "analysis" / "report.md").read_text()
    assert f"True spectrum: {TRUE_LINE}" in md
    report = json.loads((out / "analysis" / "report.json").read_text())
    assert np.allclose(from_pairs(report["eig_true"]), [0.95 + 0.25j, 0.95 - 0.25j, 0.8], atol=1e-12)
    # The exact-spectrum attack recovers the pair (up to the global sign): its row shows ±0.25000j.
    est = report["attacks"]["exact_spectrum"]
    assert est["eig_rel_error"] < 1e-6
    row = next(line for line in md.splitlines() if line.startswith("| exact_spectrum |"))
    assert "+ 0.25000j" in row and "- 0.25000j" in row, row

    # `mpc-privacy analyze` on the same bag prints the same complex values.
    assert cli_main(["analyze", str(out / "bag"), "--out", str(tmp_path / "a"), "--truth", str(model)]) == 0
    assert f"True spectrum: {TRUE_LINE}" in capsys.readouterr().out
    assert Path(tmp_path / "a" / "eigenvalues.png").exists()
