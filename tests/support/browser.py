"""Test helper: drive a real headless Chromium over the Chrome DevTools Protocol (CDP).

`Chromium` starts Debian's chromium with a fresh profile and loopback-only debugging port;
`Chromium.load(url)` opens a page in a new tab, waits until every Plotly graph has been drawn,
and returns what the page logged (console errors, uncaught exceptions, failed loads), the result
of a JavaScript check of every `.js-plotly-plot`, and a full-page PNG screenshot.
"""
from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from websockets.sync.client import connect

from support.paths import REPO

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    # WebGL (3D surfaces) without a GPU: software rendering, which headless Chromium no longer
    # enables on its own
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--disable-extensions",
    "--remote-debugging-address=127.0.0.1",
    "--remote-debugging-port=0",
    "--window-size=1400,1000",
]

# Runs in the page: for every Plotly graph, how many traces it has and how many data points they
# hold, and whether plotly.js finished drawing it (gl scenes get a canvas, 2D plots an svg).
PLOT_CHECK_JS = r"""
(() => {
  const out = [];
  for (const el of document.querySelectorAll('.js-plotly-plot')) {
    const data = el._fullData || [];
    let points = 0;
    for (const t of data) {
      for (const k of ['x', 'y', 'z', 'values', 'dimensions', 'cells', 'source']) {
        const v = t[k];
        if (v == null) continue;
        if (typeof v === 'string') { points += v.length > 0 ? 1 : 0; }
        else if (v.length !== undefined) { points += v.length; }
        else if (v.values !== undefined) { points += v.values.length; }
      }
    }
    const scenes = Object.keys(el._fullLayout || {}).filter(k => /^scene\d*$/.test(k)).length;
    const card = el.closest('section') || document.body;
    const svg = el.querySelector('svg.main-svg');
    out.push({
      id: el.id,
      traces: data.length,
      points: points,
      scenes: scenes,
      canvases: el.querySelectorAll('canvas').length,
      svgs: el.querySelectorAll('svg.main-svg').length,
      title: ((el._fullLayout || {}).title || {}).text || '',
      names: data.map(t => t.name || ''),
      types: data.map(t => t.type || ''),
      markers: el.querySelectorAll('.scatterlayer .point').length,
      // drawn width against the card holding it: a figure with a fixed pixel width overflows
      right: svg ? svg.getBoundingClientRect().right : 0,
      card_right: card.getBoundingClientRect().right,
    });
  }
  return JSON.stringify({
    plots: out,
    readyState: document.readyState,
    plotly: typeof window.Plotly,
    webgl: !!document.createElement('canvas').getContext('webgl'),
    text: document.body ? document.body.innerText.slice(0, 500000) : '',
  });
})()
"""


@dataclass
class PageReport:
    url: str
    errors: list[str] = field(default_factory=list)  # console errors, exceptions, failed loads
    plots: list[dict[str, Any]] = field(default_factory=list)
    webgl: bool = False
    plotly_loaded: bool = False
    text: str = ""
    screenshot: bytes = b""
    requests: list[str] = field(default_factory=list)  # every URL the page asked for, in order
    probe: Any = None  # what the caller's JavaScript returned


class CDPError(RuntimeError):
    pass


class Chromium:
    """One headless Chromium process with a throwaway profile; use as a context manager."""

    def __init__(self, binary: str | None = None, timeout_s: float = 30.0):
        self.binary = binary or CHROMIUM
        if not self.binary:
            raise FileNotFoundError("chromium not found")
        self.timeout_s = timeout_s
        self._profile = tempfile.mkdtemp(prefix="snnsweep-chromium-")
        self._proc: subprocess.Popen | None = None
        self._ws = None
        self._stack = contextlib.ExitStack()
        self._next_id = 0
        self._events: list[dict] = []

    def __enter__(self) -> Chromium:
        self._proc = subprocess.Popen(
            [self.binary, *FLAGS, f"--user-data-dir={self._profile}", "about:blank"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        ws_url = self._read_ws_url()
        self._ws = self._stack.enter_context(connect(ws_url, max_size=None, open_timeout=self.timeout_s))
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self._ws is not None:
                try:
                    self._call("Browser.close")
                except Exception:
                    pass
                self._stack.close()
        finally:
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait(timeout=10)
                if self._proc.stderr:
                    self._proc.stderr.close()
            shutil.rmtree(self._profile, ignore_errors=True)

    def _read_ws_url(self) -> str:
        deadline = time.monotonic() + self.timeout_s
        assert self._proc is not None and self._proc.stderr is not None
        seen = []
        while time.monotonic() < deadline:
            line = self._proc.stderr.readline()
            if not line:
                if self._proc.poll() is not None:
                    break
                continue
            seen.append(line)
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            if m:
                return m.group(1)
        raise CDPError("chromium did not open its DevTools port:\n" + "".join(seen[-20:]))

    # --- protocol -----------------------------------------------------------------------------
    def _call(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self._ws.send(json.dumps(msg))
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CDPError(f"timeout waiting for {method}")
            reply = json.loads(self._ws.recv(timeout=remaining))
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise CDPError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self._events.append(reply)

    def _pump(self, seconds: float) -> None:
        """Collect events for a while (console messages arrive asynchronously)."""
        deadline = time.monotonic() + seconds
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                self._events.append(json.loads(self._ws.recv(timeout=remaining)))
            except TimeoutError:
                return

    def _evaluate(self, expr: str, session: str) -> Any:
        res = self._call("Runtime.evaluate", {"expression": expr, "returnByValue": True}, session)
        if "exceptionDetails" in res:
            raise CDPError(f"evaluate failed: {res['exceptionDetails']}")
        return res["result"].get("value")

    # --- pages --------------------------------------------------------------------------------
    def load(self, url: str, settle_s: float = 1.0, width: int = 1400, probe: str | None = None) -> PageReport:
        """Open `url` in a new tab `width` CSS pixels wide; wait for load and for every plot to be drawn; report.
        `probe`: a JavaScript expression evaluated in the page at the end, its JSON-able value in report.probe."""
        target = self._call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self._call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self._events.clear()
        for domain in ("Runtime.enable", "Log.enable", "Page.enable", "Network.enable"):
            self._call(domain, session=session)
        self._call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": 1000, "deviceScaleFactor": 1, "mobile": False},
            session,
        )
        self._call("Page.navigate", {"url": url}, session)
        report = PageReport(url=url)
        deadline = time.monotonic() + self.timeout_s
        state: dict = {}
        while time.monotonic() < deadline:
            self._pump(0.25)
            state = json.loads(self._evaluate(PLOT_CHECK_JS, session))
            drawn = all(p["svgs"] > 0 or p["canvases"] > 0 for p in state["plots"])
            if state["readyState"] == "complete" and drawn:
                break
        self._pump(settle_s)  # late console output (e.g. WebGL context errors)
        state = json.loads(self._evaluate(PLOT_CHECK_JS, session))
        report.plots = state["plots"]
        report.webgl = state["webgl"]
        report.plotly_loaded = state["plotly"] != "undefined"
        report.text = state["text"]
        report.errors = self._errors(session)
        report.requests = [ev["params"]["request"]["url"] for ev in self._events
                           if ev.get("method") == "Network.requestWillBeSent" and ev.get("sessionId") in (None, session)]
        if probe:
            report.probe = json.loads(self._evaluate(f"JSON.stringify({probe})", session))
        metrics = self._call("Page.getLayoutMetrics", session=session)
        size = metrics.get("cssContentSize") or metrics["contentSize"]
        shot = self._call(
            "Page.captureScreenshot",
            {
                "format": "png",
                "captureBeyondViewport": True,
                "clip": {"x": 0, "y": 0, "width": size["width"], "height": min(size["height"], 9000), "scale": 1},
            },
            session,
        )
        report.screenshot = base64.b64decode(shot["data"])
        self._call("Target.closeTarget", {"targetId": target})
        return report

    def _errors(self, session: str) -> list[str]:
        errors = []
        for ev in self._events:
            if ev.get("sessionId") not in (None, session):
                continue
            method, params = ev.get("method"), ev.get("params", {})
            if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                args = [a.get("value", a.get("description", "")) for a in params.get("args", [])]
                errors.append("console: " + " ".join(str(a) for a in args))
            elif method == "Runtime.exceptionThrown":
                d = params.get("exceptionDetails", {})
                errors.append("exception: " + str(d.get("exception", {}).get("description") or d.get("text")))
            elif method == "Log.entryAdded" and params.get("entry", {}).get("level") == "error":
                e = params["entry"]
                errors.append(f"log: {e.get('text')} {e.get('url', '')}".strip())
            elif method == "Network.loadingFailed":
                errors.append(f"network: {params.get('errorText')} {params.get('type', '')}")
        return errors


def save_screenshot(report: PageReport, name: str, root: Path | None = None) -> Path:
    """Keep a page's screenshot under test-artifacts/ (git-ignored) for people to look at."""
    root = root or REPO / "test-artifacts"
    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{name}.png"
    path.write_bytes(report.screenshot)
    return path
