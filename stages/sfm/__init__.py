"""Camera poses by pycolmap SfM (or imported), undistortion to pinhole, normalisation into the unit sphere.

Choices: SIFT on images downscaled to ``max_image_size``; a fixed PINHOLE camera when every image
carries a known K (synthetic scenes, scene.yaml ``intrinsics``), else ``SIMPLE_RADIAL`` with one camera
per size/EXIF group; exhaustive matching up to ``exhaustive_max_images`` images, above that retrieval
(a vocabulary tree of the scene's own SIFT descriptors, no order assumed; ``sequential`` is for video);
incremental mapping inside a cascade of logged tries (cascade.py: wider matching, relaxed thresholds,
small-image SIFT with guided matching, optional learned features and matcher from the user's ONNX
files, the global mapper, the left-out images registered into the best model with their pairs matched again
at a looser ratio test, merging of partial models) that stops at the first try registering
``target_registered_fraction`` of the images; the best model is kept and failed images are listed
(``unregistered`` in the camera_set, and a figure); then points with reprojection error above 2x the
median are dropped and the model bundle-adjusted again (COLMAP keeps up to 4 px). Principal-point
refinement is off by default (it needs strong geometry; on Strecha-like sets it cuts rotation error
~5x). ``poses: import`` reads scene.yaml ``cameras:`` instead. The feature/match databases, each
try's models and the final model live in ctx.checkpoint_dir, so an interrupted run resumes without
re-extracting. Bounds: percentile-trimmed sparse points seen by >= 3 views (or scene.yaml
``bounds: {center, radius}``, or a cameras.npz scale_mat) -> world_from_unit.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from runner.context import StageContext, StageInputError
from stages.common.io import ImageSet

from .cascade import DEFAULT_CASCADE, STEPS, Plan, check_steps
from .colmap import SfmOptions
from .learned import LearnedModels
from .learned import load as load_learned
from .core import BoundsOptions, Outputs, check_images, import_poses, sfm_poses, write_outputs
from .normalize import check_user_bounds


@dataclass(frozen=True)
class Params:
    max_image_size: int = 1200
    """Longest image side for SIFT extraction, pixels (poses are reported at the input size)."""
    max_num_features: int = 4096
    """SIFT features kept per image."""
    camera_model: Literal["auto", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE"] = "auto"
    """auto: fixed PINHOLE when every image has a known K, else SIMPLE_RADIAL."""
    matching: Literal["auto", "exhaustive", "retrieval", "sequential"] = "auto"
    """auto: exhaustive up to exhaustive_max_images images, retrieval above (unordered); sequential: video frames."""
    exhaustive_max_images: int = 150
    """Largest image count matched exhaustively when matching is auto."""
    retrieval_neighbors: int = 30
    """Retrieval matching: nearest images (by a vocabulary tree of the scene's SIFT) matched per image."""
    sequential_overlap: int = 10
    """Neighbours matched per frame in sequential matching (plus 2^k-apart frames)."""
    cascade: tuple[str, ...] = DEFAULT_CASCADE
    """SfM tries in order until one registers target_registered_fraction (stages/sfm/cascade.py; [first]: one try)."""
    target_registered_fraction: float = 0.95
    """A try that registers this share of the images ends the cascade."""
    features_onnx: str | None = None
    """Optional learned feature model (ALIKED/SuperPoint ONNX, LightGlue-ONNX export) for the cascade's learned try."""
    matcher_onnx: str | None = None
    """Optional LightGlue ONNX matcher for those features (both or neither)."""
    mapper: Literal["incremental", "global"] = "incremental"
    """pycolmap incremental mapping, or its built-in global (GLOMAP) mapper."""
    refine_principal_point: bool = False
    """Refine the principal point in bundle adjustment (helps on wide, well-textured sets such as Strecha)."""
    refine_outlier_factor: float = 2.0
    """After mapping, drop points with reprojection error > this x the median and bundle-adjust (0: off)."""
    refine_rounds: int = 3
    """Rounds of that outlier filter + global bundle adjustment."""
    peak_threshold: float | None = None
    """SIFT DoG threshold; None: 0.002 for images of <= 640 px (more features), else COLMAP's 0.0067."""
    min_registered_fraction: float = 0.5
    """Fail when fewer than this share of the images register (>= 0.5: also when they split into two comparable models)."""
    bounds_from: Literal["auto", "points", "cameras"] = "auto"
    """Bounding sphere: auto (the points' sphere, or the object the photos frame where the points hold the room), trimmed sparse points, or around the cameras' look-at point."""
    bounds_frame: Literal["long", "mean"] = "long"
    """Auto bounds of an object in a room: the sphere the photos frame reaches the image's long-side margin (long) or the mean of the two margins (mean, smaller: it cut the fox's ears and snout)."""
    bounds_margin: float = 1.25
    """Bounding radius multiplier."""
    bounds_percentile: float = 2.0
    """Per-axis percentile trimmed from each side of the sparse points."""
    import_points: Literal["triangulate", "lookat"] = "triangulate"
    """With poses: import, triangulate sparse points with the known poses, or write only the look-at point."""
    npz_crop: Literal["auto", "none", "monosdf_dtu"] = "auto"
    """cameras.npz intrinsics fix (MonoSDF DTU crop: cx -= 200, K[:2] *= 384/1200); auto detects it."""
    num_threads: int = -1
    """pycolmap threads (-1: all cores)."""
    seed: int = 0
    """pycolmap random seed: mapping, and the RANSAC of each pair's verification (so matching does not depend on threads or resumes)."""


def _intrinsics(cfg) -> np.ndarray | None:
    v = cfg.get("intrinsics")
    if v is None:
        return None
    if isinstance(v, dict) and {"fx", "cx", "cy"} <= set(v):
        return np.array([[v["fx"], 0, v["cx"]], [0, v.get("fy", v["fx"]), v["cy"]], [0, 0, 1]], dtype=np.float64)
    K = np.asarray(v, dtype=np.float64)
    if K.shape != (3, 3):
        raise StageInputError("scene.yaml: intrinsics must be {fx, fy, cx, cy} or a 3x3 K in pixels of the images")
    return K


def _learned(ctx: StageContext, params: Params) -> LearnedModels | None:
    """The learned try's ONNX files, resolved and opened once to check their inputs and outputs."""
    if bool(params.features_onnx) != bool(params.matcher_onnx):
        given, other = ("features_onnx", "matcher_onnx") if params.features_onnx else ("matcher_onnx", "features_onnx")
        raise StageInputError(f"sfm.{given}: needs sfm.{other} too (learned features are matched by the learned "
                              "matcher); give both ONNX files or neither")
    if not params.features_onnx:
        return None
    models = LearnedModels(ctx.param_path(params.features_onnx, "sfm.features_onnx"),
                           ctx.param_path(params.matcher_onnx, "sfm.matcher_onnx"))
    load_learned(models)
    return models


def _options(params: Params, index: ImageSet, model: str, learned: LearnedModels | None = None
             ) -> tuple[SfmOptions, Plan]:
    """The first try's pycolmap options and the cascade plan, resolved for these images."""
    n = len(index.images)
    matching = params.matching if params.matching != "auto" else (
        "exhaustive" if n <= params.exhaustive_max_images else "retrieval")
    small = min(max(max(e.width, e.height) for e in index.images), params.max_image_size) <= 640
    opts = SfmOptions(params.max_image_size, params.max_num_features, model, matching, params.sequential_overlap,
                      params.mapper, params.refine_principal_point, params.num_threads, params.seed,
                      peak_threshold=params.peak_threshold or (0.002 if small else 0.02 / 3),
                      retrieval_neighbors=params.retrieval_neighbors,
                      refine_outlier_factor=params.refine_outlier_factor, refine_rounds=params.refine_rounds)
    return opts, Plan(params.cascade, params.target_registered_fraction, small, learned)


def run(ctx: StageContext, params: Params) -> None:
    try:
        check_steps(params.cascade)
    except ValueError as err:
        raise StageInputError(f"sfm.cascade: {err}; use steps from {', '.join(STEPS)}") from None
    learned = _learned(ctx, params)
    cfg = ctx.scene.config
    images = ctx.input("images")
    mode = cfg.get("poses", "sfm")
    index = check_images(images, 1 if mode == "import" else 3)
    if mode not in ("sfm", "import"):
        raise StageInputError(f"scene.yaml: poses: {mode!r} unknown; use sfm or import")
    try:
        user = check_user_bounds(cfg["bounds"]) if cfg.get("bounds") is not None else None
    except ValueError as err:
        raise StageInputError(f"scene.yaml: {err}") from None
    known = all("K" in e.fields for e in index.images) or cfg.get("intrinsics") is not None
    model = cfg.get("camera_model") or params.camera_model  # scene.yaml camera_model: wins
    if model not in ("auto", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE"):
        raise StageInputError(f"scene.yaml: camera_model: {model!r} unknown; use SIMPLE_RADIAL, RADIAL, OPENCV, "
                              "SIMPLE_PINHOLE or PINHOLE")
    model = model if model != "auto" else ("PINHOLE" if known else "SIMPLE_RADIAL")
    crop = {True: "monosdf_dtu", False: "none", None: params.npz_crop}.get(cfg.get("dtu_crop"), cfg.get("dtu_crop"))
    if crop not in ("auto", "none", "monosdf_dtu"):
        raise StageInputError(f"scene.yaml: dtu_crop: {crop!r} unknown; use true, false, auto or monosdf_dtu")
    opts, plan = _options(params, index, model, learned)
    work = ctx.checkpoint_dir / "colmap"
    if mode == "import":
        if not cfg.get("cameras"):
            raise StageInputError("scene.yaml: poses: import needs cameras: <transforms.json | cameras.npz | COLMAP dir>")
        path = ctx.scene.path(cfg["cameras"], "cameras")
        if not path.exists():
            raise StageInputError(f"scene.yaml: cameras: {cfg['cameras']} does not exist in {ctx.scene.dir}")
        posed = import_poses(images, index, path, work, opts, crop, params.import_points, ctx.log)
    else:
        posed = sfm_poses(images, index, work, opts, params.min_registered_fraction, _intrinsics(cfg), plan, ctx.log)
    out = Outputs(ctx.output("images"), ctx.output("cameras"), ctx.output("points"), ctx.output("figures"))
    write_outputs(images, index, posed, out,
                  BoundsOptions(params.bounds_from, params.bounds_margin, params.bounds_percentile, user, params.bounds_frame), ctx.log)
    ctx.write_timings(posed.timings)
