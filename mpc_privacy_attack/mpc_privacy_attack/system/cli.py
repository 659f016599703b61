"""``mpc-privacy``: the user's command line (design.md "Command line").

  mpc-privacy session  [--model FILE] [--scenario authors|paper] [--mechanism NAME] [--rekey-every K]
                       [--horizon N] [--steps K] [--seed S] [--solver clarabel|daqp] --out DIR
  mpc-privacy analyze  BAG --out DIR [--truth FILE|default]
  mpc-privacy figures  --out DIR [--quick]
  mpc-privacy bench    --out FILE [--quick]
  mpc-privacy rekey-study --out FILE [--quick]

Every command that starts ROS nodes confines DDS discovery to this host
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless set otherwise) and takes its DDS domain from
``--domain-id``, else ``ROS_DOMAIN_ID``, else a free one it picks (no participant of this host on it;
:mod:`mpc_privacy_cloud.ros.domains`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mpc_privacy_cloud.ros.main import confine_discovery


def _mechanisms() -> tuple[str, ...]:
    from mpc_privacy_plant.mechanisms import MECHANISMS

    return tuple(MECHANISMS)


def _session(args: argparse.Namespace) -> int:
    from mpc_privacy_attack.studies.analyze import analyze_bag
    from mpc_privacy_attack.system.session import SessionConfig, run_session
    from mpc_privacy_plant.models import load_model

    config = SessionConfig(model_file=args.model, scenario=args.scenario, mechanism=args.mechanism,
                           horizon=args.horizon, steps=args.steps, seed=args.seed, rekey_every=args.rekey_every,
                           key_distribution=args.keys, domain_id=args.domain_id, cloud=not args.external_cloud,
                           cloud_solver=args.solver)
    out = Path(args.out)
    if (out / "bag").exists():
        print(f"mpc-privacy: {out / 'bag'} exists; choose another --out", file=sys.stderr)
        return 2
    print(f"session: {config.mechanism}, N = {config.horizon}, K = {config.steps} -> {out}", file=sys.stderr)
    summary = run_session(config, out)
    print(f"session: DDS domain {summary.get('domain_id')}", file=sys.stderr)
    if summary.get("callback_errors"):  # exceptions guarded() caught: {node: {topic: {type: count}}}
        print(f"mpc-privacy: WARNING: callbacks raised exceptions: {json.dumps(summary['callback_errors'])}",
              file=sys.stderr)
    model = load_model(args.model, scenario=args.scenario)
    analyze_bag(out / "bag", out / "analysis", truth=model)
    attack = summary.get("attack") or {}
    print(json.dumps({k: summary[k] for k in ("model", "mechanism", "horizon", "steps", "rmse", "fallbacks",
                                              "constraint_violations", "solution_error")}, indent=2))
    if attack.get("name"):
        from mpc_privacy_attack.eigen_format import format_eigenvalues

        err = attack.get("eig_rel_error")
        print(f"the cloud learned: {attack['name']} after {attack['instances_used']} instances, "
              f"eigenvalue error {'n/a' if err is None else f'{err:.2e}'}")
        print(f"  estimated spectrum: {format_eigenvalues(attack.get('eig_est') or [], sort=True)}")
        print(f"  true spectrum:      {format_eigenvalues(attack.get('eig_true') or [], sort=True)}")
    print(f"summary: {out / 'summary.json'}\nbag:     {out / 'bag'}\nfigures: {out / 'analysis'}")
    return 0


def _analyze(args: argparse.Namespace) -> int:
    from mpc_privacy_attack.bag import BagError
    from mpc_privacy_attack.studies.analyze import analyze_bag
    from mpc_privacy_plant.models import ModelFileError, load_model

    try:
        truth = None
        if args.truth:
            truth = load_model(None if args.truth == "default" else args.truth)
        report = analyze_bag(Path(args.bag), Path(args.out), truth=truth)
    except (BagError, ModelFileError) as exc:
        print(f"mpc-privacy analyze: {exc}", file=sys.stderr)
        return 2
    print((Path(args.out) / "report.md").read_text())
    return 0 if report else 1


def _figures(args: argparse.Namespace) -> int:
    from mpc_privacy_attack.studies.figures import run_figures

    result = run_figures(Path(args.out), quick=args.quick, domain_id=args.domain_id)
    print(figures_summary(result))
    return 0


def figures_summary(result: dict) -> str:
    """The figures' headline numbers beside the paper's (everything else is in figures.json)."""
    paper = result["paper"]
    lines = ["figure | ours | paper"]
    rmse = result["fig1"]["rmse"]
    lines.append("1 rmse e_N | " + ", ".join(f"e{N} = {v:.3f}" for N, v in rmse.items()) + " | "
                 + ", ".join(f"e{N} = {v}" for N, v in paper["rmse"].items()))
    f2, f3 = result["fig2"], result["fig3"]
    lines.append(f"2 ε_A, ε_B at N = {f2['at_N']} | {f2['eps_A_at_N']:.3f}, {f2['eps_B_at_N']:.3f} | "
                 f"< {paper['eps_A_eps_B_below_at_N50']}")
    lines.append(f"3 zero errors at N = {f3['at_N']} | " + ", ".join(f"{e:.3f}" for e in f3["zeros_rel_error_at_N"])
                 + f" | < {paper['zeros_rel_error_below_at_N50']}")
    lines.append("4 Theorem 6 eigenvalue error | " + ", ".join(
        f"N = {N}: {v['eig_rel_error']:.3f}" for N, v in result["fig4"]["by_N"].items()) + " | approximate")
    lines.append("files: " + ", ".join(str(p) for p in result["files"].values()))
    return "\n".join(lines)


def _bench(args: argparse.Namespace) -> int:
    from mpc_privacy_attack.studies.bench import format_table, run_bench

    results = run_bench(Path(args.out), quick=args.quick, domain_id=args.domain_id)
    print(format_table(results))
    return 0


def _rekey_study(args: argparse.Namespace) -> int:
    from mpc_privacy_attack.studies.rekey import format_table, run_rekey_study

    result = run_rekey_study(quick=args.quick)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, default=str))
    print(format_table(result))
    return 0


def _domain_flag(parser: argparse.ArgumentParser) -> None:
    """Add ``--domain-id`` to a command that starts ROS nodes."""
    parser.add_argument("--domain-id", type=int, default=None,
                        help="DDS domain of every node the command starts (default: ROS_DOMAIN_ID, "
                             "else a free domain no participant of this host uses)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mpc-privacy``."""
    parser = argparse.ArgumentParser(prog="mpc-privacy", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("session", help="run plant, proxy, cloud, eavesdropper and recorder in one process")
    s.add_argument("--model", help="YAML model file (default: the built-in quadruple tank)")
    s.add_argument("--scenario", choices=("authors", "paper"), help="scenario preset (default: the model's)")
    s.add_argument("--mechanism", default="affine_permuted", choices=_mechanisms())
    s.add_argument("--rekey-every", type=int, default=None, help="renew the key every K instances")
    s.add_argument("--horizon", type=int, default=20)
    s.add_argument("--steps", type=int, default=500)
    s.add_argument("--seed", type=int, default=None, help="reproducible keys (default: OS entropy)")
    s.add_argument("--keys", default="paper", choices=("paper", "orthogonal"), help="key distribution")
    _domain_flag(s)
    s.add_argument("--solver", default="clarabel", choices=("clarabel", "daqp"),
                   help="the cloud's QP back-end (default: clarabel; daqp needs a positive definite H)")
    s.add_argument("--external-cloud", action="store_true",
                   help="do not start a cloud node: one runs elsewhere on the same domain")
    s.add_argument("--out", required=True)
    s.set_defaults(func=_session)
    a = sub.add_parser("analyze", help="run every applicable attack on a recorded session")
    a.add_argument("bag")
    a.add_argument("--out", required=True)
    a.add_argument("--truth", default=None, help="ground-truth model file for the errors ('default' = built-in)")
    a.set_defaults(func=_analyze)
    f = sub.add_parser("figures", help="regenerate the paper's Figures 1-4")
    f.add_argument("--out", required=True)
    f.add_argument("--quick", action="store_true")
    _domain_flag(f)
    f.set_defaults(func=_figures)
    b = sub.add_parser("bench", help="performance figures")
    b.add_argument("--out", required=True)
    b.add_argument("--quick", action="store_true")
    _domain_flag(b)
    b.set_defaults(func=_bench)
    r = sub.add_parser("rekey-study", help="what time-varying keys defend, and what they cost (issue 9)")
    r.add_argument("--out", required=True)
    r.add_argument("--quick", action="store_true")
    r.set_defaults(func=_rekey_study)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mpc-privacy``."""
    confine_discovery()
    args = build_parser().parse_args(argv)
    from mpc_privacy_cloud.ros.domains import DomainError

    try:
        return int(args.func(args))
    except DomainError as exc:  # a bad --domain-id / ROS_DOMAIN_ID, or no free domain left
        print(f"mpc-privacy: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
