"""The HTML reports open in headless Chromium: tables and plots render, the console stays clean.

Chromium (the Debian package, ``/usr/bin/chromium``; ``make setup`` installs it when missing,
``.ci/system_packages.sh``) is
driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: commands on fd 3,
answers on fd 4, JSON messages ended by NUL), with the standard library only. Why not playwright:
it would add a pinned package with its own Node driver, whose protocol is tied to the browser
builds playwright downloads (a download we may not do), while the pipe needs no dependency, opens
no port (nothing listens, not even on loopback) and the handful of commands used here
(Target, Page, Runtime, Log, Emulation) are stable protocol.

Checks, per report: the page loads from ``file://`` with no console message of level error or
warning, no uncaught exception and no log entry of level error (a blocked fetch, a broken image
or a CSP violation would be one); the DOM has the expected tables with rows; every ``<img>`` decoded
(``complete`` and ``naturalWidth > 0``); and in the full-page screenshot the region of every plot is
not blank (its pixels vary: a plot has axes, text and marks).
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--hide-scrollbars", "--mute-audio"]
TIMEOUT = 60.0  # seconds for any one protocol answer (a loaded 2-core machine starts Chromium slowly)

# Skipped only off CI where chromium could not be installed (no root); under CI=true a missing
# browser fails the tests (Browser() raises), so CI never passes without this check.
pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists() and os.environ.get("CI") != "true",
                                reason="chromium is not installed (make setup installs it as root)")


class CDPError(RuntimeError):
    """The browser answered a command with an error, or did not answer in time."""


class Browser:
    """Headless Chromium over ``--remote-debugging-pipe`` with one page session."""

    def __init__(self, profile: Path) -> None:
        to_r, self._to_w = os.pipe()
        self._from_r, from_w = os.pipe()
        # Move the child's ends above fd 10 so the dup2 onto 3 and 4 cannot clobber one another.
        hi_r, hi_w = fcntl.fcntl(to_r, fcntl.F_DUPFD, 10), fcntl.fcntl(from_w, fcntl.F_DUPFD, 10)
        os.close(to_r)
        os.close(from_w)

        def child_fds() -> None:
            os.dup2(hi_r, 3)
            os.dup2(hi_w, 4)

        self.proc = subprocess.Popen(
            [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-pipe", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            close_fds=False, preexec_fn=child_fds)
        os.close(hi_r)
        os.close(hi_w)
        self._buf = b""
        self._next = 0
        self.events: list[dict[str, Any]] = []
        self.session = ""

    # -- the wire ------------------------------------------------------------------------------
    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_r], [], [], left)[0]:
                raise CDPError("no answer from chromium in time")
            chunk = os.read(self._from_r, 1 << 20)
            if not chunk:
                raise CDPError(f"chromium closed the pipe: {self.proc.stderr.read().decode(errors='replace')[-2000:]}"
                               if self.proc.poll() is not None and self.proc.stderr else "chromium closed the pipe")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def send(self, method: str, params: dict[str, Any] | None = None, *, session: bool = True) -> dict[str, Any]:
        """Send one command and return its result (events that arrive meanwhile are kept)."""
        self._next += 1
        msg: dict[str, Any] = {"id": self._next, "method": method, "params": params or {}}
        if session and self.session:
            msg["sessionId"] = self.session
        os.write(self._to_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + TIMEOUT
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next:
                if "error" in reply:
                    raise CDPError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def wait_event(self, method: str) -> dict[str, Any]:
        deadline = time.monotonic() + TIMEOUT
        for i, ev in enumerate(self.events):
            if ev.get("method") == method:
                return self.events.pop(i)
        while True:
            ev = self._read_message(deadline)
            if ev.get("method") == method:
                return ev
            self.events.append(ev)

    # -- a page --------------------------------------------------------------------------------
    def open_page(self, width: int = 1280, height: int = 900) -> None:
        targets = self.send("Target.getTargets", session=False)["targetInfos"]
        page = next((t for t in targets if t["type"] == "page"), None)
        target = page["targetId"] if page else self.send("Target.createTarget", {"url": "about:blank"},
                                                          session=False)["targetId"]
        self.session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True},
                                 session=False)["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.send(f"{domain}.enable")
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    def navigate(self, url: str) -> None:
        res = self.send("Page.navigate", {"url": url})
        if res.get("errorText"):
            raise CDPError(f"navigation to {url}: {res['errorText']}")
        self.wait_event("Page.loadEventFired")

    def evaluate(self, expression: str) -> Any:
        res = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in res:
            raise CDPError(f"evaluate: {res['exceptionDetails']}")
        return res["result"].get("value")

    def screenshot(self) -> np.ndarray:
        """A full-page PNG screenshot as an RGB(A) float array (matplotlib's PNG reader)."""
        import matplotlib.image as mpimg

        data = self.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True})["data"]
        return mpimg.imread(io.BytesIO(base64.b64decode(data)), format="png")

    def console_problems(self) -> list[str]:
        """Console messages of level error or warning, uncaught exceptions, log entries of level error."""
        out = []
        for ev in self.events:
            m, p = ev.get("method"), ev.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "warning", "assert"):
                out.append(f"console.{p['type']}: {[a.get('value', a.get('description')) for a in p.get('args', [])]}")
            elif m == "Runtime.exceptionThrown":
                out.append(f"exception: {p.get('exceptionDetails', {}).get('text')}")
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") in ("error", "warning"):
                e = p["entry"]
                out.append(f"log {e.get('level')} ({e.get('source')}): {e.get('text')} {e.get('url', '')}")
        return out

    def close(self) -> None:
        try:
            self.send("Browser.close", session=False)
        except (CDPError, OSError):
            pass  # it may close the pipe before answering; the process is reaped below either way
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._to_w, self._from_r):
            os.close(fd)
        if self.proc.stderr:
            self.proc.stderr.close()


@pytest.fixture
def browser() -> Iterator[Browser]:
    with tempfile.TemporaryDirectory(prefix="h8-chromium-") as profile:
        b = Browser(Path(profile))
        try:
            b.open_page()
            yield b
        finally:
            b.close()


# -- the page checks -------------------------------------------------------------------------------

DOM_PROBE = """(() => {
  const tables = {};
  for (const t of document.querySelectorAll('table.data')) {
    tables[t.dataset.name] = {rows: t.tBodies[0].rows.length, cols: t.tHead.rows[0].cells.length,
                              firstRow: t.tBodies[0].rows.length ? t.tBodies[0].rows[0].innerText : ''};
  }
  const imgs = [...document.querySelectorAll('img.plot')].map(i => {
    const r = i.getBoundingClientRect();
    return {complete: i.complete, naturalWidth: i.naturalWidth, naturalHeight: i.naturalHeight,
            x: r.left + window.scrollX, y: r.top + window.scrollY, w: r.width, h: r.height, alt: i.alt};
  });
  return {title: document.title, tables, imgs, height: document.documentElement.scrollHeight,
          external: [...document.querySelectorAll('[src],[href]')]
                      .map(e => e.getAttribute('src') || e.getAttribute('href'))
                      .filter(u => !u.startsWith('data:') && !u.startsWith('#'))};
})()"""


def _check_page(browser: Browser, html: Path, tables: dict[str, int], plots: int, shot: Path) -> dict[str, Any]:
    """Open ``html`` from disk; assert the tables (name -> minimum rows), ``plots`` decoded and
    non-blank images, no external reference and a clean console; save the screenshot to ``shot``."""
    browser.navigate(html.resolve().as_uri())
    dom = browser.evaluate(DOM_PROBE)
    assert dom["external"] == [], f"the report references outside files: {dom['external']}"
    for name, minimum in tables.items():
        assert name in dom["tables"], f"table {name} missing; present: {sorted(dom['tables'])}"
        assert dom["tables"][name]["rows"] >= minimum, (name, dom["tables"][name])
    assert len(dom["imgs"]) == plots, dom["imgs"]
    for img in dom["imgs"]:
        assert img["complete"] and img["naturalWidth"] > 0 and img["naturalHeight"] > 0, img
        assert img["w"] > 100 and img["h"] > 100, img
    pixels = browser.screenshot()
    import matplotlib.image as mpimg

    mpimg.imsave(shot, pixels)
    assert pixels.shape[0] >= min(dom["height"], 16000) - 2, (pixels.shape, dom["height"])
    rgb = pixels[..., :3]
    for img in dom["imgs"]:
        y0, x0 = int(img["y"]), int(img["x"])
        region = rgb[y0:y0 + int(img["h"]), x0:x0 + int(img["w"])]
        assert region.size, img
        # A blank (one-colour) region has spread 0; a plot has white background, black axes and text,
        # coloured marks: a share of non-white pixels and a spread far above a flat area's.
        assert float(region.std()) > 0.05, (img["alt"], float(region.std()))
        assert float(np.mean(region.min(axis=-1) < 0.9)) > 0.01, img["alt"]
    problems = browser.console_problems()
    assert problems == [], problems
    return dom


# -- study report ----------------------------------------------------------------------------------


def _study(tmp: Path) -> tuple[Path, dict[str, Any]]:
    from mpc_privacy_attack.studies.study import parse_spec, run_study

    spec = parse_spec({"name": "browser-check", "plants": [{"class": "random_stable"}, {"class": "cb_zero"}],
                       "mechanisms": ["affine_permuted", "dense_permuted"], "horizons": [10], "seeds": 2, "steps": 6})
    run = run_study(spec, tmp / "study", serial=True)
    summary = json.loads(Path(run.files["summary"]).read_text())
    return Path(run.files["report"]), summary


def test_study_report_renders_in_chromium(browser: Browser, tmp_path: Path) -> None:
    report, summary = _study(tmp_path)
    ran = summary["rows"] - summary["failed"]
    assert summary["rows"] == 8 and ran > 0, summary
    dom = _check_page(browser, report, {"by_class": 2, "by_plant_mechanism": 4, "cells": 8, "plants": 2},
                      plots=2, shot=tmp_path / "study.png")
    assert dom["title"] == "Study browser-check"
    assert (tmp_path / "study.png").stat().st_size > 10_000


def test_analyze_report_renders_in_chromium(browser: Browser, tmp_path: Path) -> None:
    from mpc_privacy_attack.studies import plots
    from mpc_privacy_attack.studies.report_html import write_analyze_html
    from mpc_privacy_plant.models import load_model

    model = load_model()
    true = np.linalg.eigvals(model.A)
    est = true * (1 + 1e-3)
    fig = plots.eigenvalues_unit_circle(true, {"exact_spectrum": est}, tmp_path / "eigenvalues.png",
                                        title="what the cloud learns")
    from mpc_privacy_attack.eigen_format import eig_pairs

    report = {"bag": str(tmp_path / "bag"), "messages": {"/cloud/qp_instance": 40}, "skipped_messages": {},
              "replay_errors": {}, "mechanisms": ["affine_permuted"], "key_epochs": 1, "instances": 40,
              "attacks": {"exact_spectrum": {"instances_used": 2, "eig_est": eig_pairs(est), "sign_ambiguous": True,
                                             "residuals": {}, "eig_rel_error": 1e-3, "eps_A": None, "eps_B": None}},
              "refusals": {"theorem6": "I >= n+3"}, "eig_true": eig_pairs(true),
              "live_comparison": {"compared": 1, "missing": 0, "max_abs_eig_difference": 0.0, "matches_live": True},
              "figures": [str(fig), str(tmp_path / "missing.png")], "figure_errors": {"outputs_inputs": "no states"}}
    out = write_analyze_html(report, tmp_path / "report.html")
    text = out.read_text()
    assert "missing.png: missing or not a PNG" in text and "no states" in text
    _check_page(browser, out, {"attacks": 1, "refusals": 1}, plots=1, shot=tmp_path / "analyze.png")


def test_console_error_is_caught(browser: Browser, tmp_path: Path) -> None:
    """The check itself: a page that references an outside image (blocked by the report's CSP) and
    logs an error fails it — so a clean console above means something."""
    from mpc_privacy_attack.studies.report_html import Document, Section, render

    html = render(Document("broken", "", [Section("s", "s")]))
    html = html.replace("</body>", '<img src="missing-file.png"><script>console.error("boom")</script></body>')
    page = tmp_path / "broken.html"
    page.write_text(html)
    browser.navigate(page.as_uri())
    browser.evaluate("1")
    problems = browser.console_problems()
    assert any("missing-file.png" in p or "Content Security Policy" in p for p in problems), problems
