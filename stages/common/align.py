"""Similarity alignment (Umeyama 1991) with an optional robust (trimmed) loop.

``umeyama(src, dst)`` returns (s, R, t) minimising sum ||dst - (s R src + t)||^2; points [N, 3].
"""
from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t for matched points [N, 3] (N >= 3)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two matched [N>=3, 3] point sets, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def robust_umeyama(src: np.ndarray, dst: np.ndarray, iters: int = 5, keep: float = 0.8,
                   with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Trimmed Umeyama: refit on the ``keep`` share of pairs with the smallest residuals.
    Returns (s, R, t, inlier mask [N])."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    inl = np.ones(len(src), dtype=bool)
    s, R, t = umeyama(src, dst, with_scale)
    for _ in range(iters):
        res = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
        k = max(3, int(np.ceil(keep * len(src))))
        new = np.zeros(len(src), dtype=bool)
        new[np.argsort(res)[:k]] = True
        if np.array_equal(new, inl):
            break
        inl = new
        s, R, t = umeyama(src[inl], dst[inl], with_scale)
    return s, R, t, inl


def similarity_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[4, 4] matrix of x -> s R x + t."""
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    return M


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a R_b^T in degrees."""
    c = (np.trace(R_a @ R_b.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
