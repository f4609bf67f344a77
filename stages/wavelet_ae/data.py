"""Depth maps in, normalised multi-scale training maps out; the view sharpness/closeness score.

Normalisation (per view): a pixel is valid when depth > 0, finite and confidence > ``conf_min``.
The valid depths are mapped affinely so that their 0.5 / 99.5 percentiles land on -1 / +1 (near is
-1, far is +1) and clipped to [-1, 1]; invalid pixels get ``fill`` (default +1: "far", so the
background reads as the far end of the range). The filled map is then resized (area when
shrinking, bilinear when enlarging) to the finest scale: long side = ``resolution``, both sides a
multiple of 8 so the coarser scales (1/2, 1/4) and their DWTs (1/2 again) stay integer. The map
therefore covers the whole image; a feature pixel (u, v) of an [h, w] map sits at image pixel
((u + 0.5) * W / w - 0.5, (v + 0.5) * H / h - 0.5).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runner.context import StageInputError
from stages.common.io import DepthSet, ImageSet, read_exr, read_rgb

from .params import Params


@dataclass
class View:
    """One normalised view: the finest-scale map and what is needed to undo the normalisation."""
    id: str
    depth: np.ndarray  # [h1, w1] float32 in [-1, 1], fill where invalid
    valid: np.ndarray  # [h1, w1] bool
    lo: float          # depth value mapped to -1
    hi: float          # depth value mapped to +1
    width: int         # original (image) width
    height: int        # original (image) height


def fit_size(height: int, width: int, resolution: int) -> tuple[int, int]:
    """Finest-scale (h1, w1): long side = resolution, both multiples of 8."""
    s = resolution / max(height, width)
    return (max(8, int(round(height * s / 8)) * 8), max(8, int(round(width * s / 8)) * 8))


def normalise(depth: np.ndarray, conf: np.ndarray | None, resolution: int, fill: float,
              conf_min: float, view_id: str) -> View:
    """depth [H, W], conf [H, W] or None -> View at the finest scale."""
    import cv2
    valid = np.isfinite(depth) & (depth > 0)
    if conf is not None:
        valid &= np.nan_to_num(conf) > conf_min
    H, W = depth.shape
    if valid.sum() < 16:
        raise StageInputError(f"depth {view_id}: fewer than 16 valid pixels (depth > 0 and confidence > "
                              f"{conf_min}); check the depth stage output or lower conf_min")
    lo, hi = np.percentile(depth[valid], [0.5, 99.5]).astype(np.float64)
    if hi - lo < 1e-9:
        hi = lo + 1e-6
    d = np.full((H, W), fill, np.float32)
    d[valid] = np.clip(2.0 * (depth[valid] - lo) / (hi - lo) - 1.0, -1.0, 1.0)
    h1, w1 = fit_size(H, W, resolution)
    interp = cv2.INTER_AREA if h1 * w1 < H * W else cv2.INTER_LINEAR
    d1 = cv2.resize(d, (w1, h1), interpolation=interp).astype(np.float32)
    v1 = cv2.resize(valid.astype(np.float32), (w1, h1), interpolation=interp) > 0.5
    return View(view_id, d1, v1, float(lo), float(hi), W, H)


def read_depth_folder(folder: Path, params: Params, what: str = "depth") -> list[View]:
    """A depth_set artifact (index.json) or a plain folder of depth EXRs (confidence = depth > 0),
    normalised at ``params.resolution`` with ``params.fill`` and ``params.conf_min``."""
    folder = Path(folder)
    norm = (params.resolution, params.fill, params.conf_min)
    if not folder.is_dir():
        raise StageInputError(f"{what}: {folder} is not a folder; give a depth_set folder or a folder of .exr")
    if not (folder / "index.json").is_file():
        files = sorted(p for p in folder.glob("*.exr") if "conf" not in p.stem)
        if not files:
            raise StageInputError(f"{what}: {folder} has neither index.json nor .exr depth maps")
        return [normalise(read_exr(p), None, *norm, p.stem) for p in files]
    ds = DepthSet.read(folder)
    if not ds.depths:
        raise StageInputError(f"{folder / 'index.json'}: no 'depths' entries; rerun the depth stage")
    views = []
    for e in ds.depths:
        for key, p in (("depth", ds.depth_path(e)), ("confidence", ds.confidence_path(e))):
            if p is None or not p.is_file():
                raise StageInputError(f"{folder / 'index.json'}: view {e.id}: {key} file {e.fields.get(key)!r} "
                                      "missing; rerun the depth stage")
        views.append(normalise(read_exr(ds.depth_path(e)), read_exr(ds.confidence_path(e)), *norm, e.id))
    return views


def view_scores(views: list[View], images_dir: Path | None) -> dict[str, float]:
    """Close-up detail score per view: the mean |Laplacian| of the grey image over the valid depth
    pixels times the valid fraction (sharp views that fill the frame score high). Without an
    image for a view, the Laplacian of the normalised depth is used instead."""
    import cv2
    files = {}
    if images_dir is not None and (Path(images_dir) / "index.json").is_file():
        ims = ImageSet.read(images_dir)
        files = {e.id: ims.path(e) for e in ims.images}
    scores = {}
    for v in views:
        h, w = v.depth.shape
        if v.id in files and files[v.id].is_file():
            g = cv2.cvtColor(read_rgb(files[v.id]), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
            g = cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA if g.shape[0] > h else cv2.INTER_LINEAR)
        else:
            g = v.depth
        lap = np.abs(cv2.Laplacian(g, cv2.CV_32F, ksize=3))
        frac = float(v.valid.mean())
        scores[v.id] = float(lap[v.valid].mean() * frac) if frac > 0 else 0.0
    return scores
