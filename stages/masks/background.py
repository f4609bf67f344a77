"""Background masks: the SparseNeuS/DTU dark-background recipe, a sky estimate, or an ONNX segmenter.

All functions return a boolean [H, W] *background* mask (True = not the object).
- ``dark_background``: SparseNeuS supplementary, "Data preparation": pixels with intensity < tau
  (10) are background; the mask is closed (dilation then erosion, 5 px at DTU's 1600 x 1200, scaled
  with the image) to drop isolated outliers; only connected components larger than 10 % of the image
  are kept, and (our additions) holes in the silhouette of at least ``hole_area`` of the image (a
  chair's back, a lattice's openings), and anti-aliased rim pixels less than half covered are dropped.
- ``sky_background``: sky = bright (or blue), low-texture pixels whose component touches the top
  border, found at ~320 px, holes smaller than 0.5 % of the image filled, then brought back to full
  resolution with a guided filter on the grey image so the skyline follows the real edge.
- ``OnnxSky``: a semantic segmentation model [1, 3, H, W] -> [1, C, h, w]; sky = argmax == class
  (C > 1) or probability / logit > 0.5 / 0 (C == 1).
- ``backdrop``: sky plus any smooth region >= 5 % of the image touching a border (plain ground or
  studio backdrop around a textured object, as in the synthetic sky scene).
- ``choose_background``: ``auto`` picks ``dark`` when >= 10 % of the views hold a black backdrop, else sky.
"""
from __future__ import annotations

import numpy as np

from stages.common.onnx_models import load_model, to_nchw

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def _gray(rgb: np.ndarray) -> np.ndarray:
    import cv2
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def dark_background(rgb: np.ndarray, tau: int = 10, kernel: int = 0, min_area: float = 0.10,
                    hole_area: float = 0.0, rim_share: float = 0.0) -> np.ndarray:
    """SparseNeuS DTU recipe -> background [H, W] bool. ``kernel`` 0: 5 px per 1200 px of the shorter
    side (the recipe's kernel at DTU's resolution), odd, at least 1. ``hole_area`` > 0: components that
    do not touch the image border (holes in the silhouette) and cover at least that share of the image
    stay background too. ``rim_share`` > 0: a silhouette pixel (object, next to background) whose grey
    is below that share of the brightest object grey within 2 px is background: on a black backdrop an
    anti-aliased rim pixel's grey is its object coverage times the object's, so 0.5 keeps the pixels
    the object covers at least half (a thin part's own pixels are their brightest: they stay)."""
    import cv2
    if kernel <= 0:
        kernel = max(1, int(round(5 * min(rgb.shape[:2]) / 1200))) | 1
    bg = (_gray(rgb) < tau).astype(np.uint8)
    if kernel > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel))
        bg = cv2.erode(cv2.dilate(bg, k), k)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(bg, connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = area[1:] > min_area * bg.size
    if hole_area > 0:
        x0, y0 = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
        x1, y1 = x0 + stats[:, cv2.CC_STAT_WIDTH], y0 + stats[:, cv2.CC_STAT_HEIGHT]
        inner = (x0 > 0) & (y0 > 0) & (x1 < bg.shape[1]) & (y1 < bg.shape[0])
        keep[1:] |= (inner & (area >= hole_area * bg.size))[1:]
    out = keep[lab]
    # isolated bright specks (what the closing removed at DTU's resolution): foreground components of
    # a few pixels; a 1-px leg joined to the object is one component with it and stays
    n, lab, stats, _ = cv2.connectedComponentsWithStats((~out).astype(np.uint8), connectivity=8)
    speck = stats[:, cv2.CC_STAT_AREA] < max(4, int(1e-4 * out.size))
    speck[0] = False
    out = out | speck[lab]
    if rim_share > 0:
        grey, obj = _gray(rgb), (~out).astype(np.uint8)
        brightest = cv2.dilate(grey * obj, np.ones((5, 5), np.uint8))
        rim = (obj > 0) & (cv2.erode(obj, np.ones((3, 3), np.uint8)) == 0)
        out = out | (rim & (grey < rim_share * brightest))
    return out


def dark_fraction(rgb: np.ndarray, tau: int = 10) -> float:
    return float((_gray(rgb) < tau).mean())


def _fill_small_holes(m: np.ndarray, max_area: int) -> np.ndarray:
    import cv2
    n, lab, stats, _ = cv2.connectedComponentsWithStats((~m).astype(np.uint8), connectivity=4)
    h, w = m.shape
    out = m.copy()
    for i in range(1, n):
        x, y, bw, bh, a = stats[i]
        touches = x == 0 or y == 0 or x + bw == w or y + bh == h
        if a <= max_area and not touches:
            out[lab == i] = True
    return out


def sky_background(rgb: np.ndarray, bright: float = 0.55, texture: float = 0.035, work_side: int = 320,
                   min_area: float = 0.01, refine_radius: int = 8, backdrop: bool = False) -> np.ndarray:
    """Bright (or blue), low-texture region connected to the top border -> background [H, W] bool.
    ``backdrop``: also any low-texture region of >= 5 % of the image touching any border (a plain
    ground / studio backdrop around a textured object)."""
    import cv2
    h, w = rgb.shape[:2]
    s = min(1.0, work_side / max(h, w))
    small = cv2.resize(rgb, (max(8, round(w * s)), max(8, round(h * s))), interpolation=cv2.INTER_AREA)
    f = small.astype(np.float32) / 255.0
    g = f.mean(2)
    mu = cv2.blur(g, (7, 7))
    std = np.sqrt(np.clip(cv2.blur(g * g, (7, 7)) - mu * mu, 0, None))
    blue = (f[..., 2] > f[..., 0] + 0.06) & (f[..., 2] > 0.35)
    cand = ((g > bright) | blue) & (std < texture)
    cand = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cand, connectivity=4)
    top = set(np.unique(lab[0])) - {0}
    keep = np.zeros(n, bool)
    for i in top:
        keep[i] = stats[i, cv2.CC_STAT_AREA] >= min_area * cand.size
    sky = keep[lab]
    if backdrop:
        smooth = cv2.morphologyEx((std < texture).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        n2, lab2, st2, _ = cv2.connectedComponentsWithStats(smooth, connectivity=4)
        edge = set(np.unique(np.concatenate([lab2[0], lab2[-1], lab2[:, 0], lab2[:, -1]]))) - {0}
        big = np.zeros(n2, bool)
        for i in edge:
            big[i] = st2[i, cv2.CC_STAT_AREA] >= 0.05 * smooth.size
        sky |= big[lab2]
    if not sky.any():
        return np.zeros((h, w), bool)
    sky = cv2.morphologyEx(sky.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)
    sky = _fill_small_holes(sky, int(0.005 * sky.size))
    up = cv2.resize(sky.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    if refine_radius > 0 and hasattr(cv2, "ximgproc"):
        guide = _gray(rgb).astype(np.float32) / 255.0
        up = cv2.ximgproc.guidedFilter(guide, up, max(1, round(refine_radius / max(s, 1e-3) * 0.25)), 1e-3)
    return up > 0.5


class OnnxSky:
    """Sky from an ONNX segmentation model; ``sky_class`` is the sky label of a C-class model."""

    def __init__(self, path: str, sky_class: int = 2, norm: str = "imagenet", size: int = 512, threads: int = 2):
        self.model = load_model(path, "sky segmentation", (4,), (4,), threads=threads)
        self.sky_class, self.norm, self.size = sky_class, norm, size

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        import cv2
        from runner.context import StageInputError
        h, w = rgb.shape[:2]
        hw = self.model.input_hw()
        if hw is None:
            s = self.size / max(h, w)
            hw = (max(32, int(round(h * s / 32)) * 32), max(32, int(round(w * s / 32)) * 32))
        mean, std = (IMAGENET_MEAN, IMAGENET_STD) if self.norm == "imagenet" else ((0, 0, 0), (1, 1, 1))
        y = np.asarray(self.model.run({self.model.inputs[0].name: to_nchw(rgb, hw, mean, std)})[0], np.float32)
        if y.ndim != 4 or y.shape[0] != 1 or (y.shape[1] > 1 and self.sky_class >= y.shape[1]):
            raise StageInputError(f"sky segmentation model {self.model.path}: expected output [1, C, h, w] with "
                                  f"C > sky_class={self.sky_class} (or C = 1), got {list(y.shape)}")
        if y.shape[1] == 1:
            p = y[0, 0]
            score = p - (0.5 if 0.0 <= p.min() and p.max() <= 1.0 else 0.0)
        else:
            others = np.delete(y[0], self.sky_class, axis=0).max(0)
            score = y[0, self.sky_class] - others
        return cv2.resize(score, (w, h), interpolation=cv2.INTER_LINEAR) > 0.0


def choose_background(mode: str, images: list[np.ndarray], tau: int = 10, view_share: float = 0.10) -> str:
    """Resolve ``auto`` for a whole scene: ``dark`` when the DTU recipe finds a black backdrop (a
    component > 10 % of the image) in at least ``view_share`` of the views, else ``sky``."""
    if mode != "auto":
        return mode
    hits = [bool(dark_background(im, tau).any()) for im in images]
    return "dark" if hits and np.mean(hits) >= view_share else "sky"
