"""pycolmap SfM: SIFT extraction, matching, incremental/global mapping, undistortion to pinhole.

The feature/match database and the mapped model live in a work folder (the stage's checkpoint
folder): pycolmap skips images whose features are in the database and pairs already matched, and a
finished model is reloaded, so a killed run resumes without re-extracting. Camera groups: one
pycolmap camera per group (images of one EXIF camera/size); a group with known K is a fixed PINHOLE
camera (held constant in bundle adjustment), others use ``camera_model`` with a focal prior.
"""
from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

log_ = logging.getLogger("stage.sfm")


@dataclass(frozen=True)
class CameraGroup:
    names: tuple[str, ...]            # image file names (relative to the image folder)
    K: np.ndarray | None = None       # known pinhole intrinsics, else estimated
    focal_px: float | None = None     # focal prior in pixels (EXIF), else 1.2 * max(w, h)


@dataclass(frozen=True)
class SfmOptions:
    max_image_size: int = 1200
    max_num_features: int = 4096
    camera_model: str = "SIMPLE_RADIAL"
    matching: str = "exhaustive"      # exhaustive | sequential
    sequential_overlap: int = 10
    mapper: str = "incremental"       # incremental | global
    refine_principal_point: bool = False
    num_threads: int = -1
    seed: int = 0
    peak_threshold: float = 0.02 / 3   # SIFT DoG threshold (COLMAP's default); lower: more features
    guided_matching: bool = False
    domain_size_pooling: bool = False
    refine_outlier_factor: float = 2.0  # after mapping: drop points with error > this x median, re-run BA; 0: off
    refine_rounds: int = 3


@dataclass
class SfmResult:
    reconstruction: pycolmap.Reconstruction
    registered: list[str]             # image names
    unregistered: list[str]
    model_sizes: list[int]            # registered images per model pycolmap found, largest first
    timings: dict[str, float]


def _done(work: Path, step: str) -> bool:
    return (work / f"{step}.done").exists()


def _mark(work: Path, step: str) -> None:
    (work / f"{step}.done").write_text("ok\n")


def extract(db: Path, image_dir: Path, groups: Sequence[CameraGroup], opts: SfmOptions) -> None:
    """SIFT features of every image into ``db``, one camera per group."""
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = opts.max_image_size
    eo.sift.max_num_features = opts.max_num_features
    eo.sift.peak_threshold = opts.peak_threshold
    eo.sift.domain_size_pooling = opts.domain_size_pooling
    eo.num_threads = opts.num_threads
    for g in groups:
        ro = pycolmap.ImageReaderOptions()
        if g.K is not None:
            K = np.asarray(g.K, dtype=np.float64)
            ro.camera_model = "PINHOLE"
            ro.camera_params = ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        else:
            ro.camera_model = opts.camera_model
            if g.focal_px:
                ro.camera_params = _params_with_focal(opts.camera_model, float(g.focal_px), image_dir / g.names[0])
        pycolmap.extract_features(db, image_dir, image_names=list(g.names), camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=ro, extraction_options=eo, device=pycolmap.Device.auto)


def _params_with_focal(model: str, f: float, sample: Path) -> str:
    import cv2
    h, w = cv2.imread(str(sample), cv2.IMREAD_UNCHANGED).shape[:2]
    cam = pycolmap.Camera.create_from_model_name(1, model, f, w, h)
    return ",".join(repr(float(v)) for v in cam.params)


def match(db: Path, opts: SfmOptions) -> None:
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opts.num_threads
    mo.guided_matching = opts.guided_matching
    if opts.matching == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = opts.sequential_overlap
        po.quadratic_overlap = True  # links frames 2^k apart too: loop-ish overlap without a vocabulary tree
        pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.auto)
    else:
        pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.auto)


def known_camera_ids(db: Path) -> set[int]:
    """Database ids of the fixed PINHOLE cameras (known K)."""
    d = pycolmap.Database.open(db)
    try:
        return {c.camera_id for c in d.read_all_cameras() if c.model.name == "PINHOLE" and c.has_prior_focal_length}
    finally:
        d.close()


def map_images(db: Path, image_dir: Path, out: Path, opts: SfmOptions) -> dict[int, pycolmap.Reconstruction]:
    out.mkdir(parents=True, exist_ok=True)
    fixed = known_camera_ids(db)
    if opts.mapper == "global":
        go = pycolmap.GlobalPipelineOptions()
        go.random_seed = opts.seed
        go.num_threads = opts.num_threads
        go.mapper.bundle_adjustment.refine_principal_point = opts.refine_principal_point and not fixed
        if fixed:
            go.mapper.bundle_adjustment.refine_focal_length = False
            go.mapper.bundle_adjustment.refine_extra_params = False
        return pycolmap.global_mapping(db, image_dir, out, go)
    io = pycolmap.IncrementalPipelineOptions()
    io.random_seed = opts.seed
    io.num_threads = opts.num_threads
    io.ba_refine_principal_point = opts.refine_principal_point
    io.constant_cameras = fixed
    io.mapper.constant_cameras = fixed
    return pycolmap.incremental_mapping(db, image_dir, out, io)


def refine(rec: pycolmap.Reconstruction, opts: SfmOptions, fixed: bool) -> dict:
    """Drop points whose reprojection error exceeds ``refine_outlier_factor`` x the median, then a
    global bundle adjustment; ``refine_rounds`` times. COLMAP keeps points up to 4 px, which on small
    images biases the poses (synthetic 256 px demo: median rotation error 0.64 -> 0.19 deg)."""
    before = rec.compute_mean_reprojection_error()
    removed = 0
    for _ in range(opts.refine_rounds if opts.refine_outlier_factor > 0 else 0):
        rec.update_point_3d_errors()
        errs = np.array([p.error for p in rec.points3D.values()])
        if len(errs) < 50:
            break
        thr = opts.refine_outlier_factor * float(np.median(errs))
        for pid in [pid for pid, p in rec.points3D.items() if p.error > thr]:
            rec.delete_point3D(pid)
            removed += 1
        bo = pycolmap.BundleAdjustmentOptions()
        bo.refine_focal_length = bo.refine_extra_params = not fixed
        bo.refine_principal_point = opts.refine_principal_point and not fixed
        pycolmap.bundle_adjustment(rec, bo)
    rec.update_point_3d_errors()
    return {"refine_removed_points": removed, "refine_error_before_px": float(before),
            "refine_error_after_px": float(rec.compute_mean_reprojection_error())}


def run_sfm(image_dir: Path, groups: Sequence[CameraGroup], work: Path, opts: SfmOptions,
            log: logging.Logger = log_) -> SfmResult:
    """Extract, match and map (each step resumable from ``work``); the largest model wins."""
    import time
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    names = [n for g in groups for n in g.names]
    timings: dict[str, float] = {}
    if not _done(work, "extract"):
        t = time.perf_counter()
        extract(db, image_dir, groups, opts)
        _mark(work, "extract")
        timings["extract_s"] = time.perf_counter() - t
        log.info("features of %d images in %.1fs", len(names), timings["extract_s"])
    if not _done(work, "match"):
        t = time.perf_counter()
        match(db, opts)
        _mark(work, "match")
        timings["match_s"] = time.perf_counter() - t
        log.info("%s matching in %.1fs", opts.matching, timings["match_s"])
    model_dir = work / "model"
    if _done(work, "map") and (model_dir / "images.bin").exists():
        rec = pycolmap.Reconstruction(str(model_dir))
        sizes = [int(s) for s in (work / "map.done").read_text().split()[1:]] or [rec.num_reg_images()]
    else:
        t = time.perf_counter()
        scratch = work / "mapping"
        shutil.rmtree(scratch, ignore_errors=True)
        models = map_images(db, image_dir, scratch, opts)
        timings["map_s"] = time.perf_counter() - t
        recs = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
        sizes = [r.num_reg_images() for r in recs]
        rec = recs[0] if recs else pycolmap.Reconstruction()
        if recs:
            t = time.perf_counter()
            timings.update(refine(rec, opts, bool(known_camera_ids(db))))
            timings["refine_s"] = time.perf_counter() - t
            shutil.rmtree(model_dir, ignore_errors=True)
            model_dir.mkdir()
            rec.write_binary(str(model_dir))
        (work / "map.done").write_text("ok " + " ".join(map(str, sizes)) + "\n")
        shutil.rmtree(scratch, ignore_errors=True)
        log.info("%s mapping in %.1fs: models with %s images", opts.mapper, timings["map_s"], sizes or [0])
    reg = sorted(rec.images[i].name for i in rec.reg_image_ids()) if sizes else []
    return SfmResult(rec, reg, sorted(set(names) - set(reg)), sizes, timings)


# -- undistortion -------------------------------------------------------------------------------
def opencv_camera(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> pycolmap.Camera:
    """pycolmap camera of pinhole K + OpenCV distortion [k1, k2, p1, p2, k3] (PINHOLE when all zero)."""
    K = np.asarray(K, dtype=np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    if not np.any(d):
        cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 1.0, width, height)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    elif d[4] == 0:
        cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 1.0, width, height)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[:4]]
    else:
        cam = pycolmap.Camera.create_from_model_name(1, "FULL_OPENCV", 1.0, width, height)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[:4], d[4], 0, 0, 0, 0, 0, 0, 0]
    return cam


def undistort(image_path: Path, cam: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    """(RGB [H, W, 3] uint8, pinhole K [3, 3]). Pinhole cameras pass through unchanged (same size);
    others go through pycolmap's undistortion (no blank pixels, size close to the input's)."""
    from stages.common.io import read_rgb
    if cam.model.name in ("PINHOLE", "SIMPLE_PINHOLE"):
        return read_rgb(image_path), np.asarray(cam.calibration_matrix(), dtype=np.float64)
    bmp = pycolmap.Bitmap.from_array(read_rgb(image_path))
    out, ucam = pycolmap.undistort_image(pycolmap.UndistortCameraOptions(), bmp, cam)
    rgb = np.asarray(out.to_array(), dtype=np.uint8)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, 2)
    return rgb, np.asarray(ucam.calibration_matrix(), dtype=np.float64)


def triangulate_known(image_dir: Path, names: Sequence[str], cams: Sequence[pycolmap.Camera],
                      cam_from_world: Sequence[np.ndarray], work: Path, opts: SfmOptions) -> pycolmap.Reconstruction:
    """Sparse points for known poses: features + matches into ``work``, then pycolmap's triangulator."""
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    if not _done(work, "extract"):
        eo = pycolmap.FeatureExtractionOptions()
        eo.max_image_size, eo.sift.max_num_features, eo.num_threads = opts.max_image_size, opts.max_num_features, opts.num_threads
        for n, c in zip(names, cams):
            ro = pycolmap.ImageReaderOptions()
            ro.camera_model = c.model.name
            ro.camera_params = ",".join(repr(float(v)) for v in c.params)
            pycolmap.extract_features(db, image_dir, image_names=[n], camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=ro, extraction_options=eo, device=pycolmap.Device.auto)
        _mark(work, "extract")
    if not _done(work, "match"):
        match(db, opts)
        _mark(work, "match")
    d = pycolmap.Database.open(db)
    rec = pycolmap.Reconstruction()
    try:
        pose = dict(zip(names, cam_from_world))
        for img in d.read_all_images():
            cam = d.read_camera(img.camera_id)
            rec.add_camera_with_trivial_rig(cam)
            kp = np.asarray(d.read_keypoints(img.image_id), dtype=np.float64)[:, :2]
            im = pycolmap.Image(name=img.name, camera_id=img.camera_id, image_id=img.image_id, keypoints=kp)
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(np.asarray(pose[img.name], dtype=np.float64)[:3, :4]))
    finally:
        d.close()
    out = work / "triangulated"
    out.mkdir(exist_ok=True)
    io = pycolmap.IncrementalPipelineOptions()
    io.num_threads = opts.num_threads
    return pycolmap.triangulate_points(rec, db, image_dir, out, options=io)
