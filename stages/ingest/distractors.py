"""View-inconsistent clutter for the ``distractors: true`` variant.

Per view, 1-3 textured people-like or horse-like sprites are alpha-composited (linear light) at a
random place that overlaps the object's silhouette, so they partly occlude it — like passers-by in
tourist photos. Random per view (seeded by (seed, view)), so no two views agree on them.
"""
from __future__ import annotations

import numpy as np

from .texture import sprite


def add_distractors(lin: np.ndarray, coverage: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """lin [N, H, W, 3] linear colour, coverage [N, H, W] object coverage ->
    (composited colour [N, H, W, 3], distractor alpha [N, H, W] in [0, 1])."""
    n, h, w = coverage.shape
    out = lin.copy()
    alpha_all = np.zeros((n, h, w), np.float32)
    for i in range(n):
        rng = np.random.default_rng([seed, 2, i])
        ys, xs = np.nonzero(coverage[i] > 0)
        if len(ys) == 0:
            ys, xs = np.array([h // 2]), np.array([w // 2])
        for _ in range(int(rng.integers(1, 4))):
            kind = "person" if rng.random() < 0.55 else "horse"
            sh = int(h * rng.uniform(0.3, 0.6)) if kind == "person" else int(h * rng.uniform(0.2, 0.4))
            rgb, a = sprite(kind, max(sh, 8), rng)
            ph, pw = a.shape
            k = int(rng.integers(len(ys)))             # anchor on an object pixel, offset sideways
            cy = int(ys[k] + rng.uniform(-0.3, 0.3) * ph)
            cx = int(xs[k] + rng.choice([-1, 1]) * rng.uniform(0.2, 0.5) * pw)
            y0, x0 = cy - ph // 2, cx - pw // 2
            sy0, sx0 = max(0, -y0), max(0, -x0)
            dy0, dx0 = max(0, y0), max(0, x0)
            dy1, dx1 = min(h, y0 + ph), min(w, x0 + pw)
            if dy1 <= dy0 or dx1 <= dx0:
                continue
            sa = a[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
            sc = rgb[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
            reg = out[i, dy0:dy1, dx0:dx1]
            out[i, dy0:dy1, dx0:dx1] = reg * (1 - sa[..., None]) + sc * sa[..., None]
            A = alpha_all[i, dy0:dy1, dx0:dx1]
            alpha_all[i, dy0:dy1, dx0:dx1] = 1 - (1 - A) * (1 - sa)
    return out, alpha_all
