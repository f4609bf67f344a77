"""What every built-in surface offers the renderer (``SurfaceField``), and the sphere tracer they share.

Three kinds implement it: radius maps (field.py: solids of revolution and star-shaped heads), CSG
solids of exact SDF primitives (csg.py: thin parts), and triangle meshes (mesh_field.py: scans,
ray-cast with Open3D). Units: world units; the object fits a sphere of radius ~1 about the origin.
"""
from __future__ import annotations

from typing import Callable, Protocol

import numpy as np
import torch


class SurfaceField(Protocol):
    bound: float
    """Radius of a sphere about the origin that holds the whole surface."""

    def trace(self, O: torch.Tensor, D: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """First hit of rays O + t D (O, D [M, 3], D unit): t [M] (0 on a miss), hit [M] bool and
        surface coordinates [M, k] that ``albedo`` understands."""

    def normal(self, P: torch.Tensor) -> torch.Tensor:
        """World unit normals [M, 3] float32 at surface points P [M, 3]."""

    def texture(self, resolution: int) -> torch.Tensor:
        """The albedo texture [Tv, Tu, 3] float32 (linear light) for renders at ``resolution`` px."""

    def albedo(self, tex: torch.Tensor, uv: torch.Tensor, P: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """Linear albedo [M, 3] at hits with surface coordinates uv [M, k], points P and normals n [M, 3]."""

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Watertight GT mesh: vertices [V, 3] float64 world, faces [F, 3] int64 (outward)."""

    def f_np(self, pts: np.ndarray) -> np.ndarray:
        """Implicit f [M] at points [M, 3]: 0 on the surface, > 0 outside, |f| <= L * distance."""

    def sdf_np(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance [M] (first order where f is not exact) at points [M, 3]."""


def sphere_sections(O: torch.Tensor, D: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit t [M] of rays O + t D [M, 3] with the sphere |x| = radius (exit < entry: a miss)."""
    b = (O * D).sum(1)
    disc = b * b - ((O * O).sum(1) - radius * radius)
    sq = torch.sqrt(torch.clamp(disc, min=0))
    t0 = -b - sq
    t1 = torch.where(disc > 0, -b + sq, torch.full_like(b, -1.0))
    return torch.clamp(t0, min=0), t1


def sphere_trace(O: torch.Tensor, D: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor,
                 march: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
                 f: Callable[[torch.Tensor], torch.Tensor], max_iters: int = 400, bisect: int = 5,
                 secant: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """First zero of f along rays O + t D (O, D [M, 3]) within [t_near, t_far] [M].

    ``march(P [K, 3]) -> (f [K], step [K])`` gives f and a step along which f cannot reach 0 (kept
    above a minimum step by the caller, so the march crosses the surface instead of creeping up to
    it); a crossing is then refined by bisection and false-position steps. Returns t [M] (0 on a
    miss) and hit [M] bool. Rays still outside after ``max_iters`` steps count as misses.
    """
    t = torch.zeros(len(O), dtype=O.dtype)
    hit = torch.zeros(len(O), dtype=torch.bool)
    idx = torch.nonzero(t_far > t_near).squeeze(1)
    # active state, compacted with one index_select per step: o (3), d (3), t_far, t_prev
    S = torch.cat([O[idx], D[idx], t_far[idx, None], t_near[idx, None]], 1)
    cur = t_near[idx]
    lo_list, hi_list, id_list = [], [], []
    for _ in range(max_iters):
        if len(idx) == 0:
            break
        fv, step = march(S[:, 0:3] + cur[:, None] * S[:, 3:6])
        crossed = fv <= 0
        if bool(crossed.any()):
            lo_list.append(S[crossed, 7]); hi_list.append(cur[crossed]); id_list.append(idx[crossed])
        nxt = cur + step
        keep = (~crossed) & (cur <= S[:, 6])
        k = torch.nonzero(keep).squeeze(1)
        S[:, 7] = cur
        S, idx, cur = S.index_select(0, k), idx.index_select(0, k), nxt.index_select(0, k)
    if not id_list:
        return t, hit
    lo, hi, ids = torch.cat(lo_list), torch.cat(hi_list), torch.cat(id_list)
    o, d = O[ids], D[ids]
    flo, fhi = f(o + lo[:, None] * d), f(o + hi[:, None] * d)
    for k in range(bisect + secant):  # invariant: f(lo) > 0 >= f(hi); bisection, then secant steps
        if k < bisect:
            mid = 0.5 * (lo + hi)
        else:                          # false position, kept inside the bracket
            w = torch.clamp(flo / torch.clamp(flo - fhi, min=1e-20), 0.02, 0.98)
            mid = lo + w * (hi - lo)
        fm = f(o + mid[:, None] * d)
        inside = fm <= 0
        hi, fhi = torch.where(inside, mid, hi), torch.where(inside, fm, fhi)
        lo, flo = torch.where(inside, lo, mid), torch.where(inside, flo, fm)
    w = torch.clamp(flo / torch.clamp(flo - fhi, min=1e-20), 0, 1)   # final secant step
    t[ids] = lo + w * (hi - lo)
    hit[ids] = True
    return t, hit


def central_gradient(f: Callable[[torch.Tensor], torch.Tensor], P: torch.Tensor, h: float = 2e-4) -> torch.Tensor:
    """Gradient [M, 3] of f at P [M, 3] by central differences (in P's dtype)."""
    return torch.stack([f(P + h * e) - f(P - h * e) for e in torch.eye(3, dtype=P.dtype)], 1) / (2 * h)
