"""``mpc-privacy``: the user's command line (design.md "Command line").

  mpc-privacy session  [--model FILE] [--scenario authors|paper] [--mechanism NAME] [--rekey-every K]
                       [--horizon N] [--steps K] [--seed S] [--solver clarabel|daqp] --out DIR
  mpc-privacy analyze  BAG [BAG ...] --out DIR [--truth FILE|default]
  mpc-privacy figures  --out DIR [--quick]
  mpc-privacy bench    --out FILE [--quick]
  mpc-privacy rekey-study --out FILE [--quick]
  mpc-privacy certs    --out DIR [--hosts NAME[=IP],...] [--days D] [--keep-ca-key]
  mpc-privacy link-profile --role relay|cloud|eavesdropper|recorder --certs DIR --host NAME
                       --cloud-address IP --out FILE
  mpc-privacy study    SPEC.yaml --out DIR [--scheduler ADDRESS | --workers W | --serial] [--retry-failed]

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

from mpc_privacy_cloud.ros.domains import DomainError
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
                           cloud_solver=args.solver, cloud_domain_id=args.cloud_domain_id,
                           single_domain=args.single_domain, executor=args.executor)
    out = Path(args.out)
    if (out / "bag").exists():
        print(f"mpc-privacy: {out / 'bag'} exists; choose another --out", file=sys.stderr)
        return 2
    print(f"session: {config.mechanism}, N = {config.horizon}, K = {config.steps} -> {out}", file=sys.stderr)
    summary = run_session(config, out)
    print(f"session: DDS domains: plant {summary.get('domain_id')}, cloud {summary.get('cloud_domain_id')}",
          file=sys.stderr)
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
        unmatched = attack.get("eig_unmatched") or 0
        shown = f"inf ({unmatched} eigenvalues unmatched)" if unmatched else ("n/a" if err is None else f"{err:.2e}")
        print(f"the cloud learned: {attack['name']} after {attack['instances_used']} instances, "
              f"eigenvalue error {shown}")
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
        bags = [Path(b) for b in args.bag]
        report = analyze_bag(bags[0] if len(bags) == 1 else bags, Path(args.out), truth=truth)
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
        f"N = {N}: " + ("inf" if v["eig_rel_error"] is None else f"{v['eig_rel_error']:.3f}")
        for N, v in result["fig4"]["by_N"].items()) + " | approximate")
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
    s.add_argument("--cloud-domain-id", type=int, default=None,
                   help="DDS domain of the cloud side: the proxy's cloud-facing node, cloud, eavesdropper, "
                        "cloud-side recorder (default: a free domain other than the plant's); --domain-id is "
                        "the plant side's (plant, proxy, plant-side recorder; never leaves this host)")
    s.add_argument("--single-domain", action="store_true",
                   help="every node on the --domain-id domain (no boundary: the layout before issue 14)")
    s.add_argument("--executor", default=None, choices=("events", "single"),
                   help="rclpy executor of the session: rclpy.experimental.EventsExecutor or "
                        "SingleThreadedExecutor (default: $MPC_PRIVACY_EXECUTOR, else events)")
    s.add_argument("--external-cloud", action="store_true",
                   help="do not start a cloud node: one runs elsewhere on the cloud domain")
    s.add_argument("--out", required=True)
    s.set_defaults(func=_session)
    a = sub.add_parser("analyze", help="run every applicable attack on a recorded session")
    a.add_argument("bag", nargs="+", help="a bag, a session's bag directory (plant/ and cloud/), or the "
                                          "cloud-side and the plant-side bag (the plant-side one is the truth of "
                                          "the loop)")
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
    from mpc_privacy_attack.studies.study import add_parser as add_study_parser

    add_study_parser(sub)  # mpc-privacy study SPEC.yaml --out DIR [--scheduler ADDRESS] (issue 19)
    from mpc_privacy_attack.system.certs import add_certs_parser, add_link_profile_parser

    add_certs_parser(sub)  # mpc-privacy certs --out DIR --hosts plant,cloud (issue 14: the cloud link's TLS)
    add_link_profile_parser(sub)  # mpc-privacy link-profile --role R --certs DIR --host H --cloud-address IP --out F
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mpc-privacy``."""
    confine_discovery()
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except DomainError as exc:  # a bad --domain-id / ROS_DOMAIN_ID, or no free domain left
        print(f"mpc-privacy: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
