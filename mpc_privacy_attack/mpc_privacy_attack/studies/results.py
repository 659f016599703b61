"""Result files written by the commands that measure them (issue 13): ``make figures``, ``make bench``,
``make rekey-study`` each write a markdown file with the date, the machine and the git commit, which
the README links instead of tables copied by hand.

:func:`environment` records where a measurement ran (stored in each study's JSON at measurement
time); :func:`header` turns it into the file's first lines; :func:`write` writes the file.
:mod:`mpc_privacy_attack.studies.render` renders a stored result again. No rclpy import; this
module imports no study (the studies import it).
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["RESULTS_DIR", "environment", "header", "jsonable", "write"]

#: Where the Makefile targets write their markdown (committed, linked from the README).
RESULTS_DIR = Path("doc") / "results"


def _cpu_model() -> str:
    """The CPU model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _git(*args: str) -> str | None:
    """Output of ``git args`` in the repository holding this file (``None`` outside a checkout)."""
    here = Path(__file__).resolve().parent
    try:
        proc = subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def environment() -> dict[str, Any]:
    """Where and when a measurement runs: UTC date, CPU model, logical cores, load average, OS,
    Python, git commit and whether tracked files differ from it (``git_dirty``)."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    try:
        load: list[float] | None = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu": _cpu_model(), "cores": os.cpu_count(), "loadavg": load,
        "os": f"{platform.system()} {platform.release()}", "python": platform.python_version(),
        "git_commit": _git("rev-parse", "HEAD"), "git_dirty": None if status is None else bool(status),
    }


def header(title: str, env: dict[str, Any] | None, command: str) -> list[str]:
    """The first lines of a result file: ``# title``, the command, and the environment of the run."""
    env = env or {}
    commit = env.get("git_commit") or "unknown"
    if env.get("git_dirty"):
        commit += " (with uncommitted changes)"
    load = env.get("loadavg")
    return [f"# {title}", "",
            f"Written by `{command}` — do not edit by hand; run the command again to refresh.", "",
            f"- date: {env.get('date', 'unknown')}",
            f"- machine: {env.get('cpu', 'unknown')}, {env.get('cores', '?')} logical cores"
            + (f", load average {load[0]:.2f} at start" if load else ""),
            f"- system: {env.get('os', '?')}, Python {env.get('python', '?')}",
            f"- git commit: {commit}", ""]


def write(path: Path, text: str) -> Path:
    """Write ``text`` (plus a final newline) to ``path``, creating its folder; return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text.rstrip("\n") + "\n", encoding="utf-8")
    return path


def jsonable(obj: Any) -> Any:
    """``obj`` as strict JSON data: string keys, lists for tuples and arrays, numpy scalars as Python
    numbers, NaN and ±inf as ``None`` (what every study writes)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
