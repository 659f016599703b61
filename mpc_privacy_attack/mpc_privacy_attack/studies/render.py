"""``python -m mpc_privacy_attack.studies.render KIND JSON MARKDOWN``: the markdown of a stored result.

``KIND`` is ``bench``, ``rekey-study`` or ``figures``; the JSON is what the command wrote
(``runs/bench.json``, ``runs/rekey_study.json``, ``runs/figures/figures.json``), and the
markdown starts with the date, machine and git commit recorded at measurement time
(:mod:`mpc_privacy_attack.studies.results`). The Makefile targets call it after each command.
No rclpy import.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mpc_privacy_attack.studies.bench import format_table as bench_markdown
from mpc_privacy_attack.studies.figures import format_markdown as figures_markdown
from mpc_privacy_attack.studies.rekey import format_markdown as rekey_markdown
from mpc_privacy_attack.studies.results import write

__all__ = ["RENDERERS", "main"]

#: Result kind → markdown of its stored JSON.
RENDERERS: dict[str, Callable[[dict[str, Any]], str]] = {
    "bench": bench_markdown, "rekey-study": rekey_markdown, "figures": figures_markdown,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Render ``JSON`` of ``KIND`` to ``MARKDOWN``; returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m mpc_privacy_attack.studies.render",
                                 description="the markdown of a stored bench / rekey-study / figures result")
    ap.add_argument("kind", choices=sorted(RENDERERS))
    ap.add_argument("json", type=Path)
    ap.add_argument("markdown", type=Path)
    args = ap.parse_args(argv)
    write(args.markdown, RENDERERS[args.kind](json.loads(args.json.read_text())))
    print(f"written {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
