"""The report page: plain HTML + inline CSS, relative asset paths, everything escaped; the one script
is the 3D view's fragment (plotly.js embedded, see plot3d.py)."""
from __future__ import annotations

import datetime as _dt
from html import escape

from .view3d import ViewData

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:1.6em;margin-bottom:0}h2{border-bottom:1px solid #ddd;padding-bottom:4px;margin-top:32px}
.sub{color:#666;margin-top:4px}.grid{display:flex;flex-wrap:wrap;gap:10px}
figure{margin:0;background:#fafafa;border:1px solid #e5e5e5;padding:6px;border-radius:4px}
figure img{display:block;max-width:100%;height:auto}figcaption{font-size:.85em;color:#444;max-width:640px}
.thumb img{height:110px;width:auto}.pair{display:flex;gap:4px}.pair img{width:300px}
table{border-collapse:collapse;font-size:.9em}td,th{border:1px solid #ddd;padding:3px 8px;text-align:left}
th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums}
.view3d{border:1px solid #e5e5e5;border-radius:4px;margin-bottom:6px}
.state-done{color:#187a2f}.state-failed{color:#b00020}.state-stale{color:#a66a00}.muted{color:#888}
"""

METRIC_ROWS = [
    ("chamfer", "Chamfer (world units)"), ("chamfer_rel", "Chamfer / GT radius"),
    ("accuracy", "Accuracy rec→GT"), ("completeness", "Completeness GT→rec"),
    ("precision", "Precision @ tau"), ("recall", "Recall @ tau"), ("f1", "F1 @ tau"),
    ("tau_rel", "tau / GT radius"), ("radius", "GT radius"), ("psnr", "Held-out PSNR (dB)"),
]


def fmt(x) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        return f"{x:.4g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.3e}"
    return escape(str(x))


def _img(src: str, alt: str, cls: str = "") -> str:
    return f'<img src="{escape(src)}" alt="{escape(alt)}" loading="eager"{f" class={cls!r}" if cls else ""}>'


def metrics_section(m: dict | None) -> str:
    if m is None:
        return "<p class=muted>No evaluation was run.</p>"
    if not m.get("has_gt"):
        rows = ""
        note = "<p>This scene has no ground-truth mesh: no geometry metrics were computed.</p>"
    else:
        note = ""
        rows = "".join(f"<tr><th>{escape(lab)}</th><td class=num>{fmt(m.get(k))}</td></tr>"
                       for k, lab in METRIC_ROWS if k in m)
        for t, fs in sorted((m.get("fscore") or {}).items()):
            rows += (f"<tr><th>P / R / F1 @ {escape(t)} r</th><td class=num>{fmt(fs['precision'])} / "
                     f"{fmt(fs['recall'])} / {fmt(fs['f1'])}</td></tr>")
        s = m.get("sampling") or {}
        if s:
            rows += (f"<tr><th>Sampling</th><td>{fmt(s.get('rec_points'))} rec / {fmt(s.get('gt_points'))} GT "
                     f"points, spacing {fmt(s.get('spacing_rel'))} r, {escape(str(s.get('distance', '')))}</td></tr>")
    p = m.get("pose")
    if p:
        rows += (f"<tr><th>Pose rotation error (mean / median)</th><td class=num>{fmt(p['rot_deg_mean'])}° / "
                 f"{fmt(p['rot_deg_median'])}°</td></tr><tr><th>Pose centre error / radius (mean / median)"
                 f"</th><td class=num>{fmt(p['center_err_rel_mean'])} / {fmt(p['center_err_rel_median'])}</td></tr>")
    d = m.get("depth")
    if d and d.get("n"):
        rows += (f"<tr><th>Depth AbsRel, confident (median / mean)</th><td class=num>{fmt(d['absrel_median'])} / "
                 f"{fmt(d['absrel_mean'])}</td></tr><tr><th>Depth AbsRel, all foreground (median)</th>"
                 f"<td class=num>{fmt(d['absrel_all_median'])}</td></tr><tr><th>Depth coverage (conf ≥ "
                 f"{fmt(d['conf_min'])})</th><td class=num>{fmt(d['coverage'])}</td></tr>")
    for n in m.get("notes") or []:
        note += f"<p class=muted>{escape(str(n))}</p>"
    return note + (f"<table>{rows}</table>" if rows else "") + \
        '<p><a href="assets/metrics.json">metrics.json</a></p>'


def stage_table(receipts: dict) -> str:
    if not receipts:
        return "<p class=muted>No stage receipts available.</p>"
    head = "<tr><th>stage</th><th>state</th><th>time (s)</th><th>peak memory (MB)</th><th>cache hit</th><th>key</th></tr>"
    rows = []
    # a published receipt is a done stage; the runner may add state / cache_hit keys
    for name, r in sorted(receipts.items(), key=lambda kv: str(kv[1].get("start", ""))):
        st = str(r.get("state", "done"))
        key = str(r.get("key", ""))[:12]
        rows.append(f"<tr><td>{escape(str(r.get('stage', name)))}</td><td class=state-{escape(st)}>{escape(st)}</td>"
                    f"<td class=num>{fmt(r.get('duration_s'))}</td><td class=num>{fmt(r.get('peak_mem_mb'))}</td>"
                    f"<td>{fmt(r.get('cache_hit'))}</td><td><code>{escape(key)}</code></td></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def view3d_caption(v: ViewData) -> str:
    """What the 3D view shows, in a sentence or three."""
    bits = []
    if v.mesh is not None:
        bits.append(f"reconstruction: {len(v.mesh.faces):,} of {v.mesh.source_faces:,} faces (quadric decimation)")
    if v.gt is not None:
        bits.append(f"ground truth: {len(v.gt.faces):,} of {v.gt.source_faces:,} faces, hidden until its legend "
                    "entry is clicked")
    if v.cameras is not None:
        bits.append(f"{int((~v.cameras.heldout).sum())} training and {int(v.cameras.heldout.sum())} held-out camera "
                    "frusta")
    if v.points is not None:
        bits.append(f"{len(v.points.xyz):,} of {v.points.source_count:,} SfM points")
    frame = ("in the GT frame after the evaluator's alignment" if v.frame == "gt" else
             "in the reconstruction's frame (no alignment to GT, so no GT layer)")
    err = ("" if v.error_rel is None else
           f" Colour: distance of each shown vertex to the GT surface in GT radii, fixed scale 0 to "
           f"{v.error_scale_rel:.2%} (brighter is worse; farther saturates); 'shaded' turns it off.")
    return (f"<p class=sub>Drag to turn, scroll to zoom; click a legend entry to show or hide a layer. "
            f"{escape('; '.join(bits))}; {frame}.{escape(err)}</p>")


def _head(title: str) -> str:
    return (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{escape(title)}</title>"
            f"<style>{CSS}</style></head><body>")


def _written() -> str:
    return f"written {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}"


def compare_page(names: list[str], fragment: str, metrics: list[dict | None], note: str = "") -> str:
    """Runs side by side: the shared 3D view (and a note on it), then their metrics in one table."""
    rows = "".join(f"<tr><th>{escape(lab)}</th>" + "".join(f"<td class=num>{fmt((m or {}).get(k))}</td>" for m in metrics)
                   + "</tr>" for k, lab in METRIC_ROWS if any(k in (m or {}) for m in metrics))
    head = "<tr><th></th>" + "".join(f"<th>{escape(n)}</th>" for n in names) + "</tr>"
    return "\n".join([_head(f"Compare: {' vs '.join(names)}"),
                      f"<h1>Compare: {escape(' vs '.join(names))}</h1><p class=sub>{_written()} · same camera "
                      "(turning one panel turns all) and the same error scale in every panel</p>",
                      f"<div class=view3d>{fragment}</div>" + (f"<p class=muted>{escape(note)}</p>" if note else ""),
                      "<h2>Metrics</h2>" + (f"<table>{head}{rows}</table>" if rows else
                                            "<p class=muted>No metrics in these reports.</p>"),
                      "</body></html>\n"])


def page(scene: str, profile: str, thumbs: list[dict], renders: list[dict], figures: list[tuple[str, list[dict]]],
         metrics: dict | None, receipts: dict, view3d: str = "") -> str:
    parts = [_head(f"Report: {scene}"),
             f"<h1>Reconstruction report: {escape(scene)}</h1><p class=sub>profile {escape(profile)} · "
             f"{_written()}</p>"]
    parts.append("<h2>Inputs</h2><div class=grid>" + "".join(
        f"<figure class=thumb>{_img(t['file'], t['id'])}<figcaption>{escape(t['id'])}</figcaption></figure>"
        for t in thumbs) + "</div>" if thumbs else "<h2>Inputs</h2><p class=muted>No input images.</p>")
    parts.append("<h2>Mesh</h2>")
    if view3d:
        parts.append(f"<div class=view3d>{view3d}</div>")
    if renders:
        both = any(r["gt_file"] for r in renders) and any(r["file"] for r in renders)
        parts.append(f"<p class=sub>{'reconstruction (left) and ground truth (right), same views' if both else ''}</p>")
        parts.append("<div class=grid>")
        for r in renders:
            imgs = "".join(_img(r[k], f"{k} view {r['view']}") for k in ("file", "gt_file") if r[k])
            parts.append(f"<figure><div class=pair>{imgs}</div><figcaption>view {r['view']}</figcaption></figure>")
        parts.append("</div>")
    else:
        parts.append("<p class=muted>No mesh yet.</p>")
    parts.append("<h2>Metrics</h2>" + metrics_section(metrics))
    for stage, figs in figures:
        if not figs:
            continue
        parts.append(f"<h2>Stage: {escape(stage)}</h2><div class=grid>")
        for f in figs:
            parts.append(f"<figure>{_img(f['file'], f['title'])}<figcaption><b>{escape(f['title'])}</b>"
                         f"{'<br>' + escape(f['caption']) if f.get('caption') else ''}</figcaption></figure>")
        parts.append("</div>")
    parts.append("<h2>Stages</h2>" + stage_table(receipts))
    parts.append("</body></html>\n")
    return "\n".join(parts)
