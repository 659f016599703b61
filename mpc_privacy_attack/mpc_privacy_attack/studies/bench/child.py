"""Measurements in a fresh child process (peak memory must not carry this process's), for sections.

No rclpy import (the child imports what it measures).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

from mpc_privacy_attack.studies.bench.config import BenchError

__all__ = ["run_child"]


def run_child(code: str, domain_id: int, *, timeout: float = 900.0,
              what: str = "child") -> tuple[dict[str, Any], float]:
    """Run ``python -c code`` on DDS domain ``domain_id`` (discovery on this host only) and return
    the JSON object of the last stdout line that starts with ``{``, with the child's wall seconds.

    Raises BenchError when the child fails or prints no JSON line (``what`` names it in the message).
    """
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=timeout)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise BenchError(f"{what} failed (exit {proc.returncode}): {proc.stderr[-800:]}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise BenchError(f"{what} printed no JSON line: {proc.stdout[-800:]}")
    return json.loads(lines[-1]), wall
