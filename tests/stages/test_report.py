"""report: builds the page from tiny artifacts and checks it in headless Chromium over the DevTools
pipe (no extra packages): no console errors, no failed loads, no broken image, a screenshot."""
from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from runner.context import SceneInfo, StageContext
from stages.common.io import write_image_set, write_json, write_ply, write_rgb
from stages.common.render import icosphere
from stages.report import Params, build_report, run
from tests.stages.test_evaluate import _validate

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--remote-debugging-pipe",
         "--window-size=1280,900", "--hide-scrollbars"]
BROKEN_JS = ("JSON.stringify(Array.from(document.images).filter(i => !i.complete || i.naturalWidth === 0)"
             ".map(i => i.getAttribute('src')))")


class DevTools:
    """Minimal Chrome DevTools Protocol client over --remote-debugging-pipe (fds 3 and 4)."""

    def __init__(self, html: Path, profile: Path):
        to_child_r, self._w = os.pipe()
        self._r, from_child_w = os.pipe()

        def fds():                      # child: fd 3 = commands in, fd 4 = answers out
            r = os.dup(to_child_r)      # copies first, so that dup2 below cannot clobber a source
            w = os.dup(from_child_w)    # (w > r, so w is never 3)
            os.dup2(r, 3)
            os.dup2(w, 4)
            os.set_inheritable(3, True)  # dup2 onto the same fd keeps close-on-exec: clear it
            os.set_inheritable(4, True)
        self.proc = subprocess.Popen([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "about:blank"],
                                     preexec_fn=fds, close_fds=False, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        os.close(to_child_r)
        os.close(from_child_w)
        self._buf, self._id, self.events = b"", 0, []

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        want = self._id
        deadline = time.monotonic() + timeout
        while True:
            for m in self._read(deadline):
                if m.get("id") == want:
                    if "error" in m:
                        raise RuntimeError(f"{method}: {m['error']}")
                    return m.get("result", {})
                self.events.append(m)

    def wait_event(self, method: str, timeout: float = 30) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            for i, m in enumerate(self.events):
                if m.get("method") == method:
                    return self.events.pop(i)
            self.events.extend(self._read(deadline))

    def _read(self, deadline: float) -> list[dict]:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([self._r], [], [], left)[0]:
            raise TimeoutError("chromium did not answer in time")
        chunk = os.read(self._r, 1 << 20)
        if not chunk:
            raise RuntimeError("chromium closed the DevTools pipe")
        self._buf += chunk
        *msgs, self._buf = self._buf.split(b"\0")
        return [json.loads(m) for m in msgs if m]

    def close(self):
        try:
            self.send("Browser.close", timeout=5)
        except Exception:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        os.close(self._w)
        os.close(self._r)


def check_page(html: Path, tmp: Path, screenshot: Path) -> dict:
    """Load ``html`` in headless Chromium: {errors: [...], broken: [srcs], screenshot}."""
    if CHROMIUM is None:
        pytest.skip("chromium not installed (.ci/run installs it with apt)")
    dt = DevTools(html, tmp / "chrome-profile")
    try:
        page = next(t for t in dt.send("Target.getTargets")["targetInfos"] if t["type"] == "page")
        sid = dt.send("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        for dom in ("Page", "Runtime", "Log"):
            dt.send(f"{dom}.enable", session=sid)
        dt.send("Page.navigate", {"url": html.resolve().as_uri()}, session=sid)
        dt.wait_event("Page.loadEventFired", timeout=60)
        broken = json.loads(dt.send("Runtime.evaluate", {"expression": BROKEN_JS, "returnByValue": True},
                                    session=sid)["result"]["value"])
        size = dt.send("Page.getLayoutMetrics", session=sid)["cssContentSize"]
        shot = dt.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True,
                                                  "clip": {"x": 0, "y": 0, "width": size["width"],
                                                           "height": min(size["height"], 6000), "scale": 1}},
                       session=sid, timeout=60)
        screenshot.write_bytes(base64.b64decode(shot["data"]))
        errors = []
        for e in dt.events:
            p = e.get("params", {})
            if e.get("method") == "Runtime.exceptionThrown":
                errors.append(p["exceptionDetails"].get("text", "exception"))
            elif e.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                errors.append(str(p.get("args")))
            elif e.get("method") == "Log.entryAdded" and p["entry"].get("level") == "error":
                errors.append(p["entry"].get("text", "") + " " + p["entry"].get("url", ""))
    finally:
        dt.close()
    return {"errors": errors, "broken": broken, "screenshot": screenshot}


def _artifacts(tmp: Path) -> dict:
    rng = np.random.default_rng(0)
    ims = [(rng.random((48, 64, 3)) * 255).astype(np.uint8) for _ in range(5)]
    write_image_set(tmp / "images", [f"im{i}" for i in range(5)], ims)
    v, f = icosphere(3)
    gt = tmp / "gt"
    gt.mkdir()
    write_ply(gt / "mesh.ply", v, f)
    write_json(gt / "index.json", {"schema": "gt", "available": True, "mesh": "mesh.ply", "cameras": None})
    mesh = tmp / "mesh"
    mesh.mkdir()
    write_ply(mesh / "mesh.ply", v * np.array([1.0, 1.0, 0.8]), f)
    write_json(mesh / "index.json", {"schema": "mesh", "file": "mesh.ply", "frame": "world",
                                     "vertices": len(v), "faces": len(f)})
    met = tmp / "metrics"
    met.mkdir()
    write_json(met / "metrics.json", {"schema": "metrics", "has_gt": True, "chamfer": 0.0123, "f1": 0.9,
                                      "chamfer_rel": 0.0123, "precision": 0.95, "recall": 0.855,
                                      "tau_rel": 0.005, "radius": 1.0, "gt_from_rec": np.eye(4).tolist(),
                                      "fscore": {"0.005": {"precision": 0.95, "recall": 0.855, "f1": 0.9}}})
    figs = tmp / "fig_sfm"
    figs.mkdir()
    write_rgb(figs / "a.png", np.full((40, 80, 3), 128, np.uint8))
    write_json(figs / "index.json", {"schema": "figures", "figures": [
        {"file": "a.png", "title": "Camera <poses>", "caption": "a & b"},
        {"file": "missing.png", "title": "listed but absent"}]})
    receipts = {"ingest": {"stage": "ingest", "state": "done", "duration_s": 1.5, "peak_mem_mb": 210.0,
                           "cache_hit": True, "key": "abcdef0123456789"},
                "sfm": {"stage": "sfm", "state": "failed", "duration_s": 12.25, "peak_mem_mb": 800.0,
                        "cache_hit": False, "key": "0123"}}
    return {"images": tmp / "images", "gt": gt, "mesh": mesh, "metrics": met, "fig_sfm": figs,
            "receipts": receipts}


def test_report_builds_and_renders_in_chromium(tmp_path):
    a = _artifacts(tmp_path)
    receipts = a.pop("receipts")
    ctx = StageContext("report", SceneInfo("demo", tmp_path / "scene"), a, {"report": tmp_path / "out/report"},
                       tmp_path / "ck", receipts=receipts)
    run(ctx, Params(render_size=160, thumbnails=4))
    out = tmp_path / "out/report"
    assert json.loads((out / "report.json").read_text()) == {"schema": "report", "html": "index.html"}
    _validate(json.loads((out / "report.json").read_text()), "report")
    html = (out / "index.html").read_text()
    assert "Camera &lt;poses&gt;" in html and "a &amp; b" in html and "missing.png" not in html
    assert "<script" not in html and "http://" not in html and "https://" not in html
    for src in __import__("re").findall(r'src="([^"]+)"', html):
        assert not src.startswith("/") and (out / src).is_file(), src
    assert html.count('src="assets/renders/') == 8                  # 4 views x (rec, GT)
    assert "ingest" in html and "state-failed" in html and "12.25" in html and "0.0123" in html
    shot = Path(os.environ.get("REPORT_SCREENSHOT", tmp_path / "report.png"))
    res = check_page(out / "index.html", tmp_path, shot)
    assert res["errors"] == [] and res["broken"] == []
    assert shot.stat().st_size > 10_000


def test_broken_image_is_caught(tmp_path):
    p = tmp_path / "bad.html"
    write_rgb(tmp_path / "ok.png", np.zeros((8, 8, 3), np.uint8))
    p.write_text('<!DOCTYPE html><html><body><img src="ok.png"><img src="nothere.png"></body></html>')
    res = check_page(p, tmp_path, tmp_path / "bad.png")
    assert res["broken"] == ["nothere.png"] and any("nothere.png" in e or "ERR_FILE" in e for e in res["errors"])


def test_report_without_mesh_or_metrics(tmp_path):
    a = _artifacts(tmp_path)
    out = build_report(tmp_path / "r", a["images"], None, None, None, {}, {}, "x", "quick", Params())
    html = out.read_text()
    assert "No mesh yet" in html and "No evaluation was run" in html and "No stage receipts" in html
