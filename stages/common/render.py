"""A small numpy z-buffer rasteriser: normal-shaded renders of triangle meshes and point splats.

OpenCV cameras (x right, y down, z forward), pixel centres at +0.5, like ``cameras.py``.
``rasterize`` finds, per pixel, the nearest triangle whose interior covers the pixel centre
(edge functions over each triangle's pixel bounding box, generated in vectorised chunks; the
z-buffer is a sort by depth and a first-per-pixel pick), with perspective-correct barycentrics.
``render_normals`` shades with interpolated area-weighted vertex normals: ``mode="shaded"`` is a
grey two-sided headlight Lambertian (shows relief best), ``mode="normal"`` the usual normal-map
colours (camera-frame normal, x right, y up, z towards the viewer, mapped to [0, 255]).
Triangles with a vertex behind the near plane are dropped (no clipping): keep cameras outside.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import look_at


@dataclass(frozen=True)
class View:
    K: np.ndarray               # [3, 3]
    cam_from_world: np.ndarray  # [4, 4]
    width: int
    height: int


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """Pinhole K with the given horizontal field of view and a centred principal point."""
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def orbit_views(center: np.ndarray, radius: float, n: int, width: int = 320, height: int = 320,
                elevation_deg: float = 20.0, up: np.ndarray | None = None, fov_deg: float = 30.0,
                azimuth0_deg: float = 30.0, margin: float = 1.08) -> list[View]:
    """n cameras evenly spaced in azimuth around ``up`` at ``elevation_deg``, each looking at
    ``center`` from far enough that a sphere of ``radius`` fits the narrower image side."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    K = intrinsics(width, height, fov_deg)
    half = np.arctan(0.5 * min(width, height) / K[0, 0])
    dist = margin * radius / np.sin(half)
    a = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    el = np.radians(elevation_deg)
    views = []
    for k in range(n):
        az = np.radians(azimuth0_deg) + 2 * np.pi * k / n
        d = np.cos(el) * (np.cos(az) * a + np.sin(az) * b) + np.sin(el) * up
        c = np.asarray(center, dtype=np.float64) + dist * d
        views.append(View(K, look_at(c, np.asarray(center, dtype=np.float64), up), width, height))
    return views


def up_from_cameras(cams_from_world: list[np.ndarray]) -> np.ndarray:
    """World 'up' as the mean of the cameras' -y axes (photos are mostly taken upright)."""
    u = -np.mean([np.asarray(M)[1, :3] for M in cams_from_world], axis=0)
    n = np.linalg.norm(u)
    return u / n if n > 1e-8 else np.array([0.0, 0.0, 1.0])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals [N, 3]."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for i in range(3):
        np.add.at(n, f[:, i], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def rasterize(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
              width: int, height: int, near: float = 1e-6,
              chunk_pixels: int = 2_000_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(face id [H, W] int64, -1 where empty; barycentrics [H, W, 3]; z-depth [H, W], inf empty)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    pc = v @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    uv = (pc @ K.T)[:, :2] / np.where(z > near, z, 1.0)[:, None]
    fid = np.nonzero((z[f] > near).all(1))[0]
    tu, tv = uv[f[fid], 0], uv[f[fid], 1]                     # [T, 3]
    x0 = np.clip(np.ceil(tu.min(1) - 0.5), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(tu.max(1) - 0.5), -1, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(tv.min(1) - 0.5), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(tv.max(1) - 0.5), -1, height - 1).astype(np.int64)
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    keep = (nx > 0) & (ny > 0)
    fid, x0, y0, nx, ny = fid[keep], x0[keep], y0[keep], nx[keep], ny[keep]
    cnt = nx * ny
    zbuf = np.full(width * height, np.inf)
    fbuf = np.full(width * height, -1, dtype=np.int64)
    bbuf = np.zeros((width * height, 3))
    csum = np.cumsum(cnt)
    start = 0
    while start < len(fid):
        end = int(np.searchsorted(csum, (csum[start - 1] if start else 0) + chunk_pixels, "right"))
        end = max(end, start + 1)
        sl = slice(start, end)
        c = cnt[sl]
        loc = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
        t = np.repeat(np.arange(start, end), c)
        px = x0[t] + loc % nx[t]
        py = y0[t] + loc // nx[t]
        tri = f[fid[t]]
        a, b, cc = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
        qx, qy = px + 0.5, py + 0.5
        area = (b[:, 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (cc[:, 0] - a[:, 0])
        w0 = (b[:, 0] - qx) * (cc[:, 1] - qy) - (b[:, 1] - qy) * (cc[:, 0] - qx)
        w1 = (cc[:, 0] - qx) * (a[:, 1] - qy) - (cc[:, 1] - qy) * (a[:, 0] - qx)
        w2 = area - w0 - w1
        sg = np.where(area < 0, -1.0, 1.0)
        ins = (np.abs(area) > 1e-12) & (w0 * sg >= 0) & (w1 * sg >= 0) & (w2 * sg >= 0)
        bs = np.stack([w0, w1, w2], 1)[ins] / area[ins, None]
        zt = z[tri[ins]]
        bp = bs / zt
        depth = 1.0 / bp.sum(1)
        bp *= depth[:, None]
        pix = (py * width + px)[ins]
        order = np.lexsort((depth, pix))
        pix, depth, bp, ft = pix[order], depth[order], bp[order], fid[t[ins]][order]
        first = np.concatenate([[True], pix[1:] != pix[:-1]]) if len(pix) else np.zeros(0, bool)
        pix, depth, bp, ft = pix[first], depth[first], bp[first], ft[first]
        better = depth < zbuf[pix]
        pix = pix[better]
        zbuf[pix], fbuf[pix], bbuf[pix] = depth[better], ft[better], bp[better]
        start = end
    return fbuf.reshape(height, width), bbuf.reshape(height, width, 3), zbuf.reshape(height, width)


def render_normals(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                   width: int, height: int, mode: str = "shaded", background: int = 255,
                   vertex_colors: np.ndarray | None = None) -> np.ndarray:
    """[H, W, 3] uint8 render; ``vertex_colors`` [N, 3] in [0, 1] tints the shaded mode."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    out = np.full((height, width, 3), background, dtype=np.uint8)
    if len(f) == 0:
        return out
    fid, bary, _ = rasterize(v, f, K, cam_from_world, width, height)
    hit = fid >= 0
    tri = f[fid[hit]]
    b = bary[hit]
    vn = vertex_normals(v, f)
    n = (vn[tri] * b[:, :, None]).sum(1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    R = cam_from_world[:3, :3]
    nc = n @ R.T
    if mode == "normal":
        nc = np.where((nc[:, 2:3] > 0), -nc, nc)             # face the viewer
        col = (np.stack([nc[:, 0], -nc[:, 1], -nc[:, 2]], 1) * 0.5 + 0.5)
    elif mode == "shaded":
        p = (v[tri] * b[:, :, None]).sum(1)
        view = p @ R.T + cam_from_world[:3, 3]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        lam = np.abs((nc * view).sum(1))
        shade = 0.15 + 0.85 * lam ** 1.2
        base = np.full((len(shade), 3), 0.85) if vertex_colors is None else \
            (np.asarray(vertex_colors, dtype=np.float64)[tri] * b[:, :, None]).sum(1)
        col = base * shade[:, None]
    else:
        raise ValueError(f"render mode {mode!r}: use 'shaded' or 'normal'")
    out[hit] = np.clip(col * 255 + 0.5, 0, 255).astype(np.uint8)
    return out


def render_points(points: np.ndarray, colors: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                  width: int, height: int, radius_px: int = 1, background: int = 255) -> np.ndarray:
    """[H, W, 3] uint8 splat render of points [N, 3] with colours [N, 3] in [0, 1] (nearest wins)."""
    out = np.full((height, width, 3), background, dtype=np.uint8)
    p = np.asarray(points, dtype=np.float64)
    pc = p @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    ok = pc[:, 2] > 1e-9
    uv = (pc[ok] @ K.T)[:, :2] / pc[ok, 2:3]
    col = np.clip(np.asarray(colors, dtype=np.float64)[ok] * 255 + 0.5, 0, 255).astype(np.uint8)
    z = pc[ok, 2]
    order = np.argsort(-z)                                     # far first, near overwrite
    u = np.floor(uv[order, 0]).astype(np.int64)
    w = np.floor(uv[order, 1]).astype(np.int64)
    col = col[order]
    for dy in range(-radius_px + 1, radius_px):
        for dx in range(-radius_px + 1, radius_px):
            uu, ww = u + dx, w + dy
            m = (uu >= 0) & (uu < width) & (ww >= 0) & (ww < height)
            out[ww[m], uu[m]] = col[m]
    return out


def icosphere(level: int = 3, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Subdivided icosahedron on a sphere (a test and preview primitive): (vertices [N, 3], faces
    [F, 3] wound counter-clockwise seen from outside); level k has 20 * 4**k faces."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
        ue, inv = np.unique(e, axis=0, return_inverse=True)
        mid = v[ue].mean(1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)
        v = np.concatenate([v, mid])
        a, b, c = f.T
        ab, bc, ca = m.T
        f = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])
    return v * radius, f
