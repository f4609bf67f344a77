"""Depth prior vs GT depth, per view and pooled.

The prior is z-depth in the camera_set's unit frame (depth_set ``frame: unit``) or its world frame
(``frame: world``); GT depth is z-depth in GT units. Scale: unit -> world by world_from_unit's
scale, world -> GT by the Sim(3) scale of the camera alignment (z-depth is invariant to the rigid
part). Pixels compared on the same grid (a view whose sizes differ is skipped with a note).
Foreground = GT depth > 0 (and the GT mask where one exists). Reported: coverage = share of
foreground pixels with confidence >= ``conf_min`` and a positive prediction; AbsRel (median, mean)
and RMSE over those confident pixels; AbsRel over all foreground pixels, where a missing prediction
(0) counts as AbsRel 1.
"""
from __future__ import annotations

import numpy as np

from stages.common.io import DepthSet, GtIndex, read_exr, read_mask


def depth_metrics(prior: DepthSet, gt: GtIndex, to_gt_scale: float, conf_min: float = 0.5) -> dict | None:
    """The metrics ``depth`` block, or None when no view has both a prior and GT depth."""
    views, notes = [], []
    pooled_conf, pooled_all, pooled_sq = [], [], []
    n_fg = n_cov = 0
    for e in prior.depths:
        if e.id not in gt.depths:
            continue
        g = read_exr(gt.path(gt.depths[e.id]))
        d = read_exr(prior.depth_path(e)) * to_gt_scale
        c = read_exr(prior.confidence_path(e)) if prior.confidence_path(e) else np.ones_like(d)
        if d.shape != g.shape or c.shape != g.shape:
            notes.append(f"{e.id}: prior {d.shape[::-1]} vs GT {g.shape[::-1]} pixels; skipped")
            continue
        fg = np.isfinite(g) & (g > 0)
        if e.id in gt.masks:
            m = read_mask(gt.path(gt.masks[e.id]))
            if m.shape == g.shape:
                fg &= m > 127
        if not fg.any():
            continue
        valid = np.isfinite(d) & (d > 0)
        conf = fg & valid & (c >= conf_min)
        rel_all = np.where(valid[fg], np.abs(np.where(valid, d, 0) - g)[fg] / g[fg], 1.0)
        rel = np.abs(d[conf] - g[conf]) / g[conf]
        sq = (d[conf] - g[conf]) ** 2
        n_fg += int(fg.sum())
        n_cov += int(conf.sum())
        pooled_conf.append(rel)
        pooled_all.append(rel_all)
        pooled_sq.append(sq)
        views.append({"id": e.id, "coverage": float(conf.sum() / fg.sum()),
                      "absrel_median": float(np.median(rel)) if len(rel) else None,
                      "absrel_mean": float(rel.mean()) if len(rel) else None,
                      "rmse": float(np.sqrt(sq.mean())) if len(sq) else None,
                      "absrel_all_median": float(np.median(rel_all)), "absrel_all_mean": float(rel_all.mean())})
    if not views:
        return {"views": [], "notes": notes, "n": 0} if notes else None
    rc, ra, sq = np.concatenate(pooled_conf), np.concatenate(pooled_all), np.concatenate(pooled_sq)
    return {"views": views, "notes": notes, "n": len(views), "conf_min": conf_min,
            "scale_to_gt": to_gt_scale, "coverage": n_cov / max(n_fg, 1),
            "absrel_median": float(np.median(rc)) if len(rc) else None,
            "absrel_mean": float(rc.mean()) if len(rc) else None,
            "rmse": float(np.sqrt(sq.mean())) if len(sq) else None,
            "absrel_all_median": float(np.median(ra)), "absrel_all_mean": float(ra.mean()),
            "absrel_view_median_mean": float(np.mean([v["absrel_median"] for v in views
                                                      if v["absrel_median"] is not None] or [np.nan]))}
