"""Rigid ICP refinement (scale fixed) of a reconstruction onto the GT surface.

Point-to-plane ICP against dense area-uniform GT samples carrying their face normals (a KD-tree
built once): the residual n.(p - s) of a reconstruction sample p to its nearest GT sample s is the
distance to the GT tangent plane, exact to second order in the sample spacing. Each step solves
the linearised residual n.(p - s) + (p x n).w + n.t by least squares for a small rotation w and a
translation t; pairs farther than the trim distance (the ``trim`` quantile of the current
distances, never more than ``max_dist``) are ignored. The scale from the camera Sim(3) stays
fixed: ICP with a free scale drifts on partial surfaces.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .distances import sample_surface


def transform(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    return points @ M[:3, :3].T + M[:3, 3]


def icp_refine(points: np.ndarray, gt_v: np.ndarray, gt_f: np.ndarray, gt_from_rec: np.ndarray,
               max_dist: float, iters: int = 30, trim: float = 0.9, tol: float = 1e-7,
               gt_samples: int | None = None, seed: int = 0) -> tuple[np.ndarray, dict]:
    """(refined gt_from_rec [4, 4], info) for reconstruction samples ``points`` [N, 3] (rec frame)."""
    M = np.array(gt_from_rec, dtype=np.float64)
    gt_samples = gt_samples or min(300_000, 20 * len(points))
    tgt, face_idx = sample_surface(gt_v, gt_f, gt_samples, np.random.default_rng(seed))
    tri = np.asarray(gt_v, dtype=np.float64)[np.asarray(gt_f)[face_idx]]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    tree = cKDTree(tgt)
    info = {"iterations": 0, "pairs": 0, "rms_before": None, "rms_after": None, "gt_samples": gt_samples}
    for it in range(iters + 1):
        p = transform(points, M)
        dist, j = tree.query(p, distance_upper_bound=max_dist, workers=-1)
        ok = np.isfinite(dist)
        if ok.sum() < 6:
            break
        r = np.where(ok, ((p - tgt[np.minimum(j, len(tgt) - 1)]) * nrm[np.minimum(j, len(tgt) - 1)]).sum(1), 0)
        thr = min(float(np.quantile(dist[ok], trim)), max_dist)
        sel = ok & (dist <= thr)
        rms = float(np.sqrt(np.mean(r[sel] ** 2)))
        info["rms_before"] = rms if info["rms_before"] is None else info["rms_before"]
        info.update(rms_after=rms, pairs=int(sel.sum()))
        if it == iters or sel.sum() < 6:
            break
        ps, n = p[sel], nrm[j[sel]]
        c = ps.mean(0)
        J = np.concatenate([np.cross(ps - c, n), n], 1)          # [m, 6]
        x = -np.linalg.lstsq(J, r[sel], rcond=None)[0]
        dR = cv2.Rodrigues(x[:3])[0]
        step_tf = np.eye(4)                                       # this iteration's rigid update
        step_tf[:3, :3] = dR
        step_tf[:3, 3] = c - dR @ c + x[3:]
        M = step_tf @ M
        info["iterations"] = it + 1
        if np.linalg.norm(x[:3]) < tol and np.linalg.norm(x[3:]) < tol * max_dist:
            break
    return M, info
