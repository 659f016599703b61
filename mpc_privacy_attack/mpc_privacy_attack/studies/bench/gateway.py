"""Bench section ``gateway`` (issue 14): what the two-domain gateway costs per MPC step.

The same session (quadruple tank, ``affine_permuted``, same seed, same key, same instances) runs
with every node on one DDS domain (``single_domain``, the layout before issue 14) and with the
proxy as the gateway between the plant domain and the cloud domain, in alternation (so that a
drift of the machine's load affects both alike). The figure is the plant's step latency (state
published to input received, :attr:`PlantLog.latency`), median and p95 of every step of every
run of a layout, and the added median per step. Goal: at most 0.2 ms per step added.

Why the gateway may cost something at all: the proxy's cloud-facing endpoints live in a second
participant, so an instance leaves through another participant's writer and the solution comes
back through another reader; within one process both are intra-process deliveries either way.
"""

from __future__ import annotations

from typing import Any

from mpc_privacy_attack.studies.bench.section import BenchContext, Section, md_table
from mpc_privacy_attack.studies.bench.stats import dist
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.ros.domains import resolve_domain_pair

#: Goal of issue 14: the gateway adds at most this much to the median step latency (ms).
GOAL_MS = 0.2


def run(ctx: BenchContext) -> dict[str, Any]:
    """Run ``rounds`` pairs of sessions (one domain, two domains) and compare their step latencies."""
    steps, rounds, horizon = (40, 2, 5) if ctx.quick else (300, 3, 20)
    plant_domain, cloud_domain = resolve_domain_pair(ctx.domain_id, None)
    ctx.say(f"bench: gateway ({rounds} x 2 sessions of {steps} steps, N = {horizon}; domains {plant_domain}, "
            f"{cloud_domain})")
    latency: dict[str, list[float]] = {"one_domain": [], "two_domains": []}
    runs: dict[str, list[dict[str, Any]]] = {"one_domain": [], "two_domains": []}
    for r in range(rounds):
        for layout in ("one_domain", "two_domains"):
            kept: dict[str, list[float]] = {}
            config = SessionConfig(horizon=horizon, steps=steps, seed=7, domain_id=plant_domain,
                                   cloud_domain_id=None if layout == "one_domain" else cloud_domain,
                                   single_domain=layout == "one_domain", progress=False, record=False,
                                   eavesdrop=False)
            def keep(nodes: dict[str, Any], kept: dict[str, list[float]] = kept) -> None:
                kept.update(latency=list(nodes["plant"].log.latency))

            summary = run_session(config, ctx.workdir / f"gateway-{layout}-{r}", model=ctx.model, observer=keep)
            latency[layout] += kept["latency"]
            runs[layout].append({"steps": summary["steps"], "fallbacks": summary["fallbacks"],
                                 "step_latency_ms": dist(kept["latency"])})
    one, two = dist(latency["one_domain"]), dist(latency["two_domains"])
    added = None if one["median"] is None or two["median"] is None else two["median"] - one["median"]
    # The paired difference of each round (its two sessions ran back to back): robust to a load drift.
    by_round = [b["step_latency_ms"]["median"] - a["step_latency_ms"]["median"]
                for a, b in zip(runs["one_domain"], runs["two_domains"], strict=True)]
    return {"gateway": {"steps": steps, "rounds": rounds, "horizon": horizon, "one_domain": one, "two_domains": two,
                        "added_ms_per_step": added, "added_ms_per_step_by_round": by_round, "goal_ms": GOAL_MS,
                        "within_goal": added is not None and added <= GOAL_MS, "runs": runs}}


def table(results: dict[str, Any]) -> list[str]:
    """The two layouts' step latencies and the difference."""
    sec = results["gateway"]

    def ms(v: float | None) -> str:
        return "—" if v is None else f"{v:.3f}"

    rows = [["one domain (no boundary)", ms(sec["one_domain"]["median"]), ms(sec["one_domain"]["p95"]), ""],
            ["two domains (the gateway)", ms(sec["two_domains"]["median"]), ms(sec["two_domains"]["p95"]),
             f"{ms(sec['added_ms_per_step'])} (goal ≤ {sec['goal_ms']})"]]
    rounds = ", ".join(ms(v) for v in sec.get("added_ms_per_step_by_round", []))
    return [f"{sec['rounds']} × 2 sessions of {sec['steps']} steps, N = {sec['horizon']}, alternating:", "",
            *md_table(["layout", "step latency ms median", "p95", "added median ms/step"], rows), "",
            f"Added median per round (two domains − one domain, back to back): {rounds} ms."]


SECTION = Section(name="gateway", title="The two-domain gateway (issue 14): session latency", run=run, table=table,
                  order=60, needs_ros=True, default=True)
