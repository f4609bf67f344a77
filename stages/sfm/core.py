"""Typed core of the sfm stage: poses by pycolmap SfM or imported, then undistort, normalise, write.

``reconstruct`` (SfM) and ``import_poses`` (known cameras) both end in ``write_outputs``: an image_set
with the registered images only (pinhole, undistorted), a camera_set (+ transforms.json and a COLMAP
text model for other tools), a point_cloud PLY in the world frame, and figures.
"""
from __future__ import annotations

import copy
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from runner.context import StageInputError
from stages.common import camera_formats as cf
from stages.common.cameras import Camera, write_camera_set
from stages.common.io import ImageSet, write_image_set, write_json, write_ply

from . import cascade, colmap
from .figures import write_figures
from .normalize import compute_bounds

log_ = logging.getLogger("stage.sfm")


@dataclass(frozen=True)
class Outputs:
    images: Path
    cameras: Path
    points: Path
    figures: Path


@dataclass(frozen=True)
class BoundsOptions:
    method: str = "auto"
    margin: float = 1.25
    percentile: float = 2.0
    user: dict | None = None
    frame: str = "long"


@dataclass
class Posed:
    """Registered cameras before undistortion: id -> (pycolmap camera, cam_from_world 4x4)."""
    entries: dict[str, tuple[object, np.ndarray]]
    unregistered: list[str]
    points: np.ndarray
    colors: np.ndarray
    track: np.ndarray
    stats: dict
    source: str
    fixed_unit: np.ndarray | None = None
    timings: dict = field(default_factory=dict)   # seconds per step: for timings.json, never in an artifact


def camera_groups(images: ImageSet, intrinsics: np.ndarray | None = None) -> list[colmap.CameraGroup]:
    """One group per (size, EXIF camera key, focal prior); known K (index or scene.yaml) makes a fixed group."""
    known = all("K" in e.fields for e in images.images) or intrinsics is not None
    groups: dict[tuple, list] = {}
    for e in images.images:
        K = np.asarray(e.fields["K"] if "K" in e.fields else intrinsics, dtype=np.float64) if known else None
        key = (e.width, e.height, str(e.fields.get("camera", "")), e.fields.get("focal_px"),
               None if K is None else tuple(np.round(K.ravel(), 9)))
        groups.setdefault(key, []).append(e.file)
    return [colmap.CameraGroup(tuple(v), None if k[4] is None else np.array(k[4]).reshape(3, 3), k[3])
            for k, v in groups.items()]


def rigid(M: np.ndarray) -> np.ndarray:
    """The nearest rigid pose (files print rotations with ~6 digits): R by SVD, camera centre kept."""
    M = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M[:3, :3])
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = -out[:3, :3] @ (-np.linalg.solve(M[:3, :3], M[:3, 3]))
    return out


def check_images(images: Path, min_images: int = 3) -> ImageSet:
    idx_path = Path(images) / "index.json"
    if not idx_path.exists():
        raise StageInputError(f"{idx_path}: missing; run the ingest stage first")
    index = ImageSet.read(images)
    n = len(index.images)
    if n < min_images:
        raise StageInputError(f"{idx_path}: only {n} image(s); SfM needs at least 3 overlapping photos "
                              "(add more views or give known poses with poses: import)")
    return index


def sfm_poses(images: Path, index: ImageSet, work: Path, opts: colmap.SfmOptions, min_fraction: float,
              intrinsics: np.ndarray | None = None, plan: cascade.Plan = cascade.Plan(),
              log: logging.Logger = log_) -> Posed:
    """pycolmap SfM through the cascade; raises StageInputError (one line) when too few images register."""
    res = cascade.run_cascade(Path(images), camera_groups(index, intrinsics), work, opts, plan, log)
    n, k = len(index.images), len(res.registered)
    tried = f"after {len(res.attempts)} tr{'y' if len(res.attempts) == 1 else 'ies'} ({cascade.tries_summary(res)})"
    if k < 3 or k < min_fraction * n:
        raise StageInputError(
            f"sfm: only {k} of {n} images registered {tried}, need at least 3 and {min_fraction:.0%}: "
            f"{cascade.failure_reason(res, opts.matching, opts.retrieval_neighbors)}"
            + ("; or lower sfm.min_registered_fraction" if k >= 3 else ""))
    sizes = sorted(res.model_sizes, reverse=True)
    if len(sizes) > 1 and sizes[1] >= 3 and sizes[1] >= 0.5 * sizes[0] and min_fraction >= 0.5 and k < 0.9 * n:
        # e.g. [3, 3]: two unrelated photo sets; keeping one model would silently drop half the photos
        raise StageInputError(
            f"sfm: only {k} of {n} images registered in one model {tried}: the best try left {len(sizes)} models of "
            f"{sizes} images; {cascade.failure_reason(res, opts.matching, opts.retrieval_neighbors)}; or set "
            "sfm.min_registered_fraction below 0.5 to keep the largest model")
    rec = res.reconstruction
    by_name = {e.file: e.id for e in index.images}
    entries = {}
    for i in rec.reg_image_ids():
        im = rec.images[i]
        M = np.eye(4)
        M[:3] = im.cam_from_world().matrix()
        entries[by_name[im.name]] = (copy.copy(im.camera), M)  # a copy: im.camera dies with rec
    pts = list(rec.points3D.values())
    attempts = [{**{k: v for k, v in asdict(a).items() if k != "seconds"},
                 "refine": {k: v for k, v in a.refine.items() if not k.endswith("_s")}} for a in res.attempts]
    stats = {"registered": k, "images": n, "model_sizes": res.model_sizes, "points": len(pts),
             "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
             "mean_track_length": float(rec.compute_mean_track_length()) if pts else 0.0,
             "options": {k: v for k, v in asdict(opts).items() if k != "num_threads"},  # how it ran, not what
             "attempts": attempts, "chosen_try": res.attempts[res.chosen].step,
             "pair_graph": asdict(res.graph), **{k: v for k, v in res.timings.items() if not k.endswith("_s")}}
    timings = {**{k: v for k, v in res.timings.items() if k.endswith("_s")},
               "tries_s": {a.step: a.seconds for a in res.attempts}}
    return Posed(entries, sorted(by_name[nm] for nm in res.unregistered),
                 np.array([p.xyz for p in pts]).reshape(-1, 3), np.array([p.color for p in pts], np.uint8).reshape(-1, 3),
                 np.array([p.track.length() for p in pts], np.int32), stats, "sfm", timings=timings)


def import_poses(images: Path, index: ImageSet, camera_file: Path, work: Path, opts: colmap.SfmOptions,
                 crop: str = "auto", points: str = "triangulate", log: logging.Logger = log_) -> Posed:
    """Known cameras from a transforms.json / COLMAP model / cameras.npz / Strecha cameras.json."""
    ids = [e.id for e in index.images]
    sizes = {e.id: (e.width, e.height) for e in index.images}
    native = {e.id: (e.fields.get("orig_width", e.width), e.fields.get("orig_height", e.height)) for e in index.images}
    try:  # sizes before ingest's downscaling, for files that store none (cameras.npz)
        cfile = cf.read_camera_file(camera_file, image_ids=ids, image_sizes=native, crop=crop)
    except (ValueError, KeyError, OSError) as err:
        raise StageInputError(f"{camera_file}: cannot read cameras ({err}); give a transforms.json, cameras.npz, "
                              "COLMAP model folder or Strecha cameras.json") from None
    cams = {c.id: c for c in cfile.cameras}
    hit = [i for i in ids if i in cams]
    if len(hit) < 1:
        raise StageInputError(f"{camera_file}: none of its {len(cams)} cameras (e.g. {sorted(cams)[:3]}) match an "
                              f"image id (e.g. {ids[:3]}); name frames after the image files")
    entries = {}
    for i in hit:
        c, (w, h) = cams[i], sizes[i]
        S = np.diag([w / c.width, h / c.height, 1.0])  # ingest may have downscaled the photos
        entries[i] = (colmap.opencv_camera(S @ c.K, cfile.dist.get(i), w, h), rigid(c.cam_from_world))
    pts, col, trk = np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32)
    how = "lookat"
    if points == "triangulate":
        try:
            by_id = {e.id: e.file for e in index.images}
            rec = colmap.triangulate_known(Path(images), [by_id[i] for i in hit], [entries[i][0] for i in hit],
                                           [entries[i][1] for i in hit], work, opts)
            p3 = list(rec.points3D.values())
            pts = np.array([p.xyz for p in p3]).reshape(-1, 3)
            col = np.array([p.color for p in p3], np.uint8).reshape(-1, 3)
            trk = np.array([p.track.length() for p in p3], np.int32)
            how = "triangulated"
        except Exception as err:  # pycolmap's triangulator refusing: keep the poses, say so
            log.warning("triangulation with known poses failed (%s); writing the cameras' look-at point", err)
    if how == "lookat":
        from .normalize import look_at_point
        pts = look_at_point(list(cams[i] for i in hit))[None]
        col, trk = np.full((1, 3), 255, np.uint8), np.zeros(1, np.int32)
    stats = {"registered": len(hit), "images": len(ids), "points": len(pts), "points_source": how,
             "format": cfile.format, "camera_file": str(camera_file)}
    return Posed(entries, sorted(set(ids) - set(hit)), pts, col, trk, stats, f"import:{cfile.format}", cfile.world_from_unit)


def write_outputs(images: Path, index: ImageSet, posed: Posed, out: Outputs, bounds: BoundsOptions,
                  log: logging.Logger = log_) -> dict:
    """Undistort the registered images, normalise, write all four artifacts; returns the camera_set index."""
    files = {e.id: e.file for e in index.images}
    ids = [e.id for e in index.images if e.id in posed.entries]
    rgbs, cams = [], []
    for i in ids:
        pcam, M = posed.entries[i]
        rgb, K = colmap.undistort(Path(images) / files[i], pcam)
        rgbs.append(rgb)
        cams.append(Camera(i, rgb.shape[1], rgb.shape[0], K, M))
    img_idx = write_image_set(out.images, ids, rgbs)
    for e, c in zip(img_idx["images"], cams):
        e["K"] = c.K.tolist()
    write_json(Path(out.images) / "index.json", img_idx)
    b = compute_bounds(cams, posed.points, posed.track, method=bounds.method, margin=bounds.margin,
                       percentile=bounds.percentile, user=bounds.user, fixed=posed.fixed_unit, frame=bounds.frame)
    log.info("%d cameras (%s); bounding sphere r=%.4g (%s), %.0f%% of sparse points inside", len(cams), posed.source,
             b.radius, b.method, 100 * (b.inside_share if b.inside_share == b.inside_share else 0))
    extra = {"source": posed.source, "unregistered": posed.unregistered, "bounds": b.report(), "stats": posed.stats,
             "exports": {"transforms": "transforms.json", "colmap": "colmap", "cameras_npz": "cameras_sphere.npz"}}
    cam_idx = write_camera_set(out.cameras, cams, b.world_from_unit, extra)
    rel = {c.id: f"../images/{c.id}.png" for c in cams}
    cf.write_transforms_json(Path(out.cameras) / "transforms.json", cams, rel, b.world_from_unit)
    cf.write_colmap_text(Path(out.cameras) / "colmap", cams, {c.id: f"{c.id}.png" for c in cams}, posed.points, posed.colors)
    cf.write_cameras_npz(Path(out.cameras) / "cameras_sphere.npz", cams, b.world_from_unit)
    Path(out.points).mkdir(parents=True, exist_ok=True)
    write_ply(Path(out.points) / "points.ply", posed.points,
              vertex_attrs={"red": posed.colors[:, 0], "green": posed.colors[:, 1], "blue": posed.colors[:, 2],
                            "track_length": posed.track.astype(np.int32)})
    write_json(Path(out.points) / "index.json", {"schema": "point_cloud", "file": "points.ply", "count": len(posed.points),
                                                 "frame": "world", "source": posed.stats.get("points_source", "sfm")})
    write_figures(out.figures, cams, posed.points, posed.colors, b.center, b.radius, ids, posed.unregistered, posed.source,
                  rgbs, b.method)
    return cam_idx
