"""Inpainting of distractor pixels, so the colour loss never sees a person's colours.

``telea`` / ``ns``: ``cv2.inpaint`` (Telea's fast marching / Navier-Stokes) with a radius;
``fsr``: ``cv2.xphoto.inpaint`` frequency-selective reconstruction (FSR_FAST), which keeps
texture better but is slower — it runs on the bounding crop of the holes only;
ONNX LaMa-style model by path: inputs image [1, 3, H, W] in [0, 1] and mask [1, 1, H, W]
(1 = hole), output [1, 3, H, W] in [0, 1] or [0, 255]; a fixed-size model gets the image resized
to its size and back. Only hole pixels are ever replaced: the rest of the image stays bit-exact.
"""
from __future__ import annotations

import numpy as np

from runner.context import StageInputError

from stages.common.onnx_models import load_model

METHODS = ("telea", "ns", "fsr")


def _crop_box(hole: np.ndarray, pad: int) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(hole)
    h, w = hole.shape
    return max(0, ys.min() - pad), min(h, ys.max() + pad + 1), max(0, xs.min() - pad), min(w, xs.max() + pad + 1)


def inpaint_cv(rgb: np.ndarray, hole: np.ndarray, method: str = "telea", radius: int = 5) -> np.ndarray:
    """Fill ``hole`` ([H, W] bool) of a uint8 RGB image with an OpenCV method."""
    import cv2
    if method not in METHODS:
        raise StageInputError(f"masks.inpaint: unknown method {method!r}; use one of {', '.join(METHODS)} or an ONNX path")
    if not hole.any():
        return rgb.copy()
    y0, y1, x0, x1 = _crop_box(hole, 4 * radius + 8)
    src, m = np.ascontiguousarray(rgb[y0:y1, x0:x1]), hole[y0:y1, x0:x1]
    if method == "fsr" and hasattr(cv2, "xphoto") and hasattr(cv2.xphoto, "inpaint"):
        dst = np.zeros_like(src)
        valid = (~m).astype(np.uint8) * 255  # xphoto: non-zero = valid, zero = to inpaint
        cv2.xphoto.inpaint(src, valid, dst, cv2.xphoto.INPAINT_FSR_FAST)
    else:
        flag = cv2.INPAINT_NS if method == "ns" else cv2.INPAINT_TELEA
        dst = cv2.inpaint(src, m.astype(np.uint8) * 255, radius, flag)
    out = rgb.copy()
    out[y0:y1, x0:x1][m] = dst[m]
    return out


class OnnxInpainter:
    """LaMa-style ONNX inpainter (image + mask in, image out)."""

    def __init__(self, path: str, threads: int = 2):
        self.model = load_model(path, "inpainting", (4, 4), (4,), threads=threads)
        names = [a.name.lower() for a in self.model.inputs]
        self.mask_i = next((i for i, n in enumerate(names) if "mask" in n), 1)
        self.img_i = 1 - self.mask_i
        shp = self.model.inputs[self.mask_i].shape
        if isinstance(shp[1], int) and shp[1] != 1:
            raise StageInputError(f"inpainting model {self.model.path}: expected a mask input [1, 1, H, W], "
                                  f"got {self.model.inputs[self.mask_i].name}{list(shp)}")

    def __call__(self, rgb: np.ndarray, hole: np.ndarray) -> np.ndarray:
        import cv2
        if not hole.any():
            return rgb.copy()
        h, w = rgb.shape[:2]
        hw = self.model.input_hw(self.img_i) or (int(np.ceil(h / 8) * 8), int(np.ceil(w / 8) * 8))
        img = cv2.resize(rgb, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) if (h, w) != hw else rgb
        m = cv2.resize(hole.astype(np.uint8), (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST) if (h, w) != hw \
            else hole.astype(np.uint8)
        m = cv2.dilate(m, np.ones((3, 3), np.uint8)) if (h, w) != hw else m
        feeds = {self.model.inputs[self.img_i].name: np.ascontiguousarray(
                     img.astype(np.float32).transpose(2, 0, 1)[None] / 255.0),
                 self.model.inputs[self.mask_i].name: m.astype(np.float32)[None, None]}
        y = np.asarray(self.model.run(feeds)[0], np.float32)
        if y.ndim != 4 or y.shape[:2] != (1, 3):
            raise StageInputError(f"inpainting model {self.model.path}: expected output [1, 3, H, W], got {list(y.shape)}")
        y = y[0].transpose(1, 2, 0)
        y = y * 255.0 if y.max() <= 1.5 else y
        y = np.clip(y, 0, 255).astype(np.uint8)
        if y.shape[:2] != (h, w):
            y = cv2.resize(y, (w, h), interpolation=cv2.INTER_CUBIC)
        out = rgb.copy()
        out[hole] = y[hole]
        return out
