"""The report in a real browser: Debian's headless Chromium driven over the DevTools protocol.

The page must load with no console error and no network request beyond itself and data: URIs,
every <img>/<svg> must have a nonzero rendered size, nothing may overflow a 1366 px laptop
screen, and a screenshot must not be blank. Skipped, saying why, without chromium
(`apt-get install -y chromium`) or the websocket-client package.

DEFICIT_SCREENSHOT_DIR=DIR keeps the screenshots there for a look.
"""
from __future__ import annotations

import base64
import io
import itertools
import json
import os
import re
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from deficit.report import synthetic as S
from deficit.report.html import render_report

LAPTOP = (1366, 768)  # px, a common laptop screen


def _chromium() -> str | None:
    for name in (os.environ.get("DEFICIT_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


CHROMIUM = _chromium()
websocket = pytest.importorskip(
    "websocket", reason="websocket-client is not installed (pip install websocket-client)")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium on PATH: the browser test needs Debian's package (apt-get install -y chromium)")


class DevTools:
    """The smallest DevTools-protocol client: one page target, commands in order, events kept."""

    def __init__(self, ws_url: str):
        self.ws = websocket.create_connection(ws_url, timeout=60, suppress_origin=True)
        self.ids = itertools.count(1)
        self.events: list[dict] = []

    def call(self, method: str, **params) -> dict:
        msg_id = next(self.ids)
        self.ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_for(self, method: str, timeout_s: float = 60.0) -> dict:
        for ev in self.events:
            if ev.get("method") == method:
                return ev
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = json.loads(self.ws.recv())
            self.events.append(msg)
            if msg.get("method") == method:
                return msg
        raise TimeoutError(method)

    def close(self):
        self.ws.close()


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    root = S.write_synthetic_results(tmp_path_factory.mktemp("sweep") / "results",
                                     motions=("single_leg_balance", "jumping_jacks"))
    extra = [("Thesis comparison", "<p>placeholder for the thesis table</p>")]
    out = render_report(root, root / "report.html", extra_sections=extra)
    return out


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    profile = tmp_path_factory.mktemp("chromium-profile")
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", "--disable-dev-shm-usage", "--hide-scrollbars",
           f"--user-data-dir={profile}", "--remote-debugging-port=0",
           f"--window-size={LAPTOP[0]},{LAPTOP[1]}", "about:blank"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        port = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and port is None:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            match = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            if match:
                port = int(match.group(1))
        if port is None:
            pytest.fail(f"chromium did not start its DevTools endpoint (exit {proc.poll()})")
        # keep draining stderr so chromium never blocks on a full pipe
        import threading

        threading.Thread(target=lambda: proc.stderr.read(), daemon=True).start()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as r:
            targets = [t for t in json.load(r) if t.get("type") == "page"]
        yield targets[0]["webSocketDebuggerUrl"]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


MEASURE_JS = """
(() => {
  const boxes = [...document.querySelectorAll('img, svg')].map(el => {
    const r = el.getBoundingClientRect();
    return {tag: el.tagName.toLowerCase(), w: r.width, h: r.height,
            loaded: el.tagName.toLowerCase() !== 'img' || (el.complete && el.naturalWidth > 0),
            id: (el.closest('figure') || {}).id || ''};
  });
  const wideTables = [...document.querySelectorAll('.tablewrap')]
      .filter(e => e.scrollWidth > e.clientWidth + 1).length;
  return JSON.stringify({boxes, wideTables, scrollWidth: document.documentElement.scrollWidth,
                         innerWidth: window.innerWidth, bodyFont: getComputedStyle(document.body).fontSize,
                         height: document.documentElement.scrollHeight,
                         firstFigure: (() => { const f = document.querySelector('figure img');
                                              f.scrollIntoView(); return window.scrollY; })()});
})()
"""


def _screenshot(dev: DevTools) -> Image.Image:
    data = dev.call("Page.captureScreenshot", format="png")["data"]
    return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")


def _not_blank(img: Image.Image) -> bool:
    gray = np.asarray(img.convert("L"), dtype=float)
    return gray.std() > 10 and (gray < 128).mean() > 0.005 and len(np.unique(gray)) > 16


def inspect(ws_url: str, url: str) -> dict:
    """Load url at laptop size; return problems found and measurements."""
    dev = DevTools(ws_url)
    try:
        for domain in ("Page", "Runtime", "Log", "Network"):
            dev.call(f"{domain}.enable")
        dev.call("Emulation.setDeviceMetricsOverride", width=LAPTOP[0], height=LAPTOP[1],
                 deviceScaleFactor=1, mobile=False)
        dev.call("Page.navigate", url=url)
        dev.wait_for("Page.loadEventFired")
        time.sleep(0.3)  # late console messages and failed loads
        info = json.loads(dev.call("Runtime.evaluate", expression=MEASURE_JS,
                                   returnByValue=True)["result"]["value"])
        time.sleep(0.3)  # let the scroll settle before the screenshot
        shot_figure = _screenshot(dev)
        dev.call("Runtime.evaluate", expression="window.scrollTo(0, 0)")
        time.sleep(0.3)
        shot_top = _screenshot(dev)
        dev.call("Runtime.evaluate", expression="1")  # flush pending events
    finally:
        dev.close()
    ev = dev.events
    errors = [e for e in ev if e.get("method") == "Runtime.exceptionThrown"
              or (e.get("method") == "Runtime.consoleAPICalled"
                  and e["params"].get("type") in ("error", "assert"))
              or (e.get("method") == "Log.entryAdded"
                  and e["params"]["entry"].get("level") == "error")]
    requests = [e["params"]["request"]["url"] for e in ev
                if e.get("method") == "Network.requestWillBeSent"]
    foreign = [u for u in requests if not u.startswith(("data:", url))]
    failed = [e["params"] for e in ev if e.get("method") == "Network.loadingFailed"]
    empty = [b for b in info["boxes"] if not (b["w"] > 0 and b["h"] > 0 and b["loaded"])]
    return {"errors": errors, "foreign": foreign, "failed": failed, "empty": empty, "info": info,
            "shot_top": shot_top, "shot_figure": shot_figure}


def test_report_in_headless_chromium(page, browser):
    got = inspect(browser, page.html.resolve().as_uri())
    keep = os.environ.get("DEFICIT_SCREENSHOT_DIR")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        got["shot_top"].save(Path(keep) / "report_top.png")
        got["shot_figure"].save(Path(keep) / "report_figure.png")

    assert not got["errors"], got["errors"]
    assert not got["foreign"], f"the page made network requests: {got['foreign']}"
    assert not got["failed"], got["failed"]
    assert not got["empty"], f"images with no rendered size: {got['empty']}"
    info = got["info"]
    boxes = info["boxes"]
    assert len([b for b in boxes if b["tag"] == "img"]) == len(page.figures)
    # readable on a laptop: no sideways scrolling, body text at least 14 px, figures fill the column
    assert info["scrollWidth"] <= info["innerWidth"], info["scrollWidth"]
    assert info["wideTables"] == 0, "a table needs sideways scrolling at laptop width"
    assert float(info["bodyFont"].rstrip("px")) >= 14
    assert max(b["w"] for b in boxes) >= 900
    assert info["firstFigure"] > 0  # there was something to scroll past: tables before figures
    assert _not_blank(got["shot_top"])
    assert _not_blank(got["shot_figure"])
    assert got["shot_top"].size == LAPTOP


def test_the_checks_catch_a_broken_page(browser, tmp_path):
    # the same checks must fail on a page with an error, a remote image and an empty svg
    bad = tmp_path / "bad.html"
    bad.write_text("<!DOCTYPE html><html><head><link rel='icon' href='data:,'></head><body>"
                   "<figure><img src='http://127.0.0.1:9/x.png' width='10' height='10'></figure>"
                   "<svg width='0' height='0'></svg><div style='width:3000px'>wide</div>"
                   "<div class='tablewrap' style='overflow-x:auto;width:100px'>"
                   "<table><tr><td style='white-space:nowrap'>a very long unbreakable cell</td></tr>"
                   "</table></div>"
                   "<script>console.error('boom')</script></body></html>")
    got = inspect(browser, bad.resolve().as_uri())
    assert any("boom" in json.dumps(e) for e in got["errors"])
    assert got["foreign"] == ["http://127.0.0.1:9/x.png"]
    assert {b["tag"] for b in got["empty"]} == {"img", "svg"}
    assert got["info"]["scrollWidth"] > got["info"]["innerWidth"]
    assert got["info"]["wideTables"] == 1
    assert not _not_blank(got["shot_top"].crop((0, 200, LAPTOP[0], LAPTOP[1])))
