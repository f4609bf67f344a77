"""Scale/shift alignment of a relative prediction to the sparse SfM points seen in one view.

The fit happens in the model's own space: ``target ~ s * pred + t`` with target = 1 / z for
disparity models (Depth Anything V2, MiDaS) and target = z (shift fixed at 0) for metric models.
Robustness: a least-median-of-squares start over deterministic random pairs (survives up to ~50%
outliers, e.g. points on the far side of the object that the z-buffer did not remove), then
iterated least squares on the points within ``outlier`` robust sigmas (1.4826 * MAD).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Alignment:
    scale: float
    shift: float
    inliers: np.ndarray   # [M] bool
    residual: float       # median |target - (s pred + t)| over inliers, in the fitted space

    def stats(self) -> dict:
        return {"scale": self.scale, "shift": self.shift, "inlier_share": float(self.inliers.mean()),
                "residual": self.residual, "points": int(self.inliers.size)}


def _lsq(p: np.ndarray, y: np.ndarray, with_shift: bool) -> tuple[float, float]:
    if with_shift:
        A = np.stack([p, np.ones_like(p)], 1)
        (s, t), *_ = np.linalg.lstsq(A, y, rcond=None)
        return float(s), float(t)
    return float(p @ y / max(p @ p, 1e-30)), 0.0


def fit_scale_shift(pred: np.ndarray, target: np.ndarray, with_shift: bool = True, outlier: float = 3.0,
                    iters: int = 10, trials: int = 300, seed: int = 0) -> Alignment:
    """Robust fit of target [M] ~ scale * pred [M] + shift (shift = 0 unless with_shift)."""
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    need = 2 if with_shift else 1
    if pred.size < need + 1 or pred.shape != target.shape:
        raise ValueError(f"alignment needs at least {need + 1} matched values, got {pred.size}")
    rng = np.random.default_rng(seed)
    best, best_med = _lsq(pred, target, with_shift), np.inf
    for _ in range(trials):
        idx = rng.choice(pred.size, need, replace=False)
        if with_shift:
            dp = pred[idx[1]] - pred[idx[0]]
            if abs(dp) < 1e-12:
                continue
            s = (target[idx[1]] - target[idx[0]]) / dp
            cand = (s, target[idx[0]] - s * pred[idx[0]])
        else:
            if abs(pred[idx[0]]) < 1e-12:
                continue
            cand = (target[idx[0]] / pred[idx[0]], 0.0)
        med = np.median((target - cand[0] * pred - cand[1]) ** 2)
        if med < best_med:
            best, best_med = cand, med
    s, t = best
    inl = np.ones(pred.size, dtype=bool)
    for _ in range(iters):
        r = target - s * pred - t
        sigma = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-12 * (np.abs(target).mean() + 1e-30)
        new = np.abs(r) <= outlier * sigma
        if new.sum() < need + 1:
            break
        s, t = _lsq(pred[new], target[new], with_shift)
        if np.array_equal(new, inl):
            break
        inl = new
    r = target - s * pred - t
    return Alignment(float(s), float(t), inl, float(np.median(np.abs(r[inl]))) if inl.any() else float("nan"))


def sample_bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Values of img [H, W] at continuous pixel coordinates uv [M, 2] (pixel centres at +0.5)."""
    h, w = img.shape
    x = np.clip(uv[:, 0] - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    return ((img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy)
            + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy)
