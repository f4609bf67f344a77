"""GT depth as a depth prior (ablations, upper bounds): the scene's GT z-depth mapped into the unit frame.

The GT lives in its own world frame (gt/cameras.json), the camera_set in the SfM world frame plus
``world_from_unit``. The two world frames differ by a similarity, found by a robust (trimmed)
Umeyama fit of the camera centres matched by id; z-depth scales by its scale s, and by 1 / s_unit
into the unit frame: d_unit = d_gt * s / s_unit. GT depth must be on the camera's pixel grid.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from runner.context import StageInputError
from stages.common.align import robust_umeyama
from stages.common.cameras import read_camera_set, similarity_scale
from stages.common.io import GtIndex, read_exr

from .views import View


def gt_to_world_scale(gt_dir: Path, cameras: Path) -> tuple[float, float, int]:
    """(s, relative rms of the centre fit, matched cameras) for sfm_world ~ s R gt_world + t."""
    gt = GtIndex.read(gt_dir)
    if not gt.cameras:
        raise StageInputError(f"{gt_dir}/index.json: GT has no cameras, so GT depth cannot be put in the SfM "
                              "frame; add gt_cameras to scene.yaml or use backend plane_sweep")
    if not gt.path(gt.cameras).is_file():
        raise StageInputError(f"{gt.path(gt.cameras)}: GT cameras file missing; rerun ingest")
    gt_cams, _, _ = read_camera_set(gt_dir, gt.cameras)
    sfm_cams, _, _ = read_camera_set(cameras)
    gt_c = {c.id: c.center for c in gt_cams}
    pairs = [(gt_c[c.id], c.center) for c in sfm_cams if c.id in gt_c]
    if len(pairs) < 3:
        raise StageInputError(f"{gt.path(gt.cameras)}: only {len(pairs)} camera ids match the camera_set "
                              "(need 3); GT cameras must use the image ids")
    src, dst = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    s, R, t, inl = robust_umeyama(src, dst)
    res = np.linalg.norm(dst[inl] - (s * src[inl] @ R.T + t), axis=1)
    spread = np.linalg.norm(dst - dst.mean(0), axis=1).mean() + 1e-12
    return float(s), float(np.sqrt((res ** 2).mean()) / spread), len(pairs)


def gt_depths(views: list[View], gt_dir: Path, cameras: Path):
    """(depths, confidences, per-view stats, index info) from the GT depth maps."""
    gt = GtIndex.read(gt_dir)
    if not gt.available or not gt.depths:
        raise StageInputError(f"{gt_dir}/index.json: the scene has no GT depth (available: "
                              f"{gt.available}); use backend plane_sweep or onnx")
    _, world_from_unit, _ = read_camera_set(cameras)
    s, rms, n = gt_to_world_scale(gt_dir, cameras)
    k = s / similarity_scale(world_from_unit)
    files = gt.depths
    depths, confs, stats = [], [], []
    for v in views:
        if v.id not in files:
            depths.append(np.zeros(v.hw, np.float32))
            confs.append(np.zeros(v.hw, np.float32))
            stats.append({"gt": False})
            continue
        g = read_exr(Path(gt_dir) / files[v.id])
        if g.shape != v.hw:
            raise StageInputError(f"{gt_dir}/{files[v.id]}: GT depth is {g.shape[1]}x{g.shape[0]} but image {v.id} "
                                  f"is {v.hw[1]}x{v.hw[0]}; GT depth must be on the image's pixel grid")
        d = np.where(np.isfinite(g) & (g > 0), g * k, 0).astype(np.float32)
        if v.mask is not None:
            d = d * v.mask
        depths.append(d)
        confs.append((d > 0).astype(np.float32))
        stats.append({"gt": True})
    return depths, confs, stats, {"gt_scale_to_unit": k, "gt_camera_fit_rel_rms": rms, "gt_cameras_matched": n}
