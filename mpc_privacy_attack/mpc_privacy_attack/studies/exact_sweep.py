"""Every exact attack on random plants of every class: how often exact, refused (by reason), wrong.

Issue 16: an attack may refuse, but it must never present a wrong answer as exact. This sweep draws
plants of every class of :mod:`~mpc_privacy_attack.studies.plant_classes` (distinct / equal /
partially equal box widths with m = p and m != p, asymmetric boxes, CB = 0, CB = CAB = 0,
repeated, clustered, Jordan and complex poles, marginally stable, non-minimal), builds the cloud's
view through the proxy's own mechanisms (``affine_permuted``: ``G̃ = PGR``;
``affine_permuted_scaled``: ``G̃ = DPGR``; eq:gen_trans_param), and runs the exact-spectrum attack
and its row-scaled variant on one and on several instances of one key, with the order unknown (the
live default) and given (side information). An answer counts as

* **exact** when its spectrum is the plant's minimal spectrum (what the data determine, Lemma 1) up
  to the global sign within :data:`EXACT_TOL`;
* **wrong** otherwise (a different number of eigenvalues scores infinite, attacks.metrics.eig_error);
* **refused** when the attack raised :class:`~mpc_privacy_attack.attacks.AttackRefused` (counted by
  its condition).

``python -m mpc_privacy_attack.studies.exact_sweep [--trials K] [--seed S]`` prints the table
(the test ``test/attack/test_plant_classes.py`` runs a few trials per class). No rclpy, no files.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from mpc_privacy_attack.attacks import AttackRefused, AttackResult, eig_error
from mpc_privacy_attack.attacks.exact_spectrum import exact_spectrum_attack
from mpc_privacy_attack.attacks.exact_spectrum_scaled import scaled_exact_spectrum_attack
from mpc_privacy_attack.errors import AttackInputError
from mpc_privacy_attack.studies.plant_classes import PLANT_CLASSES, GeneratedPlant, PlantClassError, make_plant
from mpc_privacy_plant.mechanisms import make_mechanism
from mpc_privacy_plant.mechanisms.dense import DenseMechanism

__all__ = [
    "ATTACKS",
    "CONFIGS",
    "EXACT_TOL",
    "ClassRow",
    "format_table",
    "main",
    "run_sweep",
]

#: An answer is exact when its relative eigenvalue error is below this. Gross failures (a wrong
#: row split reads the inverse system; a wrong order) are O(0.1 … inf). Correct answers carry the
#: rounding of one solve with R̂ (κ(R)·eps ≈ 1e-13) amplified by the conditioning of the spectrum:
#: about 1e-12/(s_n/s_1) through Ho–Kalman, times the eigenvalue condition, and the square root of
#: that for a 2 × 2 Jordan block; with the generator's clustered poles (gap 1e-3) and Jordan blocks
#: this reaches ~1e-5. 1e-3 keeps two orders above that and two below the gross errors.
EXACT_TOL = 1e-3
#: (class, m, p) configurations: every class at its default dimensions, the width classes also
#: with the other of m = p / m != p.
CONFIGS: tuple[tuple[str, int | None, int | None], ...] = (
    *((name, None, None) for name in PLANT_CLASSES),
    ("random_stable", 2, 3), ("equal_widths", 2, 3), ("partial_equal_widths", 2, 3),
    ("partial_equal_widths", 2, 1), ("asymmetric_boxes", 1, 2),
)
#: The exact attacks and the mechanism whose data each reads.
ATTACKS: dict[str, tuple[str, Callable[..., AttackResult]]] = {
    "exact_spectrum": ("affine_permuted", exact_spectrum_attack),
    "scaled_exact_spectrum": ("affine_permuted_scaled", scaled_exact_spectrum_attack),
}
#: Instances of one key per run: one (a key per instance) and several.
INSTANCE_COUNTS = (1, 3)


@dataclass
class ClassRow:
    """Outcome counts of one (class, m, p) configuration over all its runs."""

    label: str
    trials: int = 0
    runs: int = 0
    exact: int = 0
    wrong: int = 0
    refused: Counter = field(default_factory=Counter)
    worst_exact_error: float = 0.0
    wrong_cases: list[str] = field(default_factory=list)
    seconds: float = 0.0


def _horizon(plant: GeneratedPlant) -> int:
    """Lemma 1's horizon ``N ≥ 2n+1`` plus the leading zero Markov parameters, plus one."""
    return 2 * plant.model.n + plant.relative_degree + 1


def _cloud_view(plant: GeneratedPlant, mechanism: str, N: int, instances: int,
                rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    """``(G̃, [ẽ_i])`` of one key of ``mechanism``: the scenario's x0 then random states."""
    model = plant.model
    mech = make_mechanism(mechanism, model, N, distribution="paper", seed=int(rng.integers(2**31)))
    if not isinstance(mech, DenseMechanism):
        raise AttackInputError(f"{mechanism}: the exact attacks read a dense structure (G̃, ẽ)")
    X = [model.x0, *rng.standard_normal((instances - 1, model.n))]
    es = [np.asarray(mech.instance(k, x).e) for k, x in enumerate(X)]
    return np.asarray(mech.structure().G), es


def _score(plant: GeneratedPlant, res: AttackResult) -> float:
    """Eigenvalue error against the minimal spectrum, min over the global sign (inf: wrong count)."""
    eig = np.asarray(res.estimates["eigenvalues"])
    true = plant.minimal_eigenvalues
    return min(eig_error(true, eig), eig_error(true, -eig))


def run_config(name: str, m: int | None, p: int | None, trials: int, rng: np.random.Generator,
               attacks: Sequence[str] = tuple(ATTACKS), orders: Sequence[str] = ("unknown", "given")) -> ClassRow:
    """All runs of one configuration: ``trials`` plants × attacks × instance counts × order modes."""
    label = name if m is None else f"{name} (m={m}, p={p})"
    row = ClassRow(label)
    t0 = time.perf_counter()
    for _ in range(trials):
        try:
            plant = make_plant(name, rng, m=m, p=p)
        except PlantClassError:
            continue
        row.trials += 1
        N = _horizon(plant)
        for attack in attacks:
            mechanism, fn = ATTACKS[attack]
            for instances in INSTANCE_COUNTS:
                G, es = _cloud_view(plant, mechanism, N, instances, rng)
                for mode in orders:
                    n = plant.model.n if mode == "given" else None
                    row.runs += 1
                    try:
                        res = fn(G, es, N=N, n=n)
                    except AttackRefused as exc:
                        row.refused[exc.condition] += 1
                        continue
                    err = _score(plant, res)
                    if err <= EXACT_TOL:
                        row.exact += 1
                        row.worst_exact_error = max(row.worst_exact_error, err)
                    else:
                        row.wrong += 1
                        row.wrong_cases.append(f"{attack}, I={instances}, n {mode}: error {err:.2e}, "
                                               f"order {res.diagnostics.get('order')} of {plant.minimal_order}")
    row.seconds = time.perf_counter() - t0
    return row


def run_sweep(trials: int = 2, seed: int = 0, configs: Sequence[tuple[str, int | None, int | None]] = CONFIGS,
              **kwargs: object) -> list[ClassRow]:
    """:func:`run_config` for every configuration, one generator seeded by ``seed``."""
    rng = np.random.default_rng(seed)
    return [run_config(name, m, p, trials, rng, **kwargs) for name, m, p in configs]  # type: ignore[arg-type]


def format_table(rows: Sequence[ClassRow]) -> str:
    """The per-class markdown table: trials, runs, exact, refused by reason, wrong."""
    lines = ["| class | plants | runs | exact | refused (by reason) | wrong | worst exact error |",
             "|---|---|---|---|---|---|---|"]
    total = ClassRow("all")
    for r in rows:
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(r.refused.items())) or "—"
        lines.append(f"| {r.label} | {r.trials} | {r.runs} | {r.exact} | {sum(r.refused.values())} ({reasons}) | "
                     f"{r.wrong} | {r.worst_exact_error:.1e} |")
        total.trials += r.trials
        total.runs += r.runs
        total.exact += r.exact
        total.wrong += r.wrong
        total.refused.update(r.refused)
        total.worst_exact_error = max(total.worst_exact_error, r.worst_exact_error)
    lines.append(f"| **all** | {total.trials} | {total.runs} | {total.exact} | {sum(total.refused.values())} | "
                 f"{total.wrong} | {total.worst_exact_error:.1e} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run the sweep and print the table (exit status 1 if any answer is wrong)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10, help="plants per configuration (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = run_sweep(args.trials, args.seed)
    print(format_table(rows))
    for r in rows:
        for case in r.wrong_cases:
            print(f"WRONG {r.label}: {case}")
    return 1 if any(r.wrong for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
