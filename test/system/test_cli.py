"""The ``mpc-privacy`` command line: every subcommand of design.md, with its options."""

from __future__ import annotations

import pytest

from mpc_privacy_attack.system.cli import build_parser, figures_summary


def test_session_defaults_are_the_design():
    args = build_parser().parse_args(["session", "--out", "x"])
    assert (args.mechanism, args.horizon, args.steps, args.seed, args.model, args.scenario) == (
        "affine_permuted", 20, 500, None, None, None)
    assert args.solver == "clarabel"


@pytest.mark.parametrize("argv", [
    ["session", "--model", "m.yaml", "--scenario", "paper", "--mechanism", "dense", "--rekey-every", "5",
     "--horizon", "50", "--steps", "10", "--seed", "3", "--out", "d"],
    ["analyze", "bag", "--out", "d", "--truth", "default"],
    ["figures", "--out", "d", "--quick"],
    ["bench", "--out", "f.json"],
    ["rekey-study", "--out", "f.json", "--quick"],
])
def test_every_subcommand_parses(argv):
    assert build_parser().parse_args(argv).command == argv[0]


def test_unknown_mechanism_is_refused(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["session", "--mechanism", "rot13", "--out", "d"])
    assert "invalid choice" in capsys.readouterr().err


def test_figures_summary_puts_ours_beside_the_paper():
    result = {
        "paper": {"rmse": {"5": 0.67}, "eps_A_eps_B_below_at_N50": 0.05, "zeros_rel_error_below_at_N50": 0.1},
        "fig1": {"rmse": {"5": 0.6286}},
        "fig2": {"at_N": 50, "eps_A_at_N": 0.0413, "eps_B_at_N": 0.0479},
        "fig3": {"at_N": 50, "zeros_rel_error_at_N": [0.105, 0.059]},
        "fig4": {"by_N": {"5": {"eig_rel_error": 0.048}}},
        "files": {"fig1": "a.png"},
    }
    text = figures_summary(result)
    assert "e5 = 0.629 | e5 = 0.67" in text and "0.041, 0.048 | < 0.05" in text and "a.png" in text
