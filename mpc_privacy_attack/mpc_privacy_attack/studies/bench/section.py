"""How a bench section plugs in: :class:`Section`, :class:`BenchContext` and the markdown helpers.

A section is a module of this package with a module-level ``SECTION = Section(...)``; the runner
(:mod:`.runner`) finds every such module, so adding a section touches no other file (see
``doc`` of :class:`Section`). No rclpy import.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpc_privacy_attack.studies.bench.config import BenchConfig
from mpc_privacy_plant.models import PlantModel

__all__ = ["BenchContext", "Section", "cell", "md_table", "median_p95"]


@dataclass(frozen=True)
class BenchContext:
    """What a section's ``run`` gets.

    Attributes
    ----------
    config:
        The run's :class:`~mpc_privacy_attack.studies.bench.config.BenchConfig`.
    model:
        The default plant model (quadruple tank).
    backends:
        The bench back-ends installed here (:func:`~mpc_privacy_attack.studies.bench.backends.available_backends`).
    say:
        Progress lines (stderr by default).
    workdir:
        A temporary folder, removed after the run (session output, bags).
    domain_id:
        The claimed DDS domain when a selected section needs ROS, else ``None``.
    """

    config: BenchConfig
    model: PlantModel
    backends: list[str]
    say: Callable[[str], None]
    workdir: Path
    domain_id: int | None = None

    @property
    def quick(self) -> bool:
        """True for the smoke-test preset (``--quick``): sections with sizes of their own use small ones."""
        return self.config.preset == "quick"


@dataclass(frozen=True)
class Section:
    """One section of the bench.

    Attributes
    ----------
    name:
        The ``--sections`` name, the key of its errors and wall time in ``bench.json``, and (by
        convention) the one top-level key ``run`` returns.
    title:
        The markdown heading of its table (``## title``).
    run:
        ``run(ctx) -> dict``: the figures, merged at the top level of ``bench.json``; a
        ``"scaling"`` entry (figure → growth exponent) is merged into ``results["scaling"]``.
        An exception is recorded in ``results["errors"][name]``; the other sections still run.
    table:
        ``table(results) -> list[str]``: markdown lines from the whole ``bench.json`` (called only
        when the section's key is in it).
    order:
        Sort key of the runner and the table (cloud 10, random_n 20, session 30, memory 40).
    needs_ros:
        The section runs ROS nodes: the runner claims a DDS domain (``ctx.domain_id``).
    default:
        Run when no ``--sections`` are given.
    """

    name: str
    title: str
    run: Callable[[BenchContext], dict[str, Any]]
    table: Callable[[dict[str, Any]], list[str]]
    order: int = 100
    needs_ros: bool = False
    default: bool = True


def cell(value: Any, fmt: str = ".3g") -> str:
    """``value`` formatted with ``fmt``; an em dash for ``None``."""
    return "—" if value is None else format(value, fmt)


def median_p95(d: dict[str, Any] | None, fmt: str = ".3g") -> str:
    """``median/p95`` of a distribution dict (an em dash when absent)."""
    if not d:
        return "—"
    return f"{cell(d.get('median'), fmt)}/{cell(d.get('p95'), fmt)}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """A markdown pipe table: the header line, the separator and one line per row (cells ``str``-ed,
    ``|`` escaped)."""
    def line(cells: Sequence[Any]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    return [line(header), "|" + "|".join("---" for _ in header) + "|", *(line(r) for r in rows)]
