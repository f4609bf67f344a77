"""The masks stage's core: check inputs, run the steps per view, write mask_set + image_set + figures."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from runner.context import StageInputError
from stages.common.cameras import read_camera_set
from stages.common.io import Entry, ImageSet, read_mask, read_rgb, write_json, write_mask, write_rgb

from . import background as bgm
from .detect import Detection, OnnxDetector, detect_hog
from .figures import detection_tile, mask_tile, write_figures
from .inpaint import OnnxInpainter, inpaint_cv
from .multiview import transient_masks
from .segment import SamSegmenter, grabcut_box

MASK_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass
class ViewResult:
    id: str
    foreground: np.ndarray          # [H, W] uint8, 255 = object (soft border)
    distractor: np.ndarray          # [H, W] bool, dilated distractor pixels
    background: np.ndarray          # [H, W] bool
    inpainted: np.ndarray           # [H, W, 3] uint8
    detections: list[Detection] = field(default_factory=list)


def read_inputs(images_dir: Path, cameras_dir: Path) -> tuple[ImageSet, list[np.ndarray], dict]:
    """Image set + images, and {id: Camera}; one clear StageInputError on anything malformed."""
    for what, d in (("images", images_dir), ("cameras", cameras_dir)):
        if not (Path(d) / "index.json").is_file():
            raise StageInputError(f"{d}/index.json: masks input {what!r} has no index; rerun the upstream stage")
    image_set = ImageSet.read(images_dir)
    if not image_set.images:
        raise StageInputError(f"{images_dir}/index.json: not an image_set with images; rerun sfm")
    cams, world_from_unit, _ = read_camera_set(cameras_dir)
    by_id = {c.id: c for c in cams}
    images = []
    for e in image_set.images:
        p = image_set.path(e)
        if not p.is_file():
            raise StageInputError(f"{p}: image listed in the index is missing; rerun sfm")
        im = read_rgb(p)
        if im.shape[:2] != (e.height, e.width):
            raise StageInputError(f"{p}: is {im.shape[1]}x{im.shape[0]} but the index says {e.width}x{e.height}")
        c = by_id.get(e.id)
        if c is not None and (c.width, c.height) != (e.width, e.height):
            raise StageInputError(f"{cameras_dir}/index.json: camera {e.id} is {c.width}x{c.height} but its image "
                                  f"is {e.width}x{e.height}; images and cameras must come from the same sfm run")
        images.append(im)
    return image_set, images, {"cameras": by_id, "world_from_unit": world_from_unit}


def _key(name: str) -> str:
    k = name.lower()
    k = k[: -len(Path(k).suffix)] if Path(k).suffix in MASK_EXT else k
    k = re.sub(r"(_mask|_rgb|\.mask|_msk)$", "", k)
    return str(int(k)) if k.isdigit() else k


def read_user_masks(folder: Path, entries: Sequence[Entry]) -> dict[str, np.ndarray]:
    """{id: [H, W] uint8 255 = foreground} from a user folder, matched by id (``000012`` == ``12.png``)
    and resized (nearest) when only the resolution differs; every view needs one."""
    files = {_key(p.name): p for p in sorted(Path(folder).iterdir()) if p.suffix.lower() in MASK_EXT}
    out, missing = {}, []
    for e in entries:
        p = files.get(_key(e.id))
        if p is None:
            missing.append(e.id)
            continue
        m = read_mask(p)
        h, w = e.height, e.width
        if m.shape != (h, w):
            if abs(m.shape[1] / m.shape[0] - w / h) > 0.01 * w / h:
                raise StageInputError(f"{p}: mask is {m.shape[1]}x{m.shape[0]}, image {e.id} is {w}x{h} "
                                      "(different aspect ratio); give masks at the photos' resolution")
            import cv2
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
        out[e.id] = np.where(m > 127, 255, 0).astype(np.uint8)
    if missing:
        raise StageInputError(f"{folder}: no user mask for {len(missing)} view(s) ({', '.join(missing[:5])}); "
                              "name masks like the images (<id>.png) or remove the folder to compute masks")
    return out


def soft_foreground(removed: np.ndarray, feather_px: int) -> np.ndarray:
    """uint8 foreground: 0 on removed pixels; every other pixel >= 128 (foreground by the mask_set rule
    ``>= 128``), ramping from 128 next to a removed pixel to 255 ``feather_px`` px further in. The ramp
    never takes a pixel out of the foreground: a ramp from 0 dropped every silhouette's outer pixel
    and whole parts 1-2 px thin (a chair's stretchers)."""
    import cv2
    fg = (~removed).astype(np.uint8)
    if feather_px <= 0 or fg.all():
        return fg * 255
    d = cv2.distanceTransform(fg, cv2.DIST_L2, 3)                            # >= 1 on kept pixels
    ramp = 128.0 + 127.0 * np.clip((d - 1.0) / feather_px, 0.0, 1.0)
    return np.where(fg > 0, ramp, 0.0).astype(np.uint8)


def ring_share(mask: np.ndarray, box: tuple[float, float, float, float], grow: float = 0.25) -> float:
    """Share of ``mask`` pixels in the ring between ``box`` and the box grown by ``grow`` per side."""
    h, w = mask.shape
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    gx, gy = int(grow * (x1 - x0)), int(grow * (y1 - y0))
    X0, Y0, X1, Y1 = max(0, x0 - gx), max(0, y0 - gy), min(w, x1 + gx), min(h, y1 + gy)
    x0, y0, x1, y1 = max(X0, x0), max(Y0, y0), min(X1, x1), min(Y1, y1)
    outer, inner = mask[Y0:Y1, X0:X1], mask[y0:y1, x0:x1]
    n = outer.size - inner.size
    return float(outer.sum() - inner.sum()) / n if n > 0 else 0.0


def process_view(rgb: np.ndarray, detector, segmenter, background_fn, inpainter, transient: np.ndarray | None,
                 dilate_px: int, feather_px: int, view_id: str = "", max_bg_around: float = 1.0,
                 far: np.ndarray | None = None, confirm: float = 0.3) -> ViewResult:
    """background -> detect (drop boxes ringed by background: turrets against the sky) -> segment
    -> combine -> dilate + feather -> inpaint, for one view."""
    import cv2
    h, w = rgb.shape[:2]
    bg = background_fn(rgb) if background_fn is not None else np.zeros((h, w), bool)
    if far is not None:  # multi-view: a backdrop beyond the unit sphere
        bg = bg | far
    dets = detector(rgb) if detector is not None else []
    dets = [d for d in dets if ring_share(bg, d.box) <= max_bg_around]
    dist = np.zeros((h, w), bool)
    if dets and segmenter is not None:
        kept = []
        for d, m in zip(dets, segmenter(rgb, dets)):
            m = m & ~bg
            # with the multi-view check, a detection must be confirmed: a silhouette that the other
            # views see in the same place is static (HOG fires on vases, statues, window grids)
            if transient is None or (m & transient).sum() >= confirm * max(1, m.sum()):
                dist |= m
                kept.append(d)
        dets = kept
    if transient is not None:
        dist |= transient & ~bg
    if dilate_px > 0 and dist.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        dist = cv2.dilate(dist.astype(np.uint8), k) > 0
    fg = soft_foreground(dist | bg, feather_px)
    painted = inpainter(rgb, dist) if (inpainter is not None and dist.any()) else rgb.copy()
    return ViewResult(view_id, fg, dist, bg, painted, dets)


def write_outputs(results: list[ViewResult], entries: Sequence[Entry], images: list[np.ndarray], masks_dir: Path,
                  images_dir: Path, figures_dir: Path, background_mode: str, figure_views: int, extra: dict) -> None:
    masks_dir, images_dir = Path(masks_dir), Path(images_dir)
    masks_dir.mkdir(parents=True, exist_ok=True)
    images_dir.mkdir(parents=True, exist_ok=True)
    m_entries, d_entries, i_entries = [], [], []
    for r, e in zip(results, entries):
        write_mask(masks_dir / f"{r.id}.png", r.foreground)
        write_mask(masks_dir / f"{r.id}.distractors.png", r.distractor)
        write_rgb(images_dir / f"{r.id}.png", r.inpainted)
        size = {"width": int(e.width), "height": int(e.height)}
        m_entries.append({"id": r.id, "file": f"{r.id}.png", **size,
                          "foreground_fraction": round(float((r.foreground >= 128).mean()), 5),
                          "distractor_count": len(r.detections),
                          "detections": [{"box": [round(v, 1) for v in d.box], "score": round(d.score, 3),
                                          "label": d.label} for d in r.detections]})
        d_entries.append({"id": r.id, "file": f"{r.id}.distractors.png", **size,
                          "fraction": round(float(r.distractor.mean()), 5)})
        i_entries.append({**e.fields, "file": f"{r.id}.png"})
    write_json(masks_dir / "index.json", {"schema": "mask_set", "foreground_value": 255, "masks": m_entries,
                                          "distractors": d_entries, **extra})
    write_json(images_dir / "index.json", {"schema": "image_set", "color": "srgb8", "images": i_entries})
    order = sorted(range(len(results)), key=lambda i: (-len(results[i].detections), -results[i].distractor.mean(),
                                                       -results[i].background.mean(), i))
    pick = sorted(order[:max(0, figure_views)])
    det_t = [detection_tile(images[i], results[i].detections, results[i].distractor, results[i].id) for i in pick]
    mask_t = [mask_tile(images[i], results[i].foreground, results[i].background, results[i].distractor,
                        results[i].id) for i in pick]
    pairs = [(images[i], results[i].inpainted, results[i].id) for i in pick if results[i].distractor.any()]
    write_figures(figures_dir, det_t, mask_t, pairs, background_mode)


def one_camera(cams: list) -> bool:
    """True when all views share one image size and K (within 1 %): a single-camera capture, where
    colours agree across views; internet photo collections mix cameras and exposures."""
    if not cams:
        return False
    K0 = cams[0].K
    return all((c.width, c.height) == (cams[0].width, cams[0].height)
               and np.allclose(c.K, K0, rtol=0.01, atol=0.01 * max(c.width, c.height)) for c in cams)


def build_steps(p, models: dict[str, Path | None], detect: bool = True) -> tuple:
    """(detector, segmenter, ONNX sky model or None, inpainter) from Params + resolved model paths."""
    if not detect:
        detector = None
    elif models.get("detector_model"):
        detector = OnnxDetector(str(models["detector_model"]), tuple(p.detect_classes), tuple(p.detector_class_ids),
                                p.detector_score, threads=p.threads,
                                layout=p.detector_layout)
    else:
        detector = lambda im: detect_hog(im, p.person_min_height, p.hog_threshold, p.hog_min_support)  # noqa: E731
    if bool(models.get("sam_encoder")) != bool(models.get("sam_decoder")):
        raise StageInputError("masks.sam_encoder / masks.sam_decoder: give both ONNX files of the SAM pair, or neither")
    if models.get("sam_encoder"):
        segmenter = SamSegmenter(str(models["sam_encoder"]), str(models["sam_decoder"]), threads=p.threads)
    else:
        segmenter = lambda im, dets: [grabcut_box(im, d.box, iters=p.grabcut_iters) for d in dets]  # noqa: E731
    if models.get("inpaint_model"):
        inpainter = OnnxInpainter(str(models["inpaint_model"]), threads=p.threads)
    elif p.inpaint == "none":
        inpainter = None
    else:
        inpainter = lambda im, hole: inpaint_cv(im, hole, p.inpaint, p.inpaint_radius)  # noqa: E731
    sky = bgm.OnnxSky(str(models["sky_model"]), p.sky_class, p.sky_norm, threads=p.threads) \
        if models.get("sky_model") else None
    return detector, segmenter, sky, inpainter


def background_fn(mode: str, p, sky_model):
    if mode == "dark":
        return lambda im: bgm.dark_background(im, p.dark_threshold, p.dark_kernel, p.dark_min_area, p.dark_hole_area,
                                                p.dark_rim)
    if mode in ("sky", "backdrop"):
        return sky_model if sky_model is not None else (
            lambda im: bgm.sky_background(im, p.sky_bright, p.sky_texture, backdrop=mode == "backdrop"))
    return None
