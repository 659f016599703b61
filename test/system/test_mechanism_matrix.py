"""Every mechanism with both cloud solvers (issue 12): ``mpc-privacy session`` then ``analyze``.

For each name in ``MECHANISMS`` and each solver the session must finish with no exception and no
exception caught in a callback, and the attack the README's table "Mechanisms and what the cloud
learns" names for that mechanism must have run (an estimate) or refused with the precondition the
table gives ("(needs `…`)"). The table is read from the README itself, so the test fails when the
README promises what the product does not do.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.bag import read_session
from mpc_privacy_attack.studies.analyze import analyze_bag
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_plant.mechanisms import MECHANISMS
from mpc_privacy_plant.models import load_model

pytestmark = [pytest.mark.ros, pytest.mark.slow]

README = Path(__file__).resolve().parents[2] / "README.md"
SOLVERS = ("clarabel", "daqp")
STEPS = 30
#: A mechanism that rekeys at every instance and attacks every key with the row-scaled exact
#: spectrum (≈ 0.7 s per key at N = 9, live and again offline): 3 keys are 3 complete attacks.
STEPS_EVERY_KEY_ATTACKED = 3
#: The table's attack names -> the eavesdropper core's.
ATTACK_NAMES = {"Theorem 1": "theorem1", "Corollary 1": "corollary1", "Corollary 2": "corollary2",
                "Theorem 2": "theorem2", "Theorem 3": "theorem3", "Theorem 6": "theorem6",
                "exact spectrum": "exact_spectrum", "row-scaled exact spectrum": "exact_spectrum",
                "polynomial remark": "polynomial_remark"}
_ATTACK = re.compile(r"^(row-scaled exact spectrum|exact spectrum|Theorem \d|Corollary \d|polynomial remark)"
                     r"(?: \(needs `([^`]+)`\))?")


def readme_table() -> dict[str, list[tuple[str, str | None]]]:
    """``{mechanism: [(core attack name, precondition or None), ...]}`` from the README's table."""
    text = README.read_text(encoding="utf-8")
    section = text.split("## Mechanisms and what the cloud learns", 1)[1].split("\n## ", 1)[0]
    table: dict[str, list[tuple[str, str | None]]] = {}
    previous: list[tuple[str, str | None]] = []
    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        names, live = re.findall(r"`([^`]+)`", cells[0]), cells[2]
        if live.startswith("the same"):
            attacks = previous
        else:
            attacks = []
            for part in live.split(" + "):
                match = _ATTACK.match(part.strip())
                assert match, f"README table: cannot read the attack {part!r} of {names}"
                attacks.append((ATTACK_NAMES[match.group(1)], match.group(2)))
        for name in names:
            table[name] = attacks
        previous = attacks
    return table


TABLE = readme_table()


def test_the_readme_table_names_every_mechanism():
    assert sorted(TABLE) == sorted(MECHANISMS)


def _horizon(attacks: list[tuple[str, str | None]], n: int) -> int:
    """N = 5, or the smallest N at which the table's preconditions let the attacks run (2n + 1)."""
    return max(5, 2 * n + 1) if any(cond == "N >= 2n+1" for _, cond in attacks) else max(5, n + 1)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("mechanism", sorted(MECHANISMS))
def test_session_and_analysis_run_the_attack_the_readme_names(mechanism: str, solver: str, tmp_path: Path):
    model = load_model()
    attacks = TABLE[mechanism]
    steps = STEPS_EVERY_KEY_ATTACKED if mechanism == "affine_permuted_scaled_rekeyed" else STEPS
    config = SessionConfig(mechanism=mechanism, horizon=_horizon(attacks, model.n), steps=steps, seed=3,
                           domain_id=TEST_DOMAIN_ID, progress=False, cloud_solver=solver)
    caught: dict[str, int] = {}

    def observe(nodes: dict[str, Any]) -> None:
        for node in [*nodes["clouds"], *(nodes[k] for k in ("plant", "proxy", "recorder", "eavesdropper"))]:
            if node is not None:
                caught[node.get_name()] = sum(getattr(node, "callback_errors", {}).values())

    summary = run_session(config, tmp_path, model=model, observer=observe)
    assert summary["steps"] == steps
    assert summary.get("callback_errors", {}) == {}
    assert caught and not any(caught.values()), caught
    report = analyze_bag(tmp_path / "bag", tmp_path / "analysis", figures=False)
    # every live estimate is reproduced offline, bit for bit, in order (a key the live node lost in
    # the middle shifts the pairing and shows as a difference; the last instances' estimates may
    # miss the bag when the session stops before the eavesdropper has caught up)
    data = read_session(tmp_path / "bag")
    live = data.estimates
    assert any(r.get("status", 0) == 0 for r in live) or not report["attacks"]
    assert report["live_comparison"]["missing"] == 0, report["live_comparison"]
    assert report["live_comparison"]["max_abs_eig_difference"] == 0.0
    for name, condition in attacks:
        if name in report["attacks"]:
            continue  # it ran: an estimate
        refusal = report["refusals"].get(name)
        assert refusal is not None, f"{mechanism}/{solver}: {name} neither ran nor refused ({report['refusals']})"
        assert condition is not None and f"'{condition}'" in refusal, \
            f"{mechanism}/{solver}: {name} refused for another reason than the README's ({condition}): {refusal}"
        # the refusal went out on /attack/estimate with a status and its reason
        assert any(r["attack"] == name and r.get("status", 0) != 0 for r in live), live
