"""The depth stage's typed core: load the inputs, run the chosen backend, write depth_set + figures
(image | colour-mapped depth | confidence for a few evenly spaced views)."""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch

from stages.common.io import write_json

from .consistency import consistency_confidence, fill_holes
from .params import Params
from .plane_sweep import depth_bounds, select_sources, sweep_view
from .views import View, load_points, load_views, visible_points, write_depth_set


def _roi_share(v: View, conf: np.ndarray) -> float:
    """Share of the view's region of interest (its mask, else the image) with confidence >= 0.5."""
    roi = np.ones(v.hw, bool) if v.mask is None else v.mask
    return float((conf[roi] >= 0.5).mean()) if roi.any() else 0.0


def plane_sweep_depths(views: list[View], pts: np.ndarray, p: Params, device: str,
                       progress: Callable[[Iterable, str], Iterable] = lambda it, d: it,
                       ) -> tuple[list[np.ndarray], list[np.ndarray], list[dict]]:
    """Depth [H, W] (unit frame z) and confidence [H, W] per view, plus per-view stats."""
    center = np.median(pts, 0) if len(pts) >= 20 else np.zeros(3)
    srcs = [select_sources(views, i, p.num_sources, center) for i in range(len(views))]
    depths, nccs, stats = [], [], []
    with torch.no_grad():
        for i in progress(range(len(views)), "plane sweep"):
            v = views[i]
            near, far = depth_bounds(v, visible_points(v, pts)[1], p.depth_margin)
            if srcs[i]:
                d, n, _ = sweep_view(v, [views[j] for j in srcs[i]], near, far, p, device)
            else:
                d, n = torch.zeros(v.hw, device=device), torch.zeros(v.hw, device=device)
            depths.append(d)
            nccs.append(n)
            stats.append({"near": near, "far": far, "sources": [views[j].id for j in srcs[i]]})
        fused, confs = consistency_confidence(views, depths, nccs, srcs, p.check_px, p.check_rel, p.full_views,
                                              p.min_ncc, p.fuse, device)
        out_d, out_c = [], []
        for v, d, c, st in zip(views, fused, confs, stats):
            st["coverage_measured"] = _roi_share(v, c.cpu().numpy())
            if p.fill_holes:
                d, c = fill_holes(v, d, c, p.fill_confidence, device)
            elif v.mask is not None:
                m = torch.from_numpy(v.mask).to(device)
                d, c = d * m, c * m
            out_d.append(d)
            out_c.append(c)
        if p.fill_holes and p.recheck_filled:
            # filled pixels whose 3D surface the neighbours' (filled) maps agree with get confidence 0.5
            _, c2 = consistency_confidence(views, out_d, [torch.ones_like(d) for d in out_d], srcs, p.check_px,
                                           p.check_rel, p.full_views, 0.0, False, device)
            out_c = [torch.where((c < 0.5) & (c2 >= 1.0), torch.full_like(c, 0.5), c) for c, c2 in zip(out_c, c2)]
        res_d, res_c = [d.cpu().numpy() for d in out_d], [c.cpu().numpy() for c in out_c]
        for v, d_np, c_np, st in zip(views, res_d, res_c, stats):
            st["coverage"] = _roi_share(v, c_np)
            st.update(_point_agreement(v, pts, d_np))
    return res_d, res_c, stats


def _point_agreement(v: View, pts: np.ndarray, depth: np.ndarray) -> dict:
    """Median relative difference between the map and the view's visible sparse points."""
    uv, z = visible_points(v, pts)
    if len(z) == 0:
        return {"points": 0, "points_median_relerr": None}
    d = depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    ok = d > 0
    rel = np.abs(d[ok] - z[ok]) / z[ok]
    return {"points": int(ok.sum()), "points_median_relerr": float(np.median(rel)) if ok.any() else None}


def run_depth(p: Params, images: Path, cameras: Path, points: Path, masks: Path | None, gt: Path, out: Path,
              figures: Path, model: Path | None = None, device: str = "cpu", log: logging.Logger | None = None,
              progress: Callable[[Iterable, str], Iterable] = lambda it, d: it) -> dict:
    """Compute the depth_set for all posed views with the chosen backend; returns the index.
    ``model``: the ONNX file (``p.model`` resolved) for the onnx backend."""
    log = log or logging.getLogger("stage.depth")
    t0 = time.monotonic()
    views, world_from_unit = load_views(images, cameras, masks)
    pts = load_points(points, world_from_unit, p.min_track)
    extra: dict = {"backend": p.backend, "world_from_unit": world_from_unit.tolist()}
    if p.backend == "plane_sweep":
        depths, confs, stats = plane_sweep_depths(views, pts, p, device, progress)
    elif p.backend == "onnx":
        from .onnx_backend import onnx_depths
        depths, confs, stats, info = onnx_depths(views, pts, p, model, device, progress)
        extra.update(info)
    elif p.backend == "gt":
        from .gt_backend import gt_depths
        depths, confs, stats, info = gt_depths(views, gt, cameras)
        extra.update(info)
    else:  # Params' Literal already refuses this; kept for direct callers
        raise ValueError(f"unknown depth backend {p.backend!r}")
    seconds = time.monotonic() - t0  # logged, not in the index: a rerun of the same depth writes the same bytes
    idx = write_depth_set(out, views, depths, confs, stats, extra)
    write_figures(figures, views, depths, confs, p.figure_views)
    cov = [s.get("coverage") for s in stats if s.get("coverage") is not None]
    log.info("depth (%s): %d views in %.1fs%s", p.backend, len(views), seconds,
             f", mean coverage {np.mean(cov):.1%}" if cov else "")
    return idx


def write_figures(folder: Path, views: list[View], depths: list[np.ndarray], confs: list[np.ndarray],
                  n: int) -> dict:
    """One PNG per chosen view (depth in turbo between its 2nd and 98th percentile, confidence in
    grey 0..1) plus the figures index; returns the index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    if n > 0 and views:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        picks = sorted(set(np.linspace(0, len(views) - 1, min(n, len(views))).round().astype(int).tolist()))
        for i in picks:
            v, d, c = views[i], depths[i], confs[i]
            valid = d > 0
            lo, hi = (np.percentile(d[valid], [2, 98]) if valid.any() else (0.0, 1.0))
            fig, ax = plt.subplots(1, 3, figsize=(10.5, 3.6), dpi=90)
            ax[0].imshow(v.image)
            ax[0].set_title(f"{v.id}")
            im = ax[1].imshow(np.where(valid, d, np.nan), cmap="turbo", vmin=lo, vmax=max(hi, lo + 1e-6))
            ax[1].set_title("depth (unit sphere)")
            fig.colorbar(im, ax=ax[1], fraction=0.046)
            im2 = ax[2].imshow(c, cmap="gray", vmin=0, vmax=1)
            ax[2].set_title(f"confidence (>=0.5: {(c[valid] >= 0.5).mean() if valid.any() else 0:.0%})")
            fig.colorbar(im2, ax=ax[2], fraction=0.046)
            for a in ax:
                a.axis("off")
            fig.tight_layout()
            name = f"depth_{v.id}.png"
            fig.savefig(folder / name)
            plt.close(fig)
            entries.append({"file": name, "title": f"Depth prior, view {v.id}",
                            "caption": "input | z-depth in the unit frame (turbo, 2-98th percentile; "
                                       "white = unknown) | confidence"})
    idx = {"schema": "figures", "figures": entries}
    write_json(folder / "index.json", idx)
    return idx
