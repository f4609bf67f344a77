"""Monocular depth from a user's ONNX model (onnxruntime; CUDA provider when present, else CPU).

Families and their conventions (input RGB in [0, 1], normalised (x - mean) / std, NCHW float32):
- ``depth_anything_v2``: relative inverse depth; shorter side 518, multiple of 14; ImageNet mean/std.
- ``midas`` (MiDaS v3 / DPT): relative inverse depth; shorter side 384, multiple of 32; mean = std = 0.5.
- ``metric``: depth in metres; shorter side 512, multiple of 32; ImageNet mean/std.
A model with a static input size gets exactly that size; otherwise the image is resized keeping its
aspect (shorter side = input size, each side rounded to the multiple, as Depth Anything's lower-bound
rule). The prediction is resized back bilinearly (half-pixel centres) and aligned per view to the
visible SfM points (align.py): in inverse depth with scale + shift for relative families, in depth
with scale only for metric ones. Confidence is 1 on aligned pixels, 0.25 for a view aligned by the
other views' median (too few points of its own).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from runner.context import StageInputError

from .align import fit_scale_shift, sample_bilinear
from .params import Params
from .views import View, visible_points

IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
FAMILIES = {  # family: (inverse depth?, shorter side, multiple, (mean, std))
    "depth_anything_v2": (True, 518, 14, IMAGENET),
    "midas": (True, 384, 32, ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))),
    "metric": (False, 512, 32, IMAGENET),
}
MIN_POINTS = 10


def open_model(path: Path, device: str):
    """(session, input name, static (h, w) or None); any wrong model fails in one line."""
    import onnxruntime as ort
    providers = ["CPUExecutionProvider"]
    if device.startswith("cuda") and "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    try:
        sess = ort.InferenceSession(str(path), providers=providers)
    except Exception as e:  # onnxruntime raises several exception types for bad files
        msg = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise StageInputError(f"model {path.name}: not a loadable ONNX model ({msg}); "
                              "export the depth network to ONNX (opset >= 11)") from e
    ins = sess.get_inputs()
    if len(ins) != 1 or len(ins[0].shape) != 4:
        got = [list(i.shape) for i in ins]
        raise StageInputError(f"model {path.name}: expected one image input [1, 3, H, W], got inputs {got}; "
                              "export the model with a single NCHW RGB input")
    n, c, h, w = ins[0].shape
    if (isinstance(c, int) and c != 3) or (isinstance(n, int) and n != 1):
        raise StageInputError(f"model {path.name}: expected input [1, 3, H, W], got {list(ins[0].shape)}; "
                              "the model must take one RGB image")
    static = (h, w) if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0 else None
    return sess, ins[0].name, static


def input_shape(h: int, w: int, size: int, multiple: int) -> tuple[int, int]:
    """Model input (h', w') keeping aspect: shorter side -> size, each side a multiple (lower bound)."""
    scale = size / min(h, w)

    def fit(x: float, lo: float) -> int:
        y = int(round(x / multiple) * multiple)
        return y if y >= lo else int(np.ceil(x / multiple) * multiple)

    return max(multiple, fit(h * scale, min(size, h * scale))), max(multiple, fit(w * scale, min(size, w * scale)))


def predict(sess, name: str, image: np.ndarray, hw_in: tuple[int, int], mean, std, model: str) -> np.ndarray:
    """Raw model output resized back to the image: [H, W] float32."""
    h, w = image.shape[:2]
    x = cv2.resize(image.astype(np.float32) / 255.0, (hw_in[1], hw_in[0]), interpolation=cv2.INTER_CUBIC)
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    out = np.asarray(sess.run(None, {name: x.transpose(2, 0, 1)[None].astype(np.float32)})[0])
    y = out.reshape(out.shape[-2:]) if out.ndim >= 2 and int(np.prod(out.shape[:-2])) == 1 else None
    if y is None or min(y.shape) < 2 or abs(np.log((y.shape[0] / y.shape[1]) / (hw_in[0] / hw_in[1]))) > 0.25:
        raise StageInputError(f"model {model}: output shape {list(out.shape)} is not a depth map [1, (1,) H, W] "
                              f"for input [1, 3, {hw_in[0]}, {hw_in[1]}]; use a dense depth model")
    if not np.isfinite(y).all():
        raise StageInputError(f"model {model}: output has NaN/inf values; check the export and the normalisation")
    return cv2.resize(y.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def onnx_depths(views: list[View], pts: np.ndarray, p: Params, path: Path | None, device: str = "cpu",
                progress: Callable[[Iterable, str], Iterable] = lambda it, d: it):
    """(depths, confidences, per-view stats, index info) for all views; ``path`` is ``p.model`` resolved."""
    if path is None:
        raise StageInputError("depth.model: backend onnx needs a model path; set depth params "
                              "{backend: onnx, model: path/to/model.onnx} or use backend plane_sweep")
    family, mean, std = p.family, p.mean, p.std
    inverse, size0, mult0, (mean0, std0) = FAMILIES[family]
    sess, name, static = open_model(Path(path), device)
    size, mult = p.input_size or size0, p.size_multiple or mult0
    raw, fits, stats = [], [], []
    for v in progress(views, "onnx depth"):
        hw_in = static or input_shape(v.hw[0], v.hw[1], size, mult)
        pred = predict(sess, name, v.image, hw_in, mean or mean0, std or std0, path.name)
        uv, z = visible_points(v, pts)
        fit = None
        if len(z) >= MIN_POINTS:
            target = 1.0 / z if inverse else z
            fit = fit_scale_shift(sample_bilinear(pred, uv), target, with_shift=inverse, outlier=p.align_outlier)
        raw.append(pred)
        fits.append(fit)
        stats.append({"input_shape": list(hw_in), **(fit.stats() if fit else {"points": int(len(z))})})
    ok = [f for f in fits if f is not None]
    if not ok:
        raise StageInputError(f"points: no view sees {MIN_POINTS} or more sparse points, so the {family} "
                              "prediction cannot be scaled; rerun sfm with more features or use plane_sweep")
    med_s, med_t = float(np.median([f.scale for f in ok])), float(np.median([f.shift for f in ok]))
    depths, confs = [], []
    for v, pred, fit, st in zip(views, raw, fits, stats):
        s, t = (fit.scale, fit.shift) if fit else (med_s, med_t)
        val = s * pred + t
        d = np.where(val > 1e-8, 1.0 / np.maximum(val, 1e-8), 0.0) if inverse else np.maximum(val, 0.0)
        if v.mask is not None:
            d = d * v.mask
        st["aligned"] = fit is not None
        depths.append(d.astype(np.float32))
        confs.append(((d > 0) * (1.0 if fit else 0.25)).astype(np.float32))
    info = {"model": path.name, "family": family, "inverse_depth": inverse,
            "providers": list(sess.get_providers())}
    return depths, confs, stats, info
