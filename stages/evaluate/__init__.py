"""Evaluate a reconstruction against GT: DTU Chamfer, T&T F1, pose and depth errors, held-out PSNR.

Chosen here: exact point-to-triangle distances (vcglib grid search) on fixed-density samples
(DTU random-order radius thinning at spacing_rel x GT radius); T&T voxel downsampling at tau/2;
alignment of estimated poses by a trimmed-Umeyama Sim(3) on camera centres, refined by
point-to-plane ICP with the scale fixed; reconstruction points culled by dilated masks over all
views (GT masks in the GT frame when present, else the mask_set with the estimated cameras).
Crop: both meshes are scored only inside one sphere (GT frame, after alignment): the gt index's
``eval_sphere`` when it has one (a GT mesh holding more than the object, e.g. the synthetic room's
table top), else the GT bounding sphere times ``crop_margin``; metrics.json names it under ``crop``.
A reconstruction holding far more than the object (a whole room) never fails the evaluation: past
``max_points`` samples the spacing is raised and ``sampling.spacing_raised`` says so.
Without a GT mesh, metrics.json says ``has_gt: false`` and the geometry numbers are null.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np

from runner.context import StageContext, StageInputError
from stages.common.align import rotation_error_deg
from stages.common.cameras import Camera, read_camera_set, similarity_scale
from stages.common.io import DepthSet, FileIndex, GtIndex, read_mask, read_mask_set, read_ply, write_json

from .align import icp_refine, transform
from .depth import depth_metrics
from .distances import sample_surface
from .figures import write_figures
from .geometry import compare_meshes, crop_faces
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
    """Cull reconstruction samples outside the dilated masks (when masks exist and the GT has no eval_sphere, which decides instead)."""
    cull_dilate_rel: float = 0.02
    """Mask dilation radius relative to the larger image side."""
    depth_conf_min: float = 0.5
    """Confidence threshold for depth coverage and confident-pixel AbsRel."""
    seed: int = 0
    """Seed of the surface sampling."""
    crop_margin: float = 1.5
    """Without an eval_sphere in the GT: score only inside the GT bounding sphere times this (0 = no crop)."""
    max_points: int = 20_000_000
    """Sample budget per surface before thinning; past it the spacing is raised (and recorded), never a failure."""


def run(ctx: StageContext, params: Params) -> None:
    optional = {n: ctx.optional_input(n) for n in ("mesh", "cameras", "depth", "sdf", "masks")}
    evaluate(ctx.input("gt"), ctx.output("metrics"), ctx.output("figures"), params=params, log=ctx.log,
             timings=ctx.write_timings, **optional)


@dataclass(frozen=True)
class GroundTruth:
    """The gt artifact, read: its index, cameras and mesh (GT world frame) when it has them, and the
    object's bounding radius and centre."""
    index: GtIndex
    cameras: list[Camera] | None
    mesh: tuple[np.ndarray, np.ndarray] | None
    radius: float | None
    center: np.ndarray | None


def read_ground_truth(gt: Path) -> GroundTruth:
    index = GtIndex.read(gt)
    cams = read_camera_set(gt, index.cameras)[0] if index.available and index.cameras else None
    mesh = None
    if index.available and index.mesh:
        path = index.path(index.mesh)
        if not path.exists():
            raise StageInputError(f"{path}: GT mesh listed in the gt index is missing; rerun ingest")
        v, f, _ = read_ply(path)
        if f is None or len(f) == 0:
            raise StageInputError(f"{path}: GT mesh has no triangles; give a triangle mesh as gt_mesh")
        mesh = (v, f)
    if index.radius and index.center is not None:
        radius, center = index.radius, index.center
    elif mesh is not None:
        lo, hi = mesh[0].min(0), mesh[0].max(0)
        radius, center = float(np.linalg.norm(hi - lo) / 2), (lo + hi) / 2
    elif cams:
        c = np.array([k.center for k in cams])
        radius, center = float(np.linalg.norm(c - c.mean(0), axis=1).mean()), c.mean(0)
    else:
        radius, center = None, None
    return GroundTruth(index, cams, mesh, radius, center)


def _read_mesh(folder: Path, what: str, world_from_unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mesh vertices (in the reconstruction's world frame) and faces of a mesh artifact."""
    idx = FileIndex.read(folder, "mesh") if (Path(folder) / "index.json").exists() else FileIndex(Path(folder), "mesh.ply")
    if not idx.path.exists():
        raise StageInputError(f"{idx.path}: {what} mesh file missing; rerun the stage that writes it")
    v, f, _ = read_ply(idx.path)
    if f is None or len(f) == 0 or len(v) < 3:
        raise StageInputError(f"{idx.path}: {what} mesh has no triangles; evaluation needs a triangle mesh")
    return (transform(v, world_from_unit) if idx.frame == "unit" else v), f


def _alignment_mode(params: Params, pairs: list, est_cams, truth: GroundTruth, notes: list[str]) -> str:
    """none | cameras | cameras+icp: ``auto`` aligns unless the estimated cameras sit on the GT ones."""
    if params.align == "auto":
        if not pairs and est_cams and truth.cameras is None and truth.mesh is not None:
            notes.append("no GT cameras: the reconstruction is assumed to be in the GT frame")
        return "none" if not pairs or same_frame(pairs) else "cameras+icp"
    if params.align != "none" and len(pairs) < 3:
        raise StageInputError(f"evaluate.align: {params.align!r} needs >= 3 estimated cameras whose ids match GT "
                              f"cameras, found {len(pairs)}; set align: none or provide gt cameras")
    return params.align


def crop_sphere(params: Params, truth: GroundTruth) -> tuple[tuple[np.ndarray, float] | None, str | None]:
    """((center, radius), what it is) of the sphere both meshes are scored inside (GT frame), or (None, None)."""
    if truth.index.eval_sphere is not None:
        return truth.index.eval_sphere, "gt eval_sphere"
    if params.crop_margin > 0 and truth.center is not None and truth.radius:
        return (np.asarray(truth.center, float), params.crop_margin * truth.radius), \
            f"gt bounding sphere x {params.crop_margin:g}"
    return None, None


def _refine_by_icp(params: Params, rec: tuple[np.ndarray, np.ndarray], truth: GroundTruth,
                   gt_from_rec: np.ndarray) -> tuple[np.ndarray, dict]:
    """Point-to-plane ICP from the camera alignment (on the reconstruction inside the crop sphere
    grown by max_dist, when that holds any surface); info says how far ICP moved it."""
    crop, _ = crop_sphere(params, truth)
    if crop is not None:
        f = crop_faces(transform(rec[0], gt_from_rec), rec[1], crop[0], crop[1] + params.max_dist_rel * truth.radius)
        rec = (rec[0], f) if len(f) else rec
    pts, _ = sample_surface(*rec, params.icp_points, np.random.default_rng(params.seed + 1))
    refined, info = icp_refine(pts, *truth.mesh, gt_from_rec, params.max_dist_rel * truth.radius,
                               iters=params.icp_iters)
    correction = refined @ np.linalg.inv(gt_from_rec)
    scale = similarity_scale(correction)
    info["rotation_deg"] = rotation_error_deg(correction[:3, :3] / scale, np.eye(3))
    info["translation_rel"] = float(np.linalg.norm(correction[:3, 3] + correction[:3, :3] @ truth.center
                                                   - truth.center) / truth.radius)
    return refined, info


def _geometry(params: Params, rec: tuple[np.ndarray, np.ndarray], truth: GroundTruth, masks: Path | None, est_cams, gt_from_rec: np.ndarray) -> tuple[dict, dict]:
    """Chamfer / F1 block (and the arrays for the figures) of the reconstruction in the GT frame."""
    # an eval_sphere says what is scored (the object and the table top around it): object-only masks
    # would cull the reconstructed table that the GT holds, so the sphere replaces the masks there
    by_sphere = truth.index.eval_sphere is not None
    cull = cull_views(truth, masks, est_cams, gt_from_rec) if params.cull_masks and not by_sphere else None
    size = max((max(mk.shape) for _, _, mk in cull), default=0) if cull else 0
    crop, crop_source = crop_sphere(params, truth)
    geo, arrays = compare_meshes(transform(rec[0], gt_from_rec), rec[1], *truth.mesh, truth.radius,
                                 spacing_rel=params.spacing_rel, max_dist_rel=params.max_dist_rel,
                                 taus_rel=tuple(params.taus_rel), tau_rel=params.tau_rel,
                                 outliers=params.outliers, seed=params.seed, cull_views=cull,
                                 cull_dilate_px=int(round(params.cull_dilate_rel * size)),
                                 oversample=params.oversample, crop=crop, max_points=params.max_points)
    geo["culled_by"] = None if not cull else ("gt masks" if truth.index.masks else "mask_set")
    if geo["crop"] is not None:
        geo["crop"]["source"] = crop_source
    return geo, arrays


def evaluate(gt: Path, metrics_dir: Path, figures_dir: Path, params: Params = Params(), log=None,
             mesh: Path | None = None, cameras: Path | None = None, depth: Path | None = None,
             sdf: Path | None = None, masks: Path | None = None,
             timings: Callable[[dict], None] | None = None) -> dict:
    """Compute and write metrics.json (+ figures); returns the metrics dict. How long the parts took goes
    to ``timings`` (a callable taking a dict, e.g. ``StageContext.write_timings``), not into metrics.json,
    so an evaluation of the same inputs publishes the same bytes."""
    t_start = time.monotonic()
    seconds: dict[str, float] = {}
    truth = read_ground_truth(gt)
    m: dict[str, Any] = {"schema": "metrics", "has_gt": truth.mesh is not None, **{k: None for k in GEOMETRY_KEYS},
                         "tau_rel": params.tau_rel, "radius": truth.radius, "pose": None, "depth": None, "crop": None,
                         "notes": []}
    est_cams, world_from_unit = (read_camera_set(cameras)[:2] if cameras is not None else (None, np.eye(4)))
    pairs = match_cameras(est_cams, truth.cameras) if est_cams and truth.cameras else []
    mode = _alignment_mode(params, pairs, est_cams, truth, m["notes"])
    gt_from_rec = np.eye(4)
    if mode != "none":
        t0 = time.monotonic()
        gt_from_rec, inliers = camera_alignment(pairs)
        seconds["align_cameras_s"] = time.monotonic() - t0
        m["alignment"] = {"mode": mode, "camera_inliers": int(inliers.sum()), "cameras_matched": len(pairs)}
    if pairs:
        m["pose"] = pose_errors(pairs, gt_from_rec, truth.radius)
    arrays = None
    if truth.mesh is not None and mesh is not None:
        rec = _read_mesh(mesh, "reconstructed", world_from_unit)
        if mode == "cameras+icp":
            t0 = time.monotonic()
            gt_from_rec, m["alignment"]["icp"] = _refine_by_icp(params, rec, truth, gt_from_rec)
            seconds["icp_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        geo, arrays = _geometry(params, rec, truth, masks, est_cams, gt_from_rec)
        seconds["geometry_s"] = time.monotonic() - t0
        m.update(geo)
        if (raised := geo["sampling"]["spacing_raised"]) is not None:
            m["notes"].append(f"sampling spacing raised from {raised['from']:.4g} to {raised['to']:.4g} "
                              f"({raised['reason']})")
    elif truth.mesh is not None:
        m["notes"].append("no reconstructed mesh: geometry metrics are null")
    if m.get("alignment") is not None or mode == "none":
        m["gt_from_rec"] = gt_from_rec.tolist()
    if depth is not None and truth.index.available and truth.index.depths:
        ds = DepthSet.read(depth)
        to_gt = (similarity_scale(world_from_unit) if ds.frame == "unit" else 1.0) * similarity_scale(gt_from_rec)
        m["depth"] = depth_metrics(ds, truth.index, to_gt, params.depth_conf_min)
    if sdf is not None and (held := FileIndex.read(sdf, "sdf_model", "weights").fields.get("heldout")):
        m["heldout"], m["psnr"] = held, held.get("mean_psnr")
    m = _finite(m)
    Path(metrics_dir).mkdir(parents=True, exist_ok=True)
    write_json(Path(metrics_dir) / "metrics.json", m)
    up = None
    if truth.cameras:
        from stages.common.render import up_from_cameras
        up = up_from_cameras([c.cam_from_world for c in truth.cameras])
    write_figures(figures_dir, arrays, m, up, truth.center)
    if log:
        log.info("metrics: %s", {k: m[k] for k in GEOMETRY_KEYS})
    if timings is not None:
        timings({k: round(v, 3) for k, v in {**seconds, "total_s": time.monotonic() - t_start}.items()})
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


def cull_views(truth: GroundTruth, masks: Path | None, est_cams, gt_from_rec: np.ndarray):
    """(K, cam_from_GT-world, mask) per view for culling, or None when no masks exist."""
    if truth.index.masks and truth.cameras:
        return [(c.K, c.cam_from_world, read_mask(truth.index.path(truth.index.masks[c.id])))
                for c in truth.cameras if c.id in truth.index.masks]
    if masks is not None and est_cams:
        _, ms = read_mask_set(masks)
        rec_from_gt = np.linalg.inv(gt_from_rec)
        return [(c.K, c.cam_from_world @ rec_from_gt, ms[c.id]) for c in est_cams if c.id in ms]
    return None


# the names bench/run.py imports (old signatures); new code: read_ground_truth + cull_views
def _gt_cameras(gt_dir: Path, name: str | None) -> list[Camera] | None:
    return read_camera_set(gt_dir, name)[0] if name else None


def _cull_views(gt_index: dict, gt: Path, gt_cams, masks, est_cams, gt_from_rec):
    return cull_views(GroundTruth(GtIndex.read(gt), gt_cams, None, None, None), masks, est_cams, gt_from_rec)
