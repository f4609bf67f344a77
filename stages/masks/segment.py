"""Segmentation of each detection box into a distractor silhouette.

Default: GrabCut seeded by the box (outside = background, inside = probable foreground) on a crop
around it (box + margin, downscaled to at most ``work_side`` px), keeping the largest component;
when GrabCut collapses (< 8 % or > 97 % of the box) the box's inscribed ellipse is used instead.
Optional: a SAM encoder + decoder pair in the layout of segment-anything's ONNX export:
encoder ``[1, 3, 1024, 1024]`` (longest side resized to 1024, padded bottom-right, ImageNet
mean/std on 0..255) -> embeddings ``[1, 256, 64, 64]``; decoder inputs (image_embeddings,
point_coords [1, N, 2], point_labels [1, N], mask_input [1, 1, 256, 256], has_mask_input [1],
orig_im_size [2]) with the box as corner points labelled 2 and 3; its first output is mask logits,
either at orig_im_size or as a 256x256 low-res mask of the padded 1024 frame.
"""
from __future__ import annotations

import numpy as np

from runner.context import StageInputError

from .detect import Detection
from stages.common.onnx_models import load_model

SAM_MEAN = (123.675, 116.28, 103.53)
SAM_STD = (58.395, 57.12, 57.375)


def _ellipse(shape: tuple[int, int], box: tuple[int, int, int, int]) -> np.ndarray:
    import cv2
    m = np.zeros(shape, np.uint8)
    x0, y0, x1, y1 = box
    cv2.ellipse(m, (int((x0 + x1) // 2), int((y0 + y1) // 2)),
                (max(1, int(0.4 * (x1 - x0))), max(1, int(0.45 * (y1 - y0)))), 0, 0, 360, 1, -1)
    return m.astype(bool)


def grabcut_box(rgb: np.ndarray, box: tuple[float, float, float, float], margin: float = 0.4,
                iters: int = 4, work_side: int = 160) -> np.ndarray:
    """Boolean [H, W] silhouette of the object inside ``box`` by GrabCut on a crop around it."""
    import cv2
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    cx0, cy0 = int(max(0, x0 - margin * bw)), int(max(0, y0 - margin * bh))
    cx1, cy1 = int(min(w, np.ceil(x1 + margin * bw))), int(min(h, np.ceil(y1 + margin * bh)))
    out = np.zeros((h, w), bool)
    if cx1 - cx0 < 4 or cy1 - cy0 < 4:
        return out
    crop = rgb[cy0:cy1, cx0:cx1]
    s = min(1.0, work_side / max(crop.shape[:2]))
    small = cv2.resize(crop, (max(4, round(crop.shape[1] * s)), max(4, round(crop.shape[0] * s))),
                       interpolation=cv2.INTER_AREA) if s < 1 else crop
    sy, sx = small.shape[0] / crop.shape[0], small.shape[1] / crop.shape[1]
    rx0, ry0 = int((max(x0, 0) - cx0) * sx), int((max(y0, 0) - cy0) * sy)
    rx1, ry1 = int(np.ceil((min(x1, w) - cx0) * sx)), int(np.ceil((min(y1, h) - cy0) * sy))
    inner = np.zeros(small.shape[:2], bool)
    inner[ry0:ry1, rx0:rx1] = True
    gc = np.where(inner, cv2.GC_PR_FGD, cv2.GC_BGD).astype(np.uint8)
    core = _ellipse(small.shape[:2], (rx0 + 0.3 * (rx1 - rx0), ry0 + 0.15 * (ry1 - ry0),
                                      rx1 - 0.3 * (rx1 - rx0), ry1 - 0.2 * (ry1 - ry0)))
    gc[core & inner] = cv2.GC_FGD  # the box's central core: a person's torso in a detector's window
    try:
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.grabCut(np.ascontiguousarray(small[..., ::-1]), gc, None, bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)
        fg = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)) & inner
    except cv2.error:
        fg = np.zeros_like(inner)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    if n > 1:
        fg = lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    frac = fg.sum() / max(inner.sum(), 1)
    if not 0.08 <= frac <= 0.97:
        fg = _ellipse(small.shape[:2], (rx0, ry0, rx1, ry1))
    big = cv2.resize(fg.astype(np.float32), (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_LINEAR) > 0.5
    out[cy0:cy1, cx0:cx1] = big
    return out


class SamSegmenter:
    """Box-prompted SAM from an encoder + decoder ONNX pair."""

    def __init__(self, encoder: str, decoder: str, threads: int = 2):
        self.enc = load_model(encoder, "SAM encoder", (4,), (4,), threads=threads)
        self.dec = load_model(decoder, "SAM decoder", (4, 3, 2, 4, 1, 1), (4,), threads=threads)
        self.side = (self.enc.input_hw() or (1024, 1024))[0]

    def __call__(self, rgb: np.ndarray, dets: list[Detection]) -> list[np.ndarray]:
        import cv2
        h, w = rgb.shape[:2]
        r = self.side / max(h, w)
        nh, nw = round(h * r), round(w * r)
        x = np.zeros((self.side, self.side, 3), np.float32)
        x[:nh, :nw] = (cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
                       - SAM_MEAN) / SAM_STD
        emb = self.enc.run({self.enc.inputs[0].name: np.ascontiguousarray(x.transpose(2, 0, 1)[None])})[0]
        if emb.ndim != 4 or emb.shape[0] != 1:
            raise StageInputError(f"SAM encoder model {self.enc.path}: expected embeddings [1, C, h, w], got {list(emb.shape)}")
        low = self.dec.inputs[3].shape
        lh = low[2] if isinstance(low[2], int) and low[2] > 0 else 256
        masks = []
        for d in dets:
            x0, y0, x1, y1 = d.box
            feeds = dict(zip([a.name for a in self.dec.inputs], [
                emb.astype(np.float32),
                np.array([[[x0 * r, y0 * r], [x1 * r, y1 * r]]], np.float32),
                np.array([[2.0, 3.0]], np.float32),
                np.zeros((1, 1, lh, lh), np.float32),
                np.zeros(1, np.float32),
                np.array([h, w], np.float32)]))
            m = np.asarray(self.dec.run(feeds)[0], np.float32)
            if m.ndim != 4:
                raise StageInputError(f"SAM decoder model {self.dec.path}: expected masks [1, K, H, W], got {list(m.shape)}")
            m = m[0, 0]
            if m.shape != (h, w):  # low-res logits of the padded square frame
                up = cv2.resize(m, (self.side, self.side), interpolation=cv2.INTER_LINEAR)[:nh, :nw]
                m = cv2.resize(up, (w, h), interpolation=cv2.INTER_LINEAR)
            masks.append(m > 0.0)
        return masks
