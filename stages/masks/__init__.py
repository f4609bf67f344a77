"""Foreground masks (distractors, background, sky) and inpainted images for the colour loss.

Per view, composable steps (the wavelet-SDF paper, Sec. 3.2, Fig. 2-3): detect distractors (HOG people detector +
NMS, or a YOLO-style ONNX model for person / animal / vehicle) -> segment each box (GrabCut, or a
box-prompted SAM ONNX pair) -> optional multi-view check (plane-sweep photo-consistency: pixels no
other view confirms are transient) -> background (``dark``: the SparseNeuS DTU recipe; ``sky``:
bright low-texture region touching the top border, or an ONNX segmenter; ``backdrop``: sky plus
smooth border regions; ``auto``: dark if >= 10 % of views hold a black backdrop, else backdrop for
a one-camera capture, else sky for a photo collection)
-> combine, dilate the distractors and feather the border -> inpaint the distractor pixels
(cv2 Telea / NS, xphoto FSR, or a LaMa-style ONNX model). User masks (``<scene>/masks/`` or
scene.yaml ``masks:``) override everything. mask_set PNGs: 255 = object; the index also lists
per-view distractor masks (255 = distractor) and the detections.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from runner.context import StageContext, StageInputError

from . import core
from .core import process_view, read_inputs, read_user_masks, soft_foreground  # noqa: F401  (re-exports)

MODEL_FIELDS = ("detector_model", "sam_encoder", "sam_decoder", "sky_model", "inpaint_model")


@dataclass(frozen=True)
class Params:
    background: Literal["none", "dark", "sky", "backdrop", "auto"] = "auto"
    """none | dark (SparseNeuS DTU) | sky | backdrop (+ smooth border regions) | auto (dark / backdrop / sky)."""
    dark_threshold: int = 10
    """DTU recipe: grey intensity below this is background (0..255)."""
    dark_kernel: int = 0
    """DTU recipe: dilation / erosion kernel, pixels (0 = the recipe's 5 px per 1200 px of the shorter image side, odd, at least 1: 1 px at 256 px keeps 1-2 px legs and spindles)."""
    dark_min_area: float = 0.10
    """DTU recipe: keep background components larger than this share of the image."""
    dark_hole_area: float = 5e-5
    """Dark holes (background components off the image border) at least this share of the image stay background: the gaps of chairs, handles, lattices (0 = the recipe: every small component is foreground; 5e-5 is 3 px at 256 x 256, 96 px at DTU's 1600 x 1200)."""
    outline_min_share: float = 0.10
    """A computed background under this share of all pixels does not outline the object (the object and its support fill the frame, as in DTU's 384 px crops, where the dark recipe finds 2.4 % in the corners): the mask_set says ``outlines_object: false``, so the sdf models the background and trains on every pixel (0 = a found background always outlines)."""
    dark_rim: float = 0.5
    """A silhouette pixel stays object when its grey is at least this share of the brightest object grey within 2 px: on a black backdrop, pixels the object covers at least half (0 = every pixel above dark_threshold)."""
    sky_bright: float = 0.55
    """Sky: minimum mean brightness in [0, 1] (blue pixels pass regardless)."""
    sky_texture: float = 0.035
    """Sky: maximum local 7x7 grey standard deviation in [0, 1] at ~320 px."""
    sky_model: str | None = None
    """Optional ONNX semantic segmentation model for sky (path: absolute, or relative to the scene folder, then the repository)."""
    sky_class: int = 2
    """Sky label of the ONNX segmentation model (2 = sky in ADE20K)."""
    sky_norm: Literal["imagenet", "unit"] = "imagenet"
    """Input normalisation of the ONNX sky model: ImageNet mean/std, or plain [0, 1]."""
    detect: Literal["auto", "on", "off"] = "auto"
    """Distractor detection: auto = on unless the background is dark (turntable; HOG fires on DTU windows)."""
    detector_model: str | None = None
    """Optional YOLO-style ONNX detector (path); OpenCV HOG people detector when empty."""
    detect_classes: tuple[str, ...] = ("person", "animal", "vehicle")
    """Distractor groups an ONNX detector reports (COCO ids); HOG finds people only."""
    detector_class_ids: tuple[int, ...] = ()
    """Explicit class ids for a non-COCO ONNX detector (overrides detect_classes)."""
    detector_layout: Literal["auto", "v8", "v5"] = "auto"
    """ONNX detector output: v8 [1, 4+nc, N], v5 [1, N, 5+nc], or auto (the longer axis is N)."""
    detector_score: float = 0.35
    """ONNX detector: minimum class score."""
    hog_threshold: float = 0.5
    """HOG: minimum SVM score of a kept window."""
    hog_min_support: int = 2
    """HOG: minimum number of overlapping raw windows behind a kept box."""
    person_min_height: int = 64
    """HOG: smallest person height to find, pixels (the image is upscaled to match the 128 px window)."""
    max_background_around_box: float = 0.3
    """Drop detections whose surrounding ring (box grown 25 %) is more than this share background (turrets)."""
    grabcut_iters: int = 4
    """GrabCut iterations per detection box."""
    sam_encoder: str | None = None
    """Optional SAM image encoder ONNX (path); GrabCut when empty."""
    sam_decoder: str | None = None
    """Optional SAM prompt decoder ONNX (path), box prompts."""
    multiview: Literal["auto", "on", "off"] = "auto"
    """Plane-sweep check (pixels no view confirms are transient); auto = on for one camera, not dark turntables."""
    mv_threshold: float = 0.04
    """Multi-view: minimum 5x5 colour disagreement (0..1, sampling-insensitive) that marks a transient."""
    mv_planes: int = 32
    """Multi-view: depth planes swept in inverse depth over the unit sphere."""
    mv_sources: int = 4
    """Multi-view: nearest views compared with each view (the best 2 count)."""
    mv_confirm: float = 0.3
    """Multi-view: keep a detection only when this share of its silhouette is transient (when the check runs)."""
    mv_side: int = 192
    """Multi-view: working resolution, longest side in pixels."""
    dilate_px: int = 6
    """Dilation of distractor masks, pixels (covers their halo and shadow edges)."""
    feather_px: int = 2
    """Soft border: the foreground ramps from 128 (still foreground) to 255 over this many pixels next to removed pixels."""
    inpaint: Literal["telea", "ns", "fsr", "none"] = "telea"
    """Inpainting of distractor pixels: cv2 Telea, Navier-Stokes, xphoto FSR, or none."""
    inpaint_model: str | None = None
    """Optional LaMa-style ONNX inpainting model (path); overrides inpaint."""
    inpaint_radius: int = 5
    """Radius of cv2.inpaint, pixels."""
    figure_views: int = 6
    """Views shown in the overlay figures (those with most detections first)."""
    threads: int = 2
    """CPU threads for ONNX sessions."""


def mask_scene(images_dir: Path, cameras_dir: Path, masks_out: Path, images_out: Path, figures_out: Path,
               params: Params, models: dict[str, Path | None] | None = None, user_masks: Path | None = None,
               log: logging.Logger | None = None, progress=lambda it, desc="": it) -> dict:
    """Run the masks stage on plain folders; returns a summary (counts per view, chosen background)."""
    log = log or logging.getLogger("stage.masks")
    image_set, images, cam = read_inputs(images_dir, cameras_dir)
    entries = image_set.images
    if user_masks is not None:
        user = read_user_masks(user_masks, entries)
        log.info("user masks from %s override the masks stage for %d views", user_masks, len(user))
        import numpy as np
        results = [core.ViewResult(e.id, user[e.id], np.zeros(im.shape[:2], bool), user[e.id] < 128, im)
                   for e, im in zip(entries, images)]
        core.write_outputs(results, entries, images, masks_out, images_out, figures_out, "user", params.figure_views,
                           {"source": "user", "background": "user"})
        return {"source": "user", "background": "user", "counts": [0] * len(results)}
    posed = [e.id for e in entries if e.id in cam["cameras"]]
    single = len(posed) >= 3 and core.one_camera([cam["cameras"][i] for i in posed])
    mode = bgm_mode = params.background
    if mode == "auto":
        bgm_mode = core.bgm.choose_background("auto", images, params.dark_threshold)
        bgm_mode = "backdrop" if (bgm_mode == "sky" and single) else bgm_mode
    detect = params.detect == "on" or (params.detect == "auto" and bgm_mode != "dark")
    detector, segmenter, sky_model, inpainter = core.build_steps(params, models or {}, detect)
    multiview = params.multiview == "on" or (params.multiview == "auto" and bgm_mode != "dark" and single)
    log.info("background: %s%s; detection %s; multi-view check %s", bgm_mode, " (auto)" if mode == "auto" else "",
             "on" if detect else "off", "on" if multiview else "off")
    transients, fars = [None] * len(images), [None] * len(images)
    if multiview:
        have = [i for i, e in enumerate(entries) if e.id in cam["cameras"]]
        if len(have) < 2:
            raise StageInputError(f"{cameras_dir}/index.json: masks.multiview needs >= 2 posed views, got {len(have)}")
        tm, far = core.transient_masks([images[i] for i in have], [cam["cameras"][entries[i].id] for i in have],
                                  cam["world_from_unit"], params.mv_planes, params.mv_sources, 2,
                                  params.mv_threshold, params.mv_side)
        for i, m, f in zip(have, tm, far):
            transients[i], fars[i] = m, f
    bg_fn = core.background_fn(bgm_mode, params, sky_model)
    results = []
    for i in progress(range(len(images)), "views"):
        r = process_view(images[i], detector, segmenter, bg_fn, inpainter, transients[i], params.dilate_px,
                         params.feather_px, entries[i].id, params.max_background_around_box,
                         fars[i], params.mv_confirm)
        results.append(r)
    counts = [len(r.detections) for r in results]
    log.info("distractors per view: %s", counts)
    share, outlines = outline_verdict(results, bgm_mode, params.outline_min_share)
    if bgm_mode == "dark" and not outlines:
        log.info("background: the dark backdrop covers %.1f %% of the pixels (< outline_min_share %.0f %%): "
                 "the masks do not outline the object, the sdf will model the background", 100 * share,
                 100 * params.outline_min_share)
    core.write_outputs(results, entries, images, masks_out, images_out, figures_out, bgm_mode, params.figure_views,
                       {"source": "computed", "background": bgm_mode, "multiview": multiview, "detect": detect,
                        "background_share": round(share, 5), "outlines_object": outlines})
    return {"source": "computed", "background": bgm_mode, "counts": counts, "multiview": multiview, "detect": detect,
            "distractor_fraction": [float(r.distractor.mean()) for r in results], "background_share": share,
            "outlines_object": outlines}


def outline_verdict(results: list, mode: str, min_share: float) -> tuple[float, bool]:
    """(share of all pixels the background masks hold, whether the foreground masks outline the object):
    only a dark backdrop outlines (sky and backdrops leave a scene around the object), and only when
    it holds at least ``min_share`` of the pixels."""
    px = sum(r.background.size for r in results)
    share = float(sum(int(r.background.sum()) for r in results) / max(px, 1))
    return share, mode == "dark" and share >= min_share


def resolve_models(ctx: StageContext, params: Params) -> dict[str, Path | None]:
    """Model params -> existing paths (``ctx.param_path``: absolute, or in the scene folder, then the repository)."""
    return {f: ctx.param_path(v, f"masks.{f}") if (v := getattr(params, f)) else None for f in MODEL_FIELDS}


def user_mask_dir(ctx: StageContext) -> Path | None:
    """scene.yaml ``masks:`` or ``<scene>/masks/`` when present."""
    rel = ctx.scene.config.get("masks")
    if rel:
        p = ctx.scene.path(rel, "masks")
        if not p.is_dir():
            raise StageInputError(f"scene.yaml: masks {rel!r} is not a folder in the scene; create it or drop the key")
        return p
    p = Path(ctx.scene.dir) / "masks"
    return p if p.is_dir() and any(p.iterdir()) else None


def run(ctx: StageContext, params: Params) -> None:
    mask_scene(ctx.input("images"), ctx.input("cameras"), ctx.output("masks"), ctx.output("images"),
               ctx.output("figures"), params, models=resolve_models(ctx, params), user_masks=user_mask_dir(ctx),
               log=ctx.log, progress=ctx.progress)
