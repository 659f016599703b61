"""Ctrl-C and SIGTERM on every installed executable (issue 12).

Each of the five executables (``<prefix>/lib/<pkg>/<exe>``, where ``ros2 run`` finds them) is
started as a process, once stopped by SIGINT, once by SIGTERM, and :data:`DOUBLE_TRIES` times by
two signals 20–200 ms apart (what ``ros2 launch`` does when the terminal already sent Ctrl-C to
the whole process group, or an impatient user). Every try must exit 0 with no ERROR line and no
traceback. The five executables run their tries at the same time (on one domain, so they also talk
to each other: the plant steps against the proxy and the cloud while the signals arrive).
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

EXECUTABLES = {
    ("mpc_privacy_cloud", "cloud"): r"cloud node up",
    ("mpc_privacy_plant", "proxy"): r"activated",
    ("mpc_privacy_plant", "plant"): r"plant node up",
    ("mpc_privacy_attack", "eavesdropper"): r"eavesdropper node up",
    ("mpc_privacy_attack", "recorder"): r"recorder node up",
}
#: Tries with a second signal per executable (the issue asks for 20).
DOUBLE_TRIES = 20
#: The second signal follows the first after a delay drawn uniformly from this range, in seconds.
SECOND_DELAY = (0.020, 0.200)
#: Seconds a process may take to come up (2 cores shared by the five series) and to exit.
START_TIMEOUT, EXIT_TIMEOUT = 60.0, 30.0


def _executable(pkg: str, exe: str) -> Path:
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix(pkg)) / "lib" / pkg / exe


def _plan(seed: int) -> list[tuple[signal.Signals, signal.Signals | None, float]]:
    """(first signal, second signal or None, delay) of every try of one executable."""
    rng = random.Random(seed)
    pairs = [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGTERM),
             (signal.SIGINT, signal.SIGTERM), (signal.SIGTERM, signal.SIGINT)]
    plan: list[tuple[signal.Signals, signal.Signals | None, float]] = [
        (signal.SIGINT, None, 0.0), (signal.SIGTERM, None, 0.0)]
    plan += [(*pairs[i % len(pairs)], rng.uniform(*SECOND_DELAY)) for i in range(DOUBLE_TRIES)]
    return plan


def _one_try(cmd: list[str], ready: str, first: signal.Signals, second: signal.Signals | None,
             delay: float) -> str | None:
    """Start ``cmd``, wait for the ``ready`` log line, send the signal(s); the failure text or None."""
    proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    out = b""
    try:
        assert proc.stdout is not None
        os.set_blocking(proc.stdout.fileno(), False)
        deadline = time.monotonic() + START_TIMEOUT
        while not re.search(ready.encode(), out):
            chunk = proc.stdout.read()
            if chunk:
                out += chunk
            elif proc.poll() is not None or time.monotonic() > deadline:
                return f"never came up (exit {proc.poll()}): {out.decode(errors='replace')[-2000:]}"
            else:
                time.sleep(0.02)
        os.killpg(proc.pid, first)
        if second is not None:
            time.sleep(delay)
            try:
                os.killpg(proc.pid, second)
            except ProcessLookupError:  # already gone: the second signal came after the exit
                pass
        os.set_blocking(proc.stdout.fileno(), True)
        rest, _ = proc.communicate(timeout=EXIT_TIMEOUT)
        out += rest
    except subprocess.TimeoutExpired:
        return f"did not exit within {EXIT_TIMEOUT} s"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = out.decode(errors="replace")
    what = f"{first.name}" + (f" + {second.name} after {delay * 1e3:.0f} ms" if second else "")
    if proc.returncode != 0 or "ERROR" in text or "Traceback" in text:
        return f"{what}: exit {proc.returncode}\n{text[-3000:]}"
    return None


def _series(pkg: str, exe: str, ready: str, seed: int, tmp: Path) -> list[str]:
    failures = []
    for i, (first, second, delay) in enumerate(_plan(seed)):
        cmd = [str(_executable(pkg, exe))]
        if exe == "recorder":
            cmd += ["--ros-args", "-p", f"bag_path:={tmp / f'bag{i}'}"]
        failure = _one_try(cmd, ready, first, second, delay)
        if failure:
            failures.append(f"{exe} try {i}: {failure}")
    return failures


#: Signals sent this long after the process installed its stop handlers, before its node is up:
#: during the imports of rclpy and of the node module (0.1–0.8 s here). What comes before the
#: handlers — the interpreter's own start-up and the console script's ``importlib.metadata``
#: import, ~70 ms on an idle machine and several times that on a loaded one — runs no project code:
#: a signal there is Python's default (KeyboardInterrupt), and is not tried. The handlers' moment is
#: read from the kernel, not guessed from a clock: Python itself catches SIGINT from its start, but
#: SIGTERM only once :func:`~mpc_privacy_cloud.ros.main.handle_stop_signals` has run.
EARLY_DELAYS = (0.0, 0.1, 0.3)
HANDLER_TIMEOUT = 20.0


def _catches_sigterm(pid: int) -> bool | None:
    """Whether process ``pid`` has a SIGTERM handler (``SigCgt`` of /proc/PID/status); None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    for line in status.splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGTERM - 1)))
    return None


def _early_try(cmd: list[str], delay: float) -> str | None:
    """Start ``cmd``; ``delay`` s after it installed its stop handlers (node not up yet), send SIGINT;
    the failure text or None."""
    proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    deadline = time.monotonic() + HANDLER_TIMEOUT
    while not _catches_sigterm(proc.pid):
        if proc.poll() is not None or time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
            text = out.decode(errors="replace")[-3000:]
            return f"no stop handler within {HANDLER_TIMEOUT} s (exit {proc.returncode})\n{text}"
        time.sleep(0.002)
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=EXIT_TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        return f"SIGINT {delay} s after the handlers: did not exit within {EXIT_TIMEOUT} s"
    text = out.decode(errors="replace")
    if proc.returncode != 0 or "ERROR" in text or "Traceback" in text:
        return f"SIGINT {delay} s after the handlers: exit {proc.returncode}\n{text[-3000:]}"
    return None


@pytest.mark.parametrize("pkg, exe", list(EXECUTABLES))
def test_a_signal_during_the_start_up_imports_is_a_clean_stop(pkg, exe, tmp_path):
    """The console scripts handle stop signals before they import rclpy and the node module
    (ros_main.run_executable): a Ctrl-C while a node is still starting exits 0 with no traceback
    (before, a KeyboardInterrupt traceback and exit -2, e.g. under ros2 launch when another node
    fails at once and the launch shuts everything down)."""
    failures = []
    for i, delay in enumerate(EARLY_DELAYS):
        cmd = [str(_executable(pkg, exe))]
        if exe == "recorder":
            cmd += ["--ros-args", "-p", f"bag_path:={tmp_path / f'bag{i}'}"]
        failure = _early_try(cmd, delay)
        if failure:
            failures.append(failure)
    assert not failures, "\n\n".join(failures)


def test_every_executable_exits_cleanly_on_sigint_sigterm_and_a_second_signal(tmp_path):
    with ThreadPoolExecutor(max_workers=len(EXECUTABLES)) as pool:
        futures = [pool.submit(_series, pkg, exe, ready, seed, tmp_path)
                   for seed, ((pkg, exe), ready) in enumerate(EXECUTABLES.items())]
        failures = [f for future in futures for f in future.result()]
    assert not failures, "\n\n".join(failures)
    bags = sorted(tmp_path.glob("bag*"))
    assert len(bags) == DOUBLE_TRIES + 2 and all((b / "metadata.yaml").is_file() for b in bags), bags
