"""Held-out reconstruction quality: the AE from Z_wave vs bicubic up-sampling.

Both reconstruct the normalised finest-scale map ([-1, 1], fill outside the object). Metrics are
taken on the valid pixels ("valid") and on the valid pixels at least 4 px from an invalid one
("interior", fine relief without silhouettes):
- PSNR with data range 2 (the peak-to-peak range of the normalised depth), ``stages.common.evaluation.psnr``;
- high-band relative error = ||H(pred) - H(gt)|| / ||H(gt)|| over the LH, HL, HH Haar bands of the
  finest scale, on the 2x2 blocks that lie entirely inside the region.
Baselines: ``bicubic`` up-samples the 1/4-scale map (the paper's 64 px input for 256 px; the
issue's bar), ``bicubic2`` the 1/2-scale map, which has as many numbers as Z_wave (4 channels at
1/4 scale): beating bicubic2 means the learned latent/decoder add detail beyond the equal-size map
(the untrained AE equals bicubic2, see model.py).
"""
from __future__ import annotations

import numpy as np
import torch

from stages.common.evaluation import psnr

from .haar import dwt
from .model import WaveletAE


@torch.no_grad()
def reconstruct(model: WaveletAE, depth: np.ndarray, device: str = "cpu") -> np.ndarray:
    """depth [h, w] normalised -> AE reconstruction [h, w] from the deterministic latent."""
    x = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None, None].to(device)
    return model(x)[0, 0].cpu().numpy()


def bicubic(depth: np.ndarray, factor: int = 4) -> np.ndarray:
    """[h, w] -> area-downsample by ``factor`` -> bicubic back to [h, w]."""
    import cv2
    h, w = depth.shape
    small = cv2.resize(depth, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def scores(pred: np.ndarray, gt: np.ndarray, region: np.ndarray) -> dict[str, float]:
    """pred, gt [h, w]; region [h, w] bool -> psnr, high_rel_err, mae."""
    err = (pred - gt)[region]
    bp = dwt(torch.from_numpy(pred[None, None].astype(np.float64)))[0, 1:].numpy()  # [3, h/2, w/2]
    bg = dwt(torch.from_numpy(gt[None, None].astype(np.float64)))[0, 1:].numpy()
    r = region.reshape(region.shape[0] // 2, 2, region.shape[1] // 2, 2).all(axis=(1, 3))
    num = np.sqrt(((bp - bg)[:, r] ** 2).sum())
    den = np.sqrt((bg[:, r] ** 2).sum())
    return {"psnr": psnr(gt, pred, region, data_range=2.0), "high_rel_err": float(num / max(den, 1e-12)),
            "mae": float(np.abs(err).mean()) if err.size else float("nan")}


def interior(valid: np.ndarray, margin: int = 4) -> np.ndarray:
    import cv2
    k = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    return cv2.erode(valid.astype(np.uint8), k, borderValue=0).astype(bool)


def evaluate(model: WaveletAE, views: list, device: str = "cpu") -> dict:
    """Mean metrics over ``views`` (data.View) for the AE and the bicubic baseline, plus per view."""
    per = []
    for v in views:
        ae = reconstruct(model, v.depth, device)
        bc, bc2 = bicubic(v.depth), bicubic(v.depth, 2)
        row = {"id": v.id}
        for name, reg in (("valid", v.valid), ("interior", interior(v.valid))):
            if reg.sum() == 0:
                continue
            for meth, pred in (("ae", ae), ("bicubic", bc), ("bicubic2", bc2)):
                for k, val in scores(pred, v.depth, reg).items():
                    row[f"{meth}_{name}_{k}"] = float(val)
        per.append(row)
    keys = sorted({k for r in per for k in r if k != "id"})
    mean = {k: float(np.mean([r[k] for r in per if k in r])) for k in keys}
    return {"views": [v.id for v in views], "mean": mean, "per_view": per}
