"""Held-out evaluation shared by stages: which views are held out, and PSNR."""
from __future__ import annotations

import numpy as np


def heldout_views(n: int, every: int) -> list[int]:
    """Indices (in index order) of the views held out of training: the middle one of every block of
    ``every`` views (i % every == every // 2), none when ``every`` <= 0 or there is only one view."""
    if every <= 0 or n <= 1:
        return []
    return [i for i in range(n) if i % every == every // 2]


def psnr(reference: np.ndarray, test: np.ndarray, mask: np.ndarray | None = None, data_range: float = 1.0,
         max_db: float = 100.0) -> float:
    """Peak signal-to-noise ratio in dB (``skimage.metrics.peak_signal_noise_ratio``) over the pixels of
    ``mask`` [H, W] (all pixels when None or empty); identical inputs give ``max_db``."""
    from skimage.metrics import peak_signal_noise_ratio
    a, b = np.asarray(reference, dtype=np.float64), np.asarray(test, dtype=np.float64)
    if mask is not None and np.any(mask):
        a, b = a[np.asarray(mask, bool)], b[np.asarray(mask, bool)]
    if a.size == 0:
        return float("nan")
    if np.array_equal(a, b):
        return float(max_db)
    return float(min(max_db, peak_signal_noise_ratio(a, b, data_range=data_range)))
