"""Sparse, chunked marching cubes of an SDF over the bounding cube [-b, b]^3 of the unit frame (shared by
the mesh stage and the built-in renderer's GT meshes).

A coarse pass (``coarse`` cells per axis) finds cells that may hold the surface (a sign change, or
|f| at a corner below 1.5 x the cell diagonal, then dilated by one cell); the fine grid
(``resolution`` cells per axis) is visited in chunks of coarse cells, refined level by level (factors
of 2-4): node values are the trilinear interpolation of the level above, replaced by exact SDF values
at every node of the cells that level marked active, and scikit-image's marching cubes runs on the
finest values of the chunk. Chunks share their boundary nodes, so their vertices coincide there and
are welded (cleanup.weld). Memory is bounded by one chunk ((resolution / coarse * chunk + 1)^3
floats), so resolution 1024 fits easily; the sparse pass gives the same metrics as a dense 256^3 grid
in a fraction of the time (3-9 s instead of 31-56 s on 2 cores).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .meshlab import weld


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


def _active_cells(vals: np.ndarray, level: float, thr: float) -> np.ndarray:
    """Cells [a, b, c] of node values [a+1, b+1, c+1] that may hold the surface: a sign change, or a
    corner closer to it than ``thr``; dilated by one cell."""
    from scipy.ndimage import binary_dilation
    a, b, c = (s - 1 for s in vals.shape)
    corners = np.stack([vals[i:i + a, j:j + b, k:k + c] for i in (0, 1) for j in (0, 1) for k in (0, 1)], 0)
    act = ((corners.min(0) <= level) & (corners.max(0) >= level)) | (np.abs(corners - level).min(0) < thr)
    return binary_dilation(act, iterations=1)


def _cell_nodes(cells: np.ndarray) -> np.ndarray:
    """Node mask [a+1, b+1, c+1] of every corner of the marked cells [a, b, c]."""
    node = np.zeros(tuple(s + 1 for s in cells.shape), bool)
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                node[di:di + cells.shape[0], dj:dj + cells.shape[1], dk:dk + cells.shape[2]] |= cells
    return node


def _refine(sdf, vals: np.ndarray, cells: np.ndarray, factor: int, origin: np.ndarray, h: float) -> tuple[np.ndarray, int]:
    """Node values one level finer (``factor`` x, spacing ``h``): trilinear from ``vals``, exact at every
    node of the finer cells inside the marked cells. Returns (values, exact evaluations)."""
    fine = _upsample_trilinear(vals, factor)
    node = _cell_nodes(np.repeat(np.repeat(np.repeat(cells, factor, 0), factor, 1), factor, 2))
    idx = np.nonzero(node.reshape(-1))[0]
    ii, jj, kk = np.unravel_index(idx, fine.shape)
    fine.reshape(-1)[idx] = sdf(origin + h * np.stack([ii, jj, kk], 1))
    return fine, len(idx)


def _level_factors(r: int) -> list[int]:
    """Split the coarse-to-fine factor r into steps of 4 or 2 (e.g. 8 -> [2, 4], 16 -> [4, 4])."""
    out = []
    while r > 1:
        f = 4 if r % 4 == 0 and r > 4 else r if r in (2, 3, 4) else 2 if r % 2 == 0 else r
        out.append(f)
        r //= f
    return out


def sparse_marching_cubes(sdf: Callable[[np.ndarray], np.ndarray], resolution: int = 256, coarse: int = 64,
                          bound: float = 1.0, chunk: int = 16, level: float = 0.0,
                          log: Callable[[str], None] | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Mesh the zero level set of ``sdf`` (x [N, 3] -> [N], unit frame) inside [-bound, bound]^3.

    Hierarchical: exact values on the coarse grid, then per chunk one or two finer levels (factors of
    2-4), each evaluated exactly only at the nodes of the cells the level above marked as possibly
    holding the surface. Returns vertices [V, 3] (unit frame), faces [F, 3] (outward normals:
    counter-clockwise seen from outside where f > 0) and stats (evaluated points, active share, chunks).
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
    active = _active_cells(vc, level, 1.5 * math.sqrt(3) * hc)
    factors = _level_factors(r)
    verts, faces, nv, chunks = [], [], 0, 0
    for ci in range(0, coarse, chunk):
        for cj in range(0, coarse, chunk):
            for ck in range(0, coarse, chunk):
                cells = active[ci:ci + chunk, cj:cj + chunk, ck:ck + chunk]
                if not cells.any():
                    continue
                chunks += 1
                vals = vc[ci:ci + cells.shape[0] + 1, cj:cj + cells.shape[1] + 1, ck:ck + cells.shape[2] + 1]
                origin = lo + hc * np.array([ci, cj, ck])
                step = hc
                for k, f in enumerate(factors):
                    step /= f
                    vals, n = _refine(sdf, vals, cells, f, origin, step)
                    evaluated += n
                    if k < len(factors) - 1:
                        cells = _active_cells(vals, level, 1.5 * math.sqrt(3) * step)
                if not (vals.min() < level < vals.max()):
                    continue
                v, fc, _, _ = marching_cubes(vals, level=level, spacing=(h, h, h), allow_degenerate=False)
                verts.append(v + origin)
                faces.append(fc + nv)
                nv += len(v)
    stats = {"resolution": resolution, "coarse": coarse, "levels": [coarse] + [int(coarse * np.prod(factors[:i + 1]))
             for i in range(len(factors))], "evaluated_points": int(evaluated),
             "dense_points": int((resolution + 1) ** 3), "active_cells": float(active.mean()), "chunks": chunks}
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), stats
    v = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int64)
    v, f = weld(v, f, tol=1e-3 * h)
    # skimage (gradient_direction="descent") already winds faces counter-clockwise seen from f > 0
    return v, f, stats
