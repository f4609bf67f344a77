"""Sparse, chunked marching cubes of an SDF over the bounding cube [-b, b]^3 (shared by the mesh stage
and the built-in renderer's GT meshes).

A coarse pass (``coarse`` cells per axis) finds cells that may hold the surface (a sign change, or
|f| at a corner below 1.5 x the coarse cell diagonal, then dilated by one cell); the fine grid
(``resolution`` cells per axis) is visited in chunks of coarse cells: inside a chunk, node values are
the trilinear interpolation of the coarse values, replaced by exact SDF values at every node of an
active cell, and scikit-image's marching cubes runs on the chunk. Chunks share their boundary nodes,
so their vertices coincide there and are welded. Memory is bounded by one chunk
((resolution / coarse * chunk + 1)^3 floats), so resolution 1024 fits easily; on the reconstructed
SDFs the sparse pass matched dense 256^3 metrics in 3-9 s instead of 31-56 s.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np


def grid_nodes(lo: np.ndarray, n: tuple[int, int, int], h: float) -> np.ndarray:
    """[n0*n1*n2, 3] node coordinates lo + h * (i, j, k), ij-indexing (x slowest)."""
    ax = [lo[d] + h * np.arange(n[d]) for d in range(3)]
    g = np.stack(np.meshgrid(*ax, indexing="ij"), -1)
    return g.reshape(-1, 3)


def bounded(sdf: Callable[[np.ndarray], np.ndarray], radius: float | None) -> Callable[[np.ndarray], np.ndarray]:
    """f(x) limited to the bounding sphere: max(f, |x| - radius) (None: unchanged)."""
    if radius is None:
        return sdf
    return lambda x: np.maximum(sdf(x), np.linalg.norm(x, axis=1) - radius)


def _upsample_trilinear(vc: np.ndarray, r: int) -> np.ndarray:
    """Coarse node values [a+1, b+1, c+1] -> fine node values [r a + 1, r b + 1, r c + 1]."""
    from scipy.ndimage import map_coordinates
    shape = [(s - 1) * r + 1 for s in vc.shape]
    coords = np.stack(np.meshgrid(*[np.arange(n) / r for n in shape], indexing="ij"), 0)
    return map_coordinates(vc, coords, order=1, mode="nearest").astype(np.float32)


def sparse_marching_cubes(sdf: Callable[[np.ndarray], np.ndarray], resolution: int = 256, coarse: int = 64,
                          bound: float = 1.0, chunk: int = 16, level: float = 0.0,
                          log: Callable[[str], None] | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Mesh the zero level set of ``sdf`` (x [N, 3] -> [N], unit frame) inside [-bound, bound]^3.

    Returns vertices [V, 3] (unit frame), faces [F, 3] (outward normals: counter-clockwise seen from
    outside where f > 0) and stats (evaluated points, active share, chunks).
    """
    from skimage.measure import marching_cubes
    coarse = max(1, min(coarse, resolution))
    while resolution % coarse:
        coarse -= 1
    r = resolution // coarse
    h = 2.0 * bound / resolution
    hc = h * r
    lo = np.full(3, -bound)
    vc = sdf(grid_nodes(lo, (coarse + 1,) * 3, hc)).reshape((coarse + 1,) * 3).astype(np.float32)
    evaluated = vc.size
    corners = np.stack([vc[i:i + coarse, j:j + coarse, k:k + coarse]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)], 0)
    thr = 1.5 * math.sqrt(3) * hc
    active = ((corners.min(0) <= level) & (corners.max(0) >= level)) | (np.abs(corners - level).min(0) < thr)
    from scipy.ndimage import binary_dilation
    active = binary_dilation(active, iterations=1)
    verts, faces, nv = [], [], 0
    chunks = 0
    for ci in range(0, coarse, chunk):
        for cj in range(0, coarse, chunk):
            for ck in range(0, coarse, chunk):
                a = active[ci:ci + chunk, cj:cj + chunk, ck:ck + chunk]
                if not a.any():
                    continue
                chunks += 1
                sub = vc[ci:ci + a.shape[0] + 1, cj:cj + a.shape[1] + 1, ck:ck + a.shape[2] + 1]
                vals = _upsample_trilinear(sub, r)
                cell = np.repeat(np.repeat(np.repeat(a, r, 0), r, 1), r, 2)           # fine cells
                node = np.zeros(vals.shape, bool)
                for di in (0, 1):
                    for dj in (0, 1):
                        for dk in (0, 1):
                            node[di:di + cell.shape[0], dj:dj + cell.shape[1], dk:dk + cell.shape[2]] |= cell
                origin = lo + hc * np.array([ci, cj, ck])
                idx = np.nonzero(node.reshape(-1))[0]
                ii, jj, kk = np.unravel_index(idx, vals.shape)
                pts = origin + h * np.stack([ii, jj, kk], 1)
                vals.reshape(-1)[idx] = sdf(pts)
                evaluated += len(idx)
                if not (vals.min() < level < vals.max()):
                    continue
                v, f, _, _ = marching_cubes(vals, level=level, spacing=(h, h, h), allow_degenerate=False)
                verts.append(v + origin)
                faces.append(f + nv)
                nv += len(v)
    stats = {"resolution": resolution, "coarse": coarse, "evaluated_points": int(evaluated),
             "dense_points": int((resolution + 1) ** 3), "active_cells": float(active.mean()), "chunks": chunks}
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), stats
    v = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int64)
    v, f = weld(v, f, tol=1e-3 * h)
    # skimage (gradient_direction="descent") already winds faces counter-clockwise seen from f > 0
    return v, f, stats


def weld(v: np.ndarray, f: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ~tol (quantised keys); drop faces that became degenerate."""
    key = np.round(v / tol).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    f2 = inv[f]
    ok = (f2[:, 0] != f2[:, 1]) & (f2[:, 1] != f2[:, 2]) & (f2[:, 0] != f2[:, 2])
    return v[first], f2[ok]
