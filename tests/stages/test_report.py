"""report: builds the page from tiny artifacts and checks it in headless Chromium over the DevTools
pipe (no extra packages): no console errors, no failed loads, no broken image, a screenshot."""
from __future__ import annotations

import base64
import json
import os
import re
import select
import shutil
import subprocess
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

import jsonschema
from scipy.spatial.transform import Rotation

from runner.context import SceneInfo, StageContext, StageInputError
from stages.common.align import similarity_matrix
from stages.common.cameras import Camera, look_at, similarity_scale, write_camera_set
from stages.common.io import write_image_set, write_json, write_ply, write_rgb
from stages.common.render import icosphere, intrinsics
from stages.report import Params, ReportInputs, build_report, run
from stages.report.compare import RunReport, compare_runs, main as compare_main
from stages.report.html import compare_page
from stages.report.plot3d import figure_dict, read_figure, side_by_side, view_html
from stages.report.view3d import ViewInputs, alignment, build_view, decimate
from tests.stages.test_evaluate import _validate

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
         "--disable-background-networking",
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


# resolves when the 3D view's plot is drawn (plot3d's post-script sets data-drawn), with what it holds
VIEW_JS = """new Promise(resolve => {
  const t0 = performance.now();
  (function poll() {
    const gd = document.getElementById('view3d');
    if (!gd) return resolve(null);
    if (!gd.dataset.drawn) return performance.now() - t0 > 30000 ? resolve({timeout: true}) : setTimeout(poll, 20);
    const L = gd._fullLayout, r = gd.getBoundingClientRect();
    const scenes = Object.keys(L).filter(k => /^scene[0-9]*$/.test(k)).sort().map(k => ({id: k,
      x: r.left + window.scrollX + L._size.l + L[k].domain.x[0] * L._size.w, w: (L[k].domain.x[1] - L[k].domain.x[0]) * L._size.w,
      y: r.top + window.scrollY + L._size.t + (1 - L[k].domain.y[1]) * L._size.h, h: (L[k].domain.y[1] - L[k].domain.y[0]) * L._size.h,
      camera: L[k].camera}));
    resolve({drawn_ms: performance.now(), scenes: scenes, traces: gd._fullData.map(t => ({type: t.type, name: t.name,
      visible: t.visible, scene: t.scene, points: (t.x || []).length, faces: (t.i || []).length}))});
  })();
})"""
# leaves only the reconstruction meshes visible (no legend, colour bar, buttons), for the pixel check
ONLY_MESH_JS = """(async () => {
  const gd = document.getElementById('view3d');
  const vis = gd.data.map(t => t.legendgroup === 'mesh');
  await Plotly.update(gd, {visible: vis}, {showlegend: false, 'coloraxis.showscale': false, updatemenus: []});
  await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
  await new Promise(r => setTimeout(r, 500));          // a loaded machine may draw a frame late
  return true;
})()"""


@dataclass
class PageCheck:
    errors: list[str]          # console errors, exceptions, error log entries
    broken: list[str]          # <img> that did not load
    external: list[str]        # requests that left the page's folder (anything but file: / data: / blob:)
    view: dict | None          # VIEW_JS's answer; None when the page has no 3D view
    open_s: float | None       # navigation start to the 3D view drawn (in-page clock)
    wall_s: float              # Page.navigate sent to the 3D view drawn (or the page loaded), wall clock
    cpu_s: float               # CPU seconds all Chromium processes spent from navigation to then
    mesh_share: list[float]    # per 3D panel: share of its pixels the reconstruction mesh covers
    probe: object = None       # the answer of the ``probe`` script, when one was given


def _shot(dt: DevTools, sid: str, clip: dict, path: Path) -> Path:
    shot = dt.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True,
                                              "clip": {**clip, "scale": 1}}, session=sid, timeout=60)
    path.write_bytes(base64.b64decode(shot["data"]))
    return path


def _cpu(pid: int) -> float:
    """User + system CPU seconds of a process and its children (Chromium's renderer, GPU process...)."""
    import psutil
    procs = [psutil.Process(pid)]
    procs += procs[0].children(recursive=True)
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def _covered(png: Path) -> float:
    """Share of pixels that are not the white page background."""
    from PIL import Image
    a = np.asarray(Image.open(png).convert("RGB")).astype(np.int16)
    return float((np.abs(a - 255).max(-1) > 24).mean())


def _errors(events: list[dict]) -> tuple[list[str], list[str]]:
    errors, external = [], []
    for e in events:
        p = e.get("params", {})
        if e.get("method") == "Runtime.exceptionThrown":
            errors.append(p["exceptionDetails"].get("text", "exception") + " " +
                          str(p["exceptionDetails"].get("exception", {}).get("description", "")))
        elif e.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            errors.append(str(p.get("args")))
        elif e.get("method") == "Log.entryAdded" and p["entry"].get("level") == "error":
            errors.append(p["entry"].get("text", "") + " " + p["entry"].get("url", ""))
        elif e.get("method") == "Network.requestWillBeSent":
            url = p["request"]["url"]
            if not url.startswith(("file:", "data:", "blob:", "about:")):
                external.append(url)
    return errors, external


def check_page(html: Path, tmp: Path, screenshot: Path, view_shot: Path | None = None,
               probe: str | None = None) -> PageCheck:
    """Load ``html`` in headless Chromium; screenshot the page (and the 3D view, error colouring on, to
    ``view_shot``), run ``probe`` (a script; its answer is kept), then hide everything but the
    reconstruction mesh and measure how much of each 3D panel it covers: a panel with no mesh drawn
    is blank."""
    if CHROMIUM is None:
        pytest.skip("chromium not installed (.ci/run installs it with apt)")
    dt = DevTools(html, tmp / "chrome-profile")
    try:
        page = next(t for t in dt.send("Target.getTargets")["targetInfos"] if t["type"] == "page")
        sid = dt.send("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        for dom in ("Page", "Runtime", "Log", "Network"):
            dt.send(f"{dom}.enable", session=sid)
        t0, cpu0 = time.monotonic(), _cpu(dt.proc.pid)
        dt.send("Page.navigate", {"url": html.resolve().as_uri()}, session=sid)
        dt.wait_event("Page.loadEventFired", timeout=60)
        view = dt.send("Runtime.evaluate", {"expression": VIEW_JS, "awaitPromise": True, "returnByValue": True},
                       session=sid, timeout=60)["result"].get("value")
        wall_s, cpu_s = time.monotonic() - t0, _cpu(dt.proc.pid) - cpu0
        broken = json.loads(dt.send("Runtime.evaluate", {"expression": BROKEN_JS, "returnByValue": True},
                                    session=sid)["result"]["value"])
        size = dt.send("Page.getLayoutMetrics", session=sid)["cssContentSize"]
        _shot(dt, sid, {"x": 0, "y": 0, "width": size["width"], "height": min(size["height"], 6000)}, screenshot)
        share, answer = [], None
        if view and not view.get("timeout"):
            box = {"x": min(s["x"] for s in view["scenes"]), "y": view["scenes"][0]["y"] - 30,
                   "width": sum(s["w"] for s in view["scenes"]), "height": view["scenes"][0]["h"] + 30}
            if view_shot is not None:
                _shot(dt, sid, box, view_shot)
            if probe:
                answer = dt.send("Runtime.evaluate", {"expression": probe, "awaitPromise": True,
                                                      "returnByValue": True}, session=sid)["result"].get("value")
            dt.send("Runtime.evaluate", {"expression": ONLY_MESH_JS, "awaitPromise": True}, session=sid, timeout=60)
            for s in view["scenes"]:
                png = _shot(dt, sid, {"x": s["x"], "y": s["y"], "width": s["w"], "height": s["h"]},
                            tmp / f"only_mesh_{s['id']}.png")
                share.append(_covered(png))
        errors, external = _errors(dt.events)
    finally:
        dt.close()
    open_s = view["drawn_ms"] / 1000 if view and "drawn_ms" in view else None
    return PageCheck(errors, broken, external, view, open_s, wall_s, cpu_s, share, answer)


def transform(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ M[:3, :3].T + M[:3, 3]


def _cameras(folder: Path, world_from_gt: np.ndarray, n: int = 8) -> list[Camera]:
    """n cameras on a ring around the unit sphere (GT frame), written in the frame ``world_from_gt``
    maps GT into (so gt_from_rec = inv(world_from_gt)); returns them in the GT frame."""
    K = intrinsics(64, 48, 50)
    gt_cams = [Camera(f"im{k}", 64, 48, K, look_at(np.array([3 * np.cos(a), 3 * np.sin(a), 1.0]), np.zeros(3)))
               for k, a in enumerate(2 * np.pi * np.arange(n) / n)]
    s = similarity_scale(world_from_gt)
    rec = []
    for c in gt_cams:                       # cam_from_rec = cam_from_gt @ gt_from_rec, made rigid again
        M = c.cam_from_world @ np.linalg.inv(world_from_gt)
        M[:3] *= s                          # camera frame in rec units
        rec.append(Camera(c.id, c.width, c.height, c.K, M))
    write_camera_set(folder, rec, np.eye(4))
    return gt_cams


def _artifacts(tmp: Path, world_from_gt: np.ndarray = np.eye(4), rec_scale: tuple = (1.0, 1.0, 0.8)) -> dict:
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
    write_ply(mesh / "mesh.ply", transform(v * np.array(rec_scale), world_from_gt), f)
    write_json(mesh / "index.json", {"schema": "mesh", "file": "mesh.ply", "frame": "world",
                                     "vertices": len(v), "faces": len(f)})
    met = tmp / "metrics"
    met.mkdir()
    write_json(met / "metrics.json", {"schema": "metrics", "has_gt": True, "chamfer": 0.0123, "f1": 0.9,
                                      "chamfer_rel": 0.0123, "precision": 0.95, "recall": 0.855,
                                      "tau_rel": 0.005, "radius": 1.0,
                                      "gt_from_rec": np.linalg.inv(world_from_gt).tolist(),
                                      "fscore": {"0.005": {"precision": 0.95, "recall": 0.855, "f1": 0.9}}})
    figs = tmp / "fig_sfm"
    figs.mkdir()
    write_rgb(figs / "a.png", np.full((40, 80, 3), 128, np.uint8))
    write_json(figs / "index.json", {"schema": "figures", "figures": [
        {"file": "a.png", "title": "Camera <poses>", "caption": "a & b"},
        {"file": "missing.png", "title": "listed but absent"}]})
    _cameras(tmp / "cameras", world_from_gt)
    pts = rng.normal(size=(500, 3))
    pts = np.concatenate([pts / np.linalg.norm(pts, axis=1, keepdims=True), [[50.0, 0, 0]]])   # + one far outlier
    (tmp / "points").mkdir()
    write_ply(tmp / "points/points.ply", transform(pts, world_from_gt), None,
              {k: np.full(len(pts), c, np.uint8) for k, c in (("red", 200), ("green", 60), ("blue", 40))})
    write_json(tmp / "points/index.json", {"schema": "point_cloud", "file": "points.ply", "count": len(pts),
                                           "frame": "world"})
    (tmp / "sdf").mkdir()
    write_json(tmp / "sdf/index.json", {"schema": "sdf_model", "weights": "model.pt", "config": {},
                                        "heldout": {"ids": ["im2", "im6"], "mean_psnr": 30.0}})
    receipts = {"ingest": {"stage": "ingest", "state": "done", "duration_s": 1.5, "peak_mem_mb": 210.0,
                           "cache_hit": True, "key": "abcdef0123456789"},
                "sfm": {"stage": "sfm", "state": "failed", "duration_s": 12.25, "peak_mem_mb": 800.0,
                        "cache_hit": False, "key": "0123"}}
    return {"images": tmp / "images", "gt": gt, "mesh": mesh, "metrics": met, "fig_sfm": figs,
            "cameras": tmp / "cameras", "points": tmp / "points", "sdf": tmp / "sdf", "receipts": receipts}


def _inputs(a: dict) -> ReportInputs:
    return ReportInputs(a["images"], a["gt"], a["metrics"], a["mesh"], a["cameras"], a["points"], a["sdf"],
                        {"sfm": a["fig_sfm"]})


def assert_view_drawn(res: PageCheck, panels: int = 1) -> None:
    """The page loaded without errors or network, and every 3D panel shows its reconstruction mesh."""
    assert res.errors == [] and res.broken == [] and res.external == [], (res.errors, res.broken, res.external)
    assert res.view is not None and not res.view.get("timeout"), "the 3D view was never drawn"
    meshes = [t for t in res.view["traces"] if t["type"] == "mesh3d" and t["name"].startswith("reconstruction")]
    assert len(meshes) == panels and all(t["faces"] > 0 for t in meshes), f"mesh data missing: {res.view['traces']}"
    assert len(res.mesh_share) == panels and min(res.mesh_share) > 0.02, f"blank 3D panel: {res.mesh_share}"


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
    assert html.count("* plotly.js v") == 1                          # plotly.js embedded once, no CDN
    markup = re.sub(r"<script[^>]*>.*?</script>", "", html, flags=re.S)   # the page's own tags, not plotly.js
    assert "<script src" not in html and not re.search(r"""(src|href)=["']?(https?:)?//""", markup)
    for src in re.findall(r'<img src="([^"]+)"', html):
        assert not src.startswith("/") and (out / src).is_file(), src
    assert html.count('src="assets/renders/') == 8                  # 4 views x (rec, GT)
    assert "ingest" in html and "state-failed" in html and "12.25" in html and "0.0123" in html
    assert "6 training and 2 held-out camera frusta" in html and "500 of 501 SfM points" in html
    shot = Path(os.environ.get("REPORT_SCREENSHOT", tmp_path / "report.png"))
    res = check_page(out / "index.html", tmp_path, shot)
    assert_view_drawn(res)
    names = {t["name"]: t for t in res.view["traces"]}
    assert names["training views (6)"]["points"] == 66 and names["held-out views (2)"]["points"] == 22
    assert names["ground truth (1,280 faces)"]["visible"] == "legendonly" and names["SfM points (500)"]["points"] == 500
    assert res.open_s < 30 and shot.stat().st_size > 10_000


def test_missing_mesh_data_is_caught(tmp_path):
    """The browser check fails when the page lacks the mesh (cameras and points alone are drawn)."""
    fig = read_figure(_report(tmp_path / "r", _artifacts(tmp_path)) / "index.html")
    fig["data"] = [t for t in fig["data"] if t.get("legendgroup") != "mesh"]
    p = tmp_path / "no_mesh.html"
    p.write_text(compare_page(["x"], view_html(fig), [None]))
    res = check_page(p, tmp_path, tmp_path / "no_mesh.png")
    with pytest.raises(AssertionError, match="mesh data missing"):
        assert_view_drawn(res)
    assert res.errors == [] and res.view["traces"]                  # the page itself is fine


def _report(out: Path, a: dict, params: Params = Params(render_views=1, render_size=64, thumbnails=1)) -> Path:
    build_report(out, _inputs(a), {}, "x", "quick", params)
    return out


def test_view_data_in_gt_frame(tmp_path):
    """A reconstruction in another frame lands on the GT through gt_from_rec: mesh, cameras, points;
    error in GT radii; held-out split from the sdf index; decimation to the budget; the figure."""
    world_from_gt = similarity_matrix(2.5, Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix(), np.array([4.0, -1, 2]))
    a = _artifacts(tmp_path, world_from_gt, rec_scale=(1.005, 1.005, 1.005))
    M = np.linalg.inv(world_from_gt)
    v = build_view(ViewInputs(a["mesh"], a["gt"], a["cameras"], a["points"], a["sdf"], M, 1.0), 2000, 300, 0.01)
    assert v.frame == "gt" and v.mesh.source_faces == 1280 == len(v.mesh.faces)          # within the budget
    assert np.allclose(np.linalg.norm(v.mesh.vertices, axis=1), 1.005, atol=1e-5)      # rec frame -> GT frame
    assert np.allclose(v.error_rel, 0.005, atol=1e-5)            # GT vertices are the nearest surface points
    small = decimate(v.mesh.vertices, v.mesh.faces, 400)
    assert 300 < len(small.faces) <= 400 and small.source_faces == 1280
    assert np.abs(np.linalg.norm(small.vertices, axis=1) - 1.005).max() < 0.02       # a sphere still
    gt_cams = _cameras(tmp_path / "unused", world_from_gt)
    assert np.allclose(v.cameras.apex, [c.center for c in gt_cams], atol=1e-4)
    assert v.cameras.ids[2] == "im2" and v.cameras.heldout.tolist() == [k in (2, 6) for k in range(8)]
    axis = np.array([c.cam_from_world[2, :3] for c in gt_cams])               # optical axes, GT frame
    assert np.allclose(np.einsum("nkj,nj->nk", v.cameras.corners - v.cameras.apex[:, None], axis), 0.2, atol=1e-4)
    assert len(v.points.xyz) == 300 and v.points.source_count == 501           # subset, far outlier dropped
    assert np.allclose(np.linalg.norm(v.points.xyz, axis=1), 1.0, atol=1e-4)
    assert v.gt.source_faces == 1280 and v.box > 3.0
    fig = figure_dict(v)
    assert [t["name"] for t in fig["data"]] == ["reconstruction (1,280 faces)", "ground truth (1,280 faces)",
                                                "training views (6)", "held-out views (2)", "SfM points (300)"]
    assert fig["data"][0]["i"].dtype == np.uint16 and fig["layout"]["coloraxis"]["cmax"] == 0.01
    assert fig["layout"]["meta"] == {"view3d": 1, "frame": "gt", "error_scale_rel": 0.01, "mesh_faces": 1280}


def test_view_without_alignment_leaves_gt_out(tmp_path):
    a = _artifacts(tmp_path)
    v = build_view(ViewInputs(a["mesh"], a["gt"], a["cameras"]), 10_000, 100, 0.01)
    assert v.frame == "reconstruction" and v.gt is None and v.error_rel is None and v.cameras is not None
    assert build_view(ViewInputs(), 100, 100, 0.01) is None


def test_bad_alignment_and_missing_inputs_are_refused(tmp_path):
    with pytest.raises(StageInputError, match=r"metrics.json: gt_from_rec must be a finite 4x4.*rerun evaluate"):
        alignment({"gt_from_rec": np.eye(4)[:3].tolist()}, "metrics.json")
    shear = np.eye(4)
    shear[0, 1] = 0.3
    with pytest.raises(StageInputError, match="similarity"):
        alignment({"gt_from_rec": shear.tolist()}, "metrics.json")
    assert np.allclose(alignment({"gt_from_rec": similarity_matrix(2.0, np.eye(3), np.ones(3)).tolist()}, "m")[0, 0], 2)
    doc = {"schema": "metrics", "has_gt": True, "gt_from_rec": np.eye(4)[:3].tolist()}
    with pytest.raises(jsonschema.ValidationError):
        _validate(doc, "metrics")
    _validate({**doc, "gt_from_rec": np.eye(4).tolist()}, "metrics")
    a = _artifacts(tmp_path)
    (a["points"] / "index.json").unlink()
    with pytest.raises(StageInputError, match=r"points/index.json: point_cloud index missing; rerun sfm"):
        build_report(tmp_path / "r", _inputs(a), {}, "x", "quick", Params())
    with pytest.raises(StageInputError, match="no 3D view in this page; rerun its report stage"):
        read_figure(tmp_path / "nothere.html")


def test_compare_two_runs_same_camera_and_scale(tmp_path, monkeypatch, capsys):
    """``make compare``: two runs in one page, each panel draws its mesh, one colour axis, and turning
    one panel's camera turns the other; runs are found by scene name through the runner."""
    ra = _report(tmp_path / "runs/demo/report/report", _artifacts(tmp_path / "a"))
    (tmp_path / "b").mkdir()
    rb = _report(tmp_path / "b/report", _artifacts(tmp_path / "b", rec_scale=(1.0, 1.0, 0.95)),
                 Params(render_views=1, render_size=64, thumbnails=1, error_scale_rel=0.05))
    monkeypatch.setenv("RUNNER_RUNS_DIR", str(tmp_path / "runs"))
    assert compare_main(["demo"]) == 2 and "at least two runs" in capsys.readouterr().err
    assert compare_main(["demo,nosuchscene"]) == 2
    assert compare_main([f"demo,{rb}"]) == 0
    page = tmp_path / "runs/_compare/demo_vs_b/index.html"
    html = page.read_text()
    assert html.count("* plotly.js v") == 1 and "<th>demo</th><th>b</th>" in html
    fig = side_by_side([read_figure(ra / "index.html"), read_figure(rb / "index.html")], ["a", "b"], 0.01)
    assert fig["layout"]["scene"]["camera"] == fig["layout"]["scene2"]["camera"]
    assert fig["layout"]["scene"]["xaxis"]["range"] == fig["layout"]["scene2"]["xaxis"]["range"]
    assert fig["layout"]["coloraxis"]["cmax"] == 0.01                   # the first run's scale, not b's 0.05
    assert {t.get("coloraxis") for t in fig["data"] if "intensity" in t} == {"coloraxis"}
    assert [t["scene"] for t in fig["data"] if t["type"] == "mesh3d"] == ["scene", "scene", "scene2", "scene2"]
    res = check_page(page, tmp_path, tmp_path / "compare.png", probe=SYNC_JS)
    assert_view_drawn(res, panels=2)
    assert res.probe == {"x": 0.5, "y": -1.5, "z": 0.7}


def test_compare_without_gt_alignment_says_so(tmp_path):
    runs = []
    for n in ("a", "b"):
        (tmp_path / n).mkdir()
        a = _artifacts(tmp_path / n)
        build_report(tmp_path / n / "report", replace(_inputs(a), metrics=None), {}, n, "quick",
                     Params(render_views=1, render_size=64, thumbnails=1))
        runs.append(RunReport(n, tmp_path / n / "report"))
    html = compare_runs(runs, tmp_path / "cmp").read_text()
    assert "no run is aligned to GT" in html and "No metrics in these reports" in html
    assert "ground truth" not in html.split('id="view3d-figure">')[1].split("</script>")[0]


SYNC_JS = """(async () => {
  const gd = document.getElementById('view3d');
  await Plotly.relayout(gd, {'scene.camera.eye': {x: 0.5, y: -1.5, z: 0.7}});
  for (let t = 0; t < 100 && gd._fullLayout.scene2.camera.eye.x !== 0.5; t++) await new Promise(r => setTimeout(r, 100));
  return gd._fullLayout.scene2.camera.eye;
})()"""


def test_broken_image_is_caught(tmp_path):
    p = tmp_path / "bad.html"
    write_rgb(tmp_path / "ok.png", np.zeros((8, 8, 3), np.uint8))
    p.write_text('<!DOCTYPE html><html><body><img src="ok.png"><img src="nothere.png"></body></html>')
    res = check_page(p, tmp_path, tmp_path / "bad.png")
    assert res.broken == ["nothere.png"] and any("nothere.png" in e or "ERR_FILE" in e for e in res.errors)
    assert res.view is None


def test_report_without_mesh_or_metrics(tmp_path):
    a = _artifacts(tmp_path)
    out = build_report(tmp_path / "r", ReportInputs(a["images"]), {}, "x", "quick", Params())
    html = out.read_text()
    assert "No mesh yet" in html and "No evaluation was run" in html and "No stage receipts" in html
    assert "plotly" not in html


def _demo_report() -> Path:
    root = Path(os.environ.get("RUNNER_RUNS_DIR", Path(__file__).resolve().parents[2] / "runs"))
    p = root / "demo/report/report/index.html"
    if not p.is_file():
        pytest.skip(f"{p} not built (make scene NAME=demo)")
    return p


@pytest.mark.slow
def test_demo_report_targets(tmp_path):
    """Issue targets on the demo's report: <= 15 MB, 3D view drawn in <= 5 s in headless Chromium.
    REPORT_VIEW3D_SCREENSHOT=docs/report_view3d.png keeps the error-coloured view's screenshot."""
    p = _demo_report()
    size_mb = sum(f.stat().st_size for f in p.parent.rglob("*") if f.is_file()) / 1e6
    shot = Path(os.environ.get("REPORT_VIEW3D_SCREENSHOT", tmp_path / "view3d.png"))
    res = check_page(p, tmp_path, tmp_path / "page.png", view_shot=shot)
    print(f"demo report: index.html {p.stat().st_size / 1e6:.2f} MB, folder {size_mb:.2f} MB, "
          f"3D view drawn {res.open_s:.2f} s after navigation ({res.wall_s:.2f} s wall, Chromium CPU "
          f"{res.cpu_s:.2f} s, load average {os.getloadavg()[0]:.1f}), mesh covers {res.mesh_share}, "
          f"traces {[(t['name'], t['faces'] or t['points']) for t in res.view['traces']]}")
    assert_view_drawn(res)
    assert size_mb <= 15 and res.open_s <= 5
