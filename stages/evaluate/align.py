"""Rigid ICP refinement (scale fixed) of a reconstruction onto the GT surface.

Point-to-plane ICP with exact closest points on the GT triangles: for a sample p with closest GT
point q at distance d, the plane normal is n = (p - q) / d (exactly the surface normal wherever q
lies inside a face), the linearised residual d + (p x n).w + n.t is solved by least squares for a
small rotation w and translation t, and pairs farther than the trim distance (the ``trim`` quantile
of the current distances, never more than ``max_dist``) are ignored. The scale from the camera
Sim(3) stays fixed: ICP with a free scale drifts on partial surfaces.
"""
from __future__ import annotations

import numpy as np

from .distances import closest_points


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def transform(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    return points @ M[:3, :3].T + M[:3, 3]


def icp_refine(points: np.ndarray, gt_v: np.ndarray, gt_f: np.ndarray, gt_from_rec: np.ndarray,
               max_dist: float, iters: int = 30, trim: float = 0.9, tol: float = 1e-7) -> tuple[np.ndarray, dict]:
    """(refined gt_from_rec [4, 4], info) for reconstruction samples ``points`` [N, 3] (rec frame)."""
    M = np.array(gt_from_rec, dtype=np.float64)
    scale_ref = float(np.linalg.norm(points - points.mean(0), axis=1).mean()) or 1.0
    info = {"iterations": 0, "pairs": 0, "rms_before": None, "rms_after": None}
    for it in range(iters):
        p = transform(points, M)
        q, d = closest_points(p, gt_v, gt_f, max_dist)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        thr = min(float(np.quantile(d[ok], trim)), max_dist)
        sel = ok & (d <= thr) & (d > 1e-12 * scale_ref)
        rms = float(np.sqrt(np.mean(d[ok & (d <= thr)] ** 2)))
        if info["rms_before"] is None:
            info["rms_before"] = rms
        if sel.sum() < 6:
            info["rms_after"] = rms
            break
        ps, qs = p[sel], q[sel]
        n = (ps - qs) / d[sel, None]
        c = ps.mean(0)
        J = np.concatenate([np.cross(ps - c, n), n], 1)          # [m, 6]
        x = -np.linalg.lstsq(J, d[sel], rcond=None)[0]
        dR = _rodrigues(x[:3])
        D = np.eye(4)
        D[:3, :3] = dR
        D[:3, 3] = c - dR @ c + x[3:]
        M = D @ M
        info.update(iterations=it + 1, pairs=int(sel.sum()), rms_after=rms)
        if np.linalg.norm(x[:3]) < tol and np.linalg.norm(x[3:]) < tol * scale_ref:
            break
    return M, info
