"""Smoke tests of the plots (mpc_privacy_attack.studies.plots) and of the paper's Figures 1–4 (figures.run_figures)."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from mpc_privacy_attack.studies import plots
from mpc_privacy_attack.studies.plots import PlotError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, after checking the PNG signature."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def assert_drawn_png(path: Path) -> None:
    """A real PNG of a few hundred pixels each way whose pixels are not all one colour."""
    from matplotlib.image import imread

    assert path.is_file() and path.stat().st_size > 5_000  # an empty 150-dpi canvas compresses to < 5 kB
    width, height = png_size(path)
    assert width >= 400 and height >= 300
    pixels = imread(path)
    assert pixels.shape[:2] == (height, width)
    assert float(np.std(pixels[..., :3])) > 0.01  # something was drawn on the white canvas


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


def test_plot_functions_write_pngs(tmp_path: Path, rng: np.random.Generator) -> None:
    pyplot_before = "matplotlib.pyplot" in sys.modules
    fignums_before = sys.modules["matplotlib.pyplot"].get_fignums() if pyplot_before else None
    K = 60
    t = np.arange(K)
    y = np.column_stack([np.exp(-t / 20), -np.exp(-t / 30)])
    u = np.clip(rng.normal(size=(K, 2)), -1, 1)
    true = np.array([0.968, 0.978, 0.950, 0.964], dtype=complex)
    made = [
        plots.outputs_inputs(y, u, 2.0, tmp_path / "oi.png", title="t", y_bounds=(-2, 2),
                             u_bounds=(np.array([-1.0, -1.0]), np.array([1.0, np.inf]))),
        plots.eigenvalues_unit_circle(true, {"a": true + 0.01j, "b": np.array([0.5, 0.97 + 0.02j])},
                                      tmp_path / "eig.png", title="eig"),
        plots.eigenvalues_unit_circle(np.zeros(0), {"only estimates": true}, tmp_path / "eig_no_truth.png"),
        plots.error_vs_instances({"x": ([1, 2, 3], [1.0, 0.1, 0.0]), "y": ([2, 4], [0.5, np.nan])},
                                 tmp_path / "evi.png"),
        plots.outputs_by_horizon({5: y, 20: 0.5 * y}, 2.0, tmp_path / "sub" / "fig1.png", y_bounds=(-2, 2)),
        plots.errors_vs_horizon([5, 10, 20], [1.0, 0.2, None], [2.0, 0.3, 0.04], [0.8, 0.7, 0.5],
                                tmp_path / "fig2.png"),
        plots.zeros_vs_horizon([5, 10, 20], [np.array([-4.0, 0.2]), np.array([1.1 + 0.1j, 1.1 - 0.1j]),
                                             np.array([1.03, 0.9])], np.array([1.026, 0.893]),
                               tmp_path / "fig3.png"),
        plots.theorem6_eigs({20: true * 0.99, 5: true[::-1] * 1.01}, true, tmp_path / "fig4.png"),
    ]
    for path in made:
        assert isinstance(path, Path)
        assert_drawn_png(path)
    # No pyplot global state: either pyplot was never imported, or its figure list is unchanged.
    if pyplot_before:
        assert sys.modules["matplotlib.pyplot"].get_fignums() == fignums_before
    else:
        assert "matplotlib.pyplot" not in sys.modules


@pytest.mark.parametrize("call, message", [
    (lambda p: plots.outputs_inputs(np.zeros((5, 2)), np.zeros((4, 2)), 2.0, p), "same number of steps"),
    (lambda p: plots.outputs_inputs(np.zeros((5, 2)), np.zeros((5, 2)), 0.0, p), "Ts"),
    (lambda p: plots.outputs_inputs(np.zeros((5, 2)), np.zeros((5, 2)), 2.0, p, y_bounds=(0, [1, 2, 3])),
     "y_bounds"),
    (lambda p: plots.eigenvalues_unit_circle(np.zeros(0), {}, p), "nothing to plot"),
    (lambda p: plots.eigenvalues_unit_circle([np.nan], {}, p), "non-finite"),
    (lambda p: plots.error_vs_instances({"a": ([1, 2], [0.0, -1.0])}, p), "positive finite"),
    (lambda p: plots.error_vs_instances({"a": ([1, 2], [0.1])}, p), "2 instance counts"),
    (lambda p: plots.errors_vs_horizon([5, 6], [1.0], [1.0, 2.0], [1.0, 2.0], p), "horizons"),
    (lambda p: plots.zeros_vs_horizon([5], [], [1.0], p), "zero sets"),
    (lambda p: plots.outputs_by_horizon({5: np.zeros((3, 2)), 20: np.zeros((3, 1))}, 2.0, p), "same number"),
    (lambda p: plots.theorem6_eigs({}, [0.9], p), "by_N"),
])
def test_bad_input_is_refused(tmp_path: Path, call, message: str) -> None:
    path = tmp_path / "x.png"
    with pytest.raises(PlotError, match=message):
        call(path)
    assert not path.exists()


def test_only_png_is_written(tmp_path: Path) -> None:
    with pytest.raises(PlotError, match="png"):
        plots.error_vs_instances({"a": ([1], [0.5])}, tmp_path / "x.pdf")


def test_foreign_session_folder_is_not_overwritten(tmp_path: Path) -> None:
    from mpc_privacy_attack.studies.figures import FiguresError, run_figures

    foreign = tmp_path / "sessions" / "N5"
    foreign.mkdir(parents=True)
    (foreign / "notes.txt").write_text("not a session")
    with pytest.raises(FiguresError, match="not a finished session"):
        run_figures(tmp_path, quick=True, progress=False)
    assert (foreign / "notes.txt").read_text() == "not a session"


def _finite_numbers(value) -> list[float]:
    if isinstance(value, dict):
        return [x for v in value.values() for x in _finite_numbers(v)]
    if isinstance(value, list):
        return [x for v in value for x in _finite_numbers(v)]
    return [value] if isinstance(value, int | float) and not isinstance(value, bool) else []


@pytest.mark.ros
@pytest.mark.slow
def test_run_figures_quick(tmp_path: Path) -> None:
    from mpc_privacy_attack.studies.figures import FILES, run_figures

    result = run_figures(tmp_path, quick=True, progress=False)
    for name in FILES.values():
        assert_drawn_png(tmp_path / name)
    stored = json.loads((tmp_path / "figures.json").read_text())  # strict JSON: NaN would be written as NaN
    assert all(np.isfinite(_finite_numbers(stored)))
    assert result["fig2"] == stored["fig2"]

    fig1 = stored["fig1"]["sessions"]
    assert set(fig1) == {"5", "20"}
    for N, entry in fig1.items():
        y = np.asarray(entry["y"])
        assert y.shape == (100, 2) and np.all(np.isfinite(y))
        # The session's rmse (from the plant's log) and ours (from the bag) measure the same
        # trajectory; the bag stores float64, so they agree to rounding.
        assert entry["rmse"] == pytest.approx(entry["rmse_from_bag"], rel=1e-9)
        assert entry["paper_rmse"] == stored["paper"]["rmse"][N]
        t6 = entry["theorem6"]
        assert t6 is not None and len(t6["eig"]) == 4 and t6["instances_used"] > 4

    fig2 = stored["fig2"]
    assert fig2["N"] == [5, 10, 15, 20]
    for key in ("eps_A", "eps_B", "eps_Y"):
        values = np.asarray(fig2[key], dtype=float)
        assert np.all(np.isfinite(values)) and np.all(values > 0)
        assert np.all(np.diff(values) < 0)  # Theorem 4's relations tighten as N grows (Ȳ − Y_N ∝ A^N)
    # Sharper than the paper: the exact relations recover A up to rounding. The matrices they are
    # solved with, [A^-1 B ... A^-J B], have condition numbers ≈ 30–110 here (cond_ratio_K ≥ 0.009),
    # so rounding gives ≲ 1e2·eps ≈ 1e-14 (measured ≤ 2e-12); 1e-8 only fails if the relations do.
    assert max(fig2["eps_A_exact"][1:]) < 1e-8
    assert len(stored["fig3"]["zeros"]) == 4
    assert stored["fig4"]["paper_spec_A"] == [0.968, 0.978, 0.950, 0.964]

    # `make figures` writes doc/results/figures.md from figures.json (issue 13): date, machine, commit
    from mpc_privacy_attack.studies.figures import format_markdown

    text = format_markdown(stored)
    env = stored["environment"]
    for needle in (f"- date: {env['date']}", f"{env['cores']} logical cores", str(env["git_commit"]), "make figures",
                   *(f"e{N} = {v:.3f}" for N, v in stored["fig1"]["rmse"].items()), FILES["fig1"]):
        assert needle in text, needle
