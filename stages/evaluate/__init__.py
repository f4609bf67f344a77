"""Evaluate a reconstruction against GT: DTU Chamfer, T&T F1, pose and depth errors, held-out PSNR.

Chosen here: exact point-to-triangle distances (vcglib grid search) on fixed-density samples
(DTU random-order radius thinning at spacing_rel x GT radius); T&T voxel downsampling at tau/2;
alignment of estimated poses by a trimmed-Umeyama Sim(3) on camera centres, refined by
point-to-plane ICP with the scale fixed; reconstruction points culled by dilated masks over all
views (GT masks in the GT frame when present, else the mask_set with the estimated cameras).
Without a GT mesh, metrics.json says ``has_gt: false`` and the geometry numbers are null.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from runner.context import StageContext, StageInputError
from stages.common.cameras import Camera, read_camera_set, similarity_scale
from stages.common.io import read_index, read_mask, read_mask_set, read_ply, write_json

from .align import icp_refine, transform
from .depth import depth_metrics
from .distances import sample_surface
from .figures import write_figures
from .geometry import compare_meshes
from .poses import camera_alignment, match_cameras, pose_errors, same_frame

GEOMETRY_KEYS = ("chamfer", "accuracy", "completeness", "chamfer_rel", "precision", "recall", "f1")


@dataclass(frozen=True)
class Params:
    spacing_rel: float = 0.005
    """Sample spacing on both surfaces (DTU thinning radius), relative to the GT bounding radius."""
    oversample: float = 2.0
    """Random samples per spacing^2 of area before thinning."""
    max_dist_rel: float = 0.1
    """DTU max distance relative to the GT radius (DTU: 20 mm on objects of ~200 mm radius)."""
    outliers: Literal["drop", "clamp"] = "drop"
    """Distances beyond max_dist: dropped from the means (DTU scripts) or clamped to it."""
    tau_rel: float = 0.005
    """Primary T&T threshold relative to the GT radius (the `f1` key)."""
    taus_rel: tuple[float, ...] = (0.005, 0.01)
    """All T&T thresholds reported under `fscore`."""
    align: Literal["auto", "none", "cameras", "cameras+icp"] = "auto"
    """auto: cameras+icp when estimated poses are not already in the GT frame, else none."""
    icp_points: int = 20000
    """Reconstruction samples used by ICP."""
    icp_iters: int = 20
    """Maximum ICP iterations."""
    cull_masks: bool = True
    """Cull reconstruction samples outside the dilated masks (when masks exist)."""
    cull_dilate_rel: float = 0.02
    """Mask dilation radius relative to the larger image side."""
    depth_conf_min: float = 0.5
    """Confidence threshold for depth coverage and confident-pixel AbsRel."""
    seed: int = 0
    """Seed of the surface sampling."""


def run(ctx: StageContext, params: Params) -> None:
    opt = {n: (ctx.input(n) if ctx.has_input(n) else None) for n in ("mesh", "cameras", "depth", "sdf", "masks")}
    evaluate(ctx.input("gt"), ctx.output("metrics"), ctx.output("figures"), params=params, log=ctx.log, **opt)


def _gt_cameras(gt_dir: Path, name: str | None) -> list[Camera] | None:
    if not name:
        return None
    return read_camera_set(gt_dir, name)[0]


def _read_mesh(folder: Path, what: str, world_from_unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mesh vertices (in the reconstruction's world frame) and faces of a mesh artifact."""
    idx = read_index(folder) if (Path(folder) / "index.json").exists() else {"file": "mesh.ply"}
    path = Path(folder) / idx.get("file", "mesh.ply")
    if not path.exists():
        raise StageInputError(f"{path}: {what} mesh file missing; rerun the stage that writes it")
    v, f, _ = read_ply(path)
    if f is None or len(f) == 0 or len(v) < 3:
        raise StageInputError(f"{path}: {what} mesh has no triangles; evaluation needs a triangle mesh")
    return (transform(v, world_from_unit) if idx.get("frame") == "unit" else v), f


def evaluate(gt: Path, metrics_dir: Path, figures_dir: Path, params: Params = Params(), log=None,
             mesh: Path | None = None, cameras: Path | None = None, depth: Path | None = None,
             sdf: Path | None = None, masks: Path | None = None) -> dict:
    """Compute and write metrics.json (+ figures); returns the metrics dict."""
    t_start = time.monotonic()
    timings: dict[str, float] = {}
    gi = read_index(gt)
    if gi.get("schema") != "gt":
        raise StageInputError(f"{Path(gt) / 'index.json'}: not a gt artifact (schema {gi.get('schema')!r})")
    avail = bool(gi.get("available"))
    gt_cams = _gt_cameras(gt, gi.get("cameras")) if avail else None
    gt_mesh = _read_mesh_file(gt, gi["mesh"]) if avail and gi.get("mesh") else None
    m: dict = {"schema": "metrics", "has_gt": gt_mesh is not None, **{k: None for k in GEOMETRY_KEYS},
               "tau_rel": params.tau_rel, "radius": None, "pose": None, "depth": None, "notes": []}
    radius, center = _radius_center(gi, gt_mesh, gt_cams)
    m["radius"] = radius
    est_cams, wfu = (read_camera_set(cameras)[:2] if cameras is not None else (None, np.eye(4)))
    pairs = match_cameras(est_cams, gt_cams) if est_cams and gt_cams else []
    mode = params.align
    if mode == "auto":
        mode = "none" if not pairs or same_frame(pairs) else "cameras+icp"
        if not pairs and est_cams and gt_cams is None and gt_mesh is not None:
            m["notes"].append("no GT cameras: the reconstruction is assumed to be in the GT frame")
    elif mode != "none" and len(pairs) < 3:
        raise StageInputError(f"evaluate.align: {mode!r} needs >= 3 estimated cameras whose ids match GT "
                              f"cameras, found {len(pairs)}; set align: none or provide gt cameras")
    gt_from_rec = np.eye(4)
    if mode != "none":
        t0 = time.monotonic()
        gt_from_rec, inl = camera_alignment(pairs)
        timings["align_cameras_s"] = time.monotonic() - t0
        m["alignment"] = {"mode": mode, "camera_inliers": int(inl.sum()), "cameras_matched": len(pairs)}
    if pairs:
        m["pose"] = pose_errors(pairs, gt_from_rec, radius)
    arrays = None
    if gt_mesh is not None and mesh is not None:
        rv, rf = _read_mesh(mesh, "reconstructed", wfu)
        if mode == "cameras+icp":
            t0 = time.monotonic()
            pts, _ = sample_surface(rv, rf, params.icp_points, np.random.default_rng(params.seed + 1))
            cam_only = gt_from_rec
            gt_from_rec, info = icp_refine(pts, *gt_mesh, gt_from_rec, params.max_dist_rel * radius,
                                           iters=params.icp_iters)
            D = gt_from_rec @ np.linalg.inv(cam_only)
            s = similarity_scale(D)
            info["rotation_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3] / s) - 1) / 2, -1, 1))))
            info["translation_rel"] = float(np.linalg.norm(D[:3, 3] + D[:3, :3] @ center - center) / radius)
            m["alignment"]["icp"] = info
            timings["icp_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        cull = _cull_views(gi, gt, gt_cams, masks, est_cams, gt_from_rec) if params.cull_masks else None
        size = max((max(mk.shape) for _, _, mk in cull), default=0) if cull else 0
        geo, arrays = compare_meshes(transform(rv, gt_from_rec), rf, *gt_mesh, radius,
                                     spacing_rel=params.spacing_rel, max_dist_rel=params.max_dist_rel,
                                     taus_rel=tuple(params.taus_rel), tau_rel=params.tau_rel,
                                     outliers=params.outliers, seed=params.seed, cull_views=cull,
                                     cull_dilate_px=int(round(params.cull_dilate_rel * size)),
                                     oversample=params.oversample)
        timings["geometry_s"] = time.monotonic() - t0
        m.update(geo)
        m["culled_by"] = None if not cull else ("gt masks" if gi.get("masks") else "mask_set")
    elif gt_mesh is not None:
        m["notes"].append("no reconstructed mesh: geometry metrics are null")
    if m.get("alignment") is not None or mode == "none":
        m["gt_from_rec"] = gt_from_rec.tolist()
    if depth is not None and avail and gi.get("depths"):
        di = read_index(depth)
        s = (similarity_scale(wfu) if di.get("frame", "unit") == "unit" else 1.0) * similarity_scale(gt_from_rec)
        m["depth"] = depth_metrics(depth, di, gt, gi, s, params.depth_conf_min)
    if sdf is not None:
        held = read_index(sdf).get("heldout")
        if held:
            m["heldout"] = held
            m["psnr"] = held.get("mean_psnr")
    timings["total_s"] = time.monotonic() - t_start
    m["timings"] = timings
    m = _finite(m)
    Path(metrics_dir).mkdir(parents=True, exist_ok=True)
    write_json(Path(metrics_dir) / "metrics.json", m)
    up = None
    if gt_cams:
        from stages.common.render import up_from_cameras
        up = up_from_cameras([c.cam_from_world for c in gt_cams])
    write_figures(figures_dir, arrays, m, up, center)
    if log:
        log.info("metrics: %s", {k: m[k] for k in GEOMETRY_KEYS})
    return m


def _finite(x):
    """NaN / inf -> None, recursively (metrics.json must be strict JSON)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def _read_mesh_file(gt: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    path = Path(gt) / name
    if not path.exists():
        raise StageInputError(f"{path}: GT mesh listed in the gt index is missing; rerun ingest")
    v, f, _ = read_ply(path)
    if f is None or len(f) == 0:
        raise StageInputError(f"{path}: GT mesh has no triangles; give a triangle mesh as gt_mesh")
    return v, f


def _radius_center(gi: dict, gt_mesh, gt_cams) -> tuple[float | None, np.ndarray | None]:
    if gi.get("radius") and gi.get("center") is not None:
        return float(gi["radius"]), np.array(gi["center"], float)
    if gt_mesh is not None:
        lo, hi = gt_mesh[0].min(0), gt_mesh[0].max(0)
        return float(np.linalg.norm(hi - lo) / 2), (lo + hi) / 2
    if gt_cams:
        c = np.array([k.center for k in gt_cams])
        return float(np.linalg.norm(c - c.mean(0), axis=1).mean()), c.mean(0)
    return None, None


def _cull_views(gi, gt, gt_cams, masks, est_cams, gt_from_rec):
    """(K, cam_from_GT-world, mask) per view for culling, or None when no masks exist."""
    if gi.get("masks") and gt_cams:
        by = {c.id: c for c in gt_cams}
        return [(by[e["id"]].K, by[e["id"]].cam_from_world, read_mask(Path(gt) / e["file"]))
                for e in gi["masks"] if e["id"] in by]
    if masks is not None and est_cams:
        _, ms = read_mask_set(masks)
        rec_from_gt = np.linalg.inv(gt_from_rec)
        return [(c.K, c.cam_from_world @ rec_from_gt, ms[c.id]) for c in est_cams if c.id in ms]
    return None
