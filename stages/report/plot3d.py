"""The interactive 3D view as plotly HTML: Mesh3d for the meshes, Scatter3d for frusta and points.

A report's figure has one scene; ``side_by_side`` puts several reports' figures in one, a scene per
run, with the first run's camera and view box, one colour axis (the fixed error scale, 0 ..
error_scale_rel GT radii) and one legend group per layer, so a click on a legend entry shows or
hides that layer in every panel; a small script keeps the panels' cameras equal while one turns.
The page embeds plotly.js once and the figure as JSON (plotly's own encoding: typed arrays in
base64) in ``<script type="application/json" id="view3d-figure">``, which plotly draws on load and
which ``read_figure`` reads back, so the page itself is the view's only copy: it opens from a file
with no network, and ``compare`` needs nothing else from a run.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from runner.context import StageInputError
from stages.common.render import orbit_views

from .view3d import Frusta, ViewData

ERROR_COLORSCALE = "Viridis"
SHADED_COLORSCALE = [[0.0, "#c4c4c4"], [1.0, "#c4c4c4"]]
MESH_GREY = "#c4c4c4"
GT_COLOR = "#e3b25a"
TRAIN_COLOR = "#1f6fd1"
HELDOUT_COLOR = "#e0312b"
VIEW_DISTANCE_REL = 3.0
"""Initial eye distance from the object centre, in object radii."""
LIGHTING = {"ambient": 0.35, "diffuse": 0.85, "specular": 0.15, "roughness": 0.6, "fresnel": 0.1}
CONFIG = {"displaylogo": False, "responsive": True, "scrollZoom": True,
          "toImageButtonOptions": {"format": "png", "filename": "view3d", "scale": 1}}
# draws the figure from its JSON element, marks the plot drawn (the browser test waits for that),
# and keeps the panels' cameras equal while one is turned
LOADER = """(function () {
  var gd = document.getElementById('%(div)s');
  var fig = JSON.parse(document.getElementById('%(div)s-figure').textContent);
  var scenes = Object.keys(fig.layout).filter(function (k) { return /^scene[0-9]*$/.test(k); }), busy = false;
  function syncCameras(ev) {
    if (busy || scenes.length < 2) return;
    for (const s of scenes) {
      if (!Object.keys(ev).some(function (k) { return k.startsWith(s + '.camera'); })) continue;
      const cam = JSON.parse(JSON.stringify(ev[s + '.camera'] || gd.layout[s].camera)), upd = {};
      for (const o of scenes) if (o !== s) upd[o + '.camera'] = cam;
      busy = true;
      Plotly.relayout(gd, upd).then(function () { busy = false; });
      return;
    }
  }
  Plotly.newPlot(gd, fig.data, fig.layout, %(config)s).then(function () {
    gd.on('plotly_relayout', syncCameras);
    gd.on('plotly_relayouting', syncCameras);
    requestAnimationFrame(function () { gd.dataset.drawn = '1'; });
  });
})();"""
GENERIC_NAMES = {"mesh": "reconstruction", "gt": "ground truth"}
FIGURE_RE = r'<script type="application/json" id="view3d-figure">(.*?)</script>'


def _xyz(a: np.ndarray) -> dict:
    a = np.asarray(a, dtype=np.float32)
    return {"x": a[:, 0], "y": a[:, 1], "z": a[:, 2]}


def _ijk(faces: np.ndarray, n_vertices: int) -> dict:
    """Face indices as uint16 when the vertices allow it (half the bytes of int32 in the page)."""
    f = np.asarray(faces, dtype=np.uint16 if n_vertices <= 65536 else np.int32)
    return {"i": f[:, 0], "j": f[:, 1], "k": f[:, 2]}


def _frustum_lines(fr: Frusta, sel: np.ndarray) -> tuple[dict, list[str]]:
    """One polyline per camera (rectangle, then the four edges to the apex), NaN-separated."""
    pts, text = [], []
    for a, c, cid in zip(fr.apex[sel], fr.corners[sel], np.asarray(fr.ids)[sel]):
        pts += [c[0], c[1], c[2], c[3], c[0], a, c[1], c[2], a, c[3], [np.nan] * 3]
        text += [str(cid)] * 11
    return _xyz(np.array(pts).reshape(-1, 3)), text


def _mesh_traces(v: ViewData) -> list[dict]:
    out = []
    if v.mesh is not None:
        tr = {"type": "mesh3d", "name": f"reconstruction ({len(v.mesh.faces):,} faces)", **_xyz(v.mesh.vertices),
              **_ijk(v.mesh.faces, len(v.mesh.vertices)), "lighting": LIGHTING, "flatshading": False,
              "legendgroup": "mesh", "showlegend": True}
        if v.error_rel is not None:
            tr.update(intensity=v.error_rel, intensitymode="vertex", coloraxis="coloraxis",
                      hovertemplate="distance to GT %{intensity:.2%} r<extra></extra>")
        else:
            tr.update(color=MESH_GREY, hoverinfo="skip")
        out.append(tr)
    if v.gt is not None:
        out.append({"type": "mesh3d", "name": f"ground truth ({len(v.gt.faces):,} faces)", **_xyz(v.gt.vertices),
                    **_ijk(v.gt.faces, len(v.gt.vertices)), "color": GT_COLOR,
                    "lighting": LIGHTING, "hoverinfo": "skip", "visible": "legendonly", "legendgroup": "gt",
                    "showlegend": True})
    return out


def _context_traces(v: ViewData) -> list[dict]:
    out = []
    if v.cameras is not None:
        for name, sel, color in (("training views", ~v.cameras.heldout, TRAIN_COLOR),
                                 ("held-out views", v.cameras.heldout, HELDOUT_COLOR)):
            if not sel.any():
                continue
            xyz, text = _frustum_lines(v.cameras, sel)
            out.append({"type": "scatter3d", "mode": "lines", "name": f"{name} ({int(sel.sum())})", **xyz,
                        "text": text, "hovertemplate": "%{text}<extra></extra>", "connectgaps": False,
                        "line": {"color": color, "width": 3}, "legendgroup": name})
    if v.points is not None:
        rgb = [f"rgb({r},{g},{b})" for r, g, b in v.points.rgb.tolist()]
        out.append({"type": "scatter3d", "mode": "markers", "name": f"SfM points ({len(rgb):,})",
                    **_xyz(v.points.xyz), "marker": {"size": 1.5, "color": rgb}, "hoverinfo": "skip",
                    "legendgroup": "points"})
    return out


def initial_eye(v: ViewData) -> dict:
    """Plotly eye (box-normalised: the cube spans [-0.5, 0.5]) of the static renders' first view."""
    cam = orbit_views(v.center, v.radius, 1, up=v.up)[0].cam_from_world
    d = -cam[:3, :3].T @ cam[:3, 3] - v.center
    d = d / np.linalg.norm(d) * VIEW_DISTANCE_REL * v.radius / (2 * v.box)
    return dict(zip("xyz", map(float, d)))


def _color_layout(error_scale_rel: float) -> dict:
    """The fixed error colour axis and the error / shaded buttons."""
    return {"coloraxis": {"cmin": 0.0, "cmax": float(error_scale_rel), "colorscale": ERROR_COLORSCALE,
                          "colorbar": {"title": {"text": "distance to GT<br>(GT radii)"}, "tickformat": ".1%",
                                       "len": 0.6, "x": 1.0, "xanchor": "right"}},
            "updatemenus": [{"type": "buttons", "direction": "right", "x": 0.99, "y": 0.99, "xanchor": "right",
                             "yanchor": "top", "showactive": True, "active": 0, "buttons": [
                                 {"label": "error vs GT", "method": "relayout",
                                  "args": [{"coloraxis.colorscale": ERROR_COLORSCALE, "coloraxis.showscale": True}]},
                                 {"label": "shaded", "method": "relayout",
                                  "args": [{"coloraxis.colorscale": SHADED_COLORSCALE,
                                            "coloraxis.showscale": False}]}]}]}


def figure_dict(v: ViewData) -> dict:
    """One report's plotly figure (data + layout); ``layout.meta`` records what ``compare`` needs."""
    c, b = v.center, v.box
    axis = {"visible": False, "showbackground": False}
    scene = {"domain": {"x": [0, 1], "y": [0, 1]}, "aspectmode": "cube",
             **{f"{k}axis": {**axis, "range": [float(c[i] - b), float(c[i] + b)]} for i, k in enumerate("xyz")},
             "camera": {"up": dict(zip("xyz", map(float, v.up))), "eye": initial_eye(v),
                        "center": {"x": 0, "y": 0, "z": 0}, "projection": {"type": "perspective"}}}
    layout = {"template": "none", "margin": {"l": 0, "r": 0, "t": 30, "b": 0}, "paper_bgcolor": "white",
              "legend": {"x": 0.01, "y": 0.99, "bgcolor": "rgba(255,255,255,0.7)"}, "scene": scene,
              "meta": {"view3d": 1, "frame": v.frame, "error_scale_rel": v.error_scale_rel,
                       "mesh_faces": len(v.mesh.faces) if v.mesh is not None else 0}}
    if v.error_rel is not None:
        layout.update(_color_layout(v.error_scale_rel))
    return {"data": _mesh_traces(v) + _context_traces(v), "layout": layout}


def side_by_side(figs: list[dict], titles: list[str], error_scale_rel: float) -> dict:
    """Several reports' figures in one, a scene each, all with the first's camera and view box."""
    n = len(figs)
    data, layout = [], {**figs[0]["layout"], "annotations": []}
    for k, fig in enumerate(figs):
        scene = "scene" if k == 0 else f"scene{k + 1}"
        for tr in fig["data"]:
            name = GENERIC_NAMES.get(tr.get("legendgroup"), tr.get("name"))     # face counts differ per run
            data.append({**tr, "name": name, "scene": scene, "showlegend": k == 0})
        layout[scene] = {**figs[0]["layout"]["scene"], "domain": {"x": [k / n, (k + 1) / n], "y": [0, 1]}}
        layout["annotations"].append({"text": titles[k], "x": (k + 0.5) / n, "y": 1.0, "xref": "paper",
                                      "yref": "paper", "showarrow": False, "yanchor": "bottom", "font": {"size": 14}})
    layout.pop("coloraxis", None)
    layout.pop("updatemenus", None)
    if any("coloraxis" in f["layout"] for f in figs):
        layout.update(_color_layout(error_scale_rel))
    return {"data": data, "layout": layout}


def view_html(fig: dict, height: int = 720) -> str:
    """An HTML fragment: plotly.js (embedded once), the figure's div, its JSON and the loader."""
    import plotly.graph_objects as go
    import plotly.io as pio
    from plotly.offline import get_plotlyjs
    div_id = "view3d"
    text = pio.to_json(go.Figure(fig), validate=True).replace("</", "<\\/")   # safe inside <script>
    return (f"<script>{get_plotlyjs()}</script><div id=\"{div_id}\" style=\"height:{height}px;width:100%\"></div>"
            f'<script type="application/json" id="{div_id}-figure">{text}</script>'
            f"<script>{LOADER % {'div': div_id, 'config': json.dumps(CONFIG)}}</script>")


def read_figure(html: Path) -> dict:
    """The 3D view's figure a report page holds (what ``view_html`` wrote)."""
    m = re.search(FIGURE_RE, Path(html).read_text(encoding="utf-8"), flags=re.S) if Path(html).is_file() else None
    fig = json.loads(m.group(1)) if m else None
    if not fig or (fig.get("layout", {}).get("meta") or {}).get("view3d") != 1:
        raise StageInputError(f"{html}: no 3D view in this page; rerun its report stage (with view_faces > 0)")
    return fig
