"""stages.common.render: exact rasterisation of simple geometry, z-buffer order, normal colours,
orbit views that frame the object, point splats."""
from __future__ import annotations

import numpy as np
import pytest

from stages.common.cameras import look_at, project
from stages.common.render import (icosphere, intrinsics, orbit_views, rasterize, render_normals,
                                  render_points, up_from_cameras)


def _front_camera(dist=4.0, size=64, fov=40.0):
    return intrinsics(size, size, fov), look_at(np.array([0.0, 0.0, -dist]), np.zeros(3), np.array([0.0, -1.0, 0.0]))


def test_triangle_coverage_depth_and_barycentrics_are_exact():
    K, M = _front_camera()
    # a fronto-parallel square at z = 0 (depth 4) split into two triangles
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    fid, bary, z = rasterize(v, f, K, M, 64, 64)
    uv, _ = project(v, K, M)
    lo, hi = uv.min(0), uv.max(0)
    cx = np.arange(64) + 0.5
    inside_x = (cx >= lo[0]) & (cx <= hi[0])
    inside_y = (cx >= lo[1]) & (cx <= hi[1])
    expect = inside_y[:, None] & inside_x[None, :]
    assert np.array_equal(fid >= 0, expect)
    assert np.allclose(z[expect], 4.0) and np.all(np.isinf(z[~expect]))
    # barycentrics reproduce the pixel's world position (perspective-correct)
    hit = np.nonzero(expect)
    P = (v[f[fid[hit]]] * bary[hit][:, :, None]).sum(1)
    uvp, _ = project(P, K, M)
    assert np.allclose(uvp, np.stack([hit[1] + 0.5, hit[0] + 0.5], 1), atol=1e-9)


def test_zbuffer_keeps_nearest_surface_and_sphere_silhouette():
    v, f = icosphere(4)
    K, M = _front_camera(dist=4.0, size=96)
    near_plane = np.array([[-3, -3, -2.0], [3, -3, -2.0], [3, 3, -2.0], [-3, 3, -2.0]])   # depth 2
    fid, _, z = rasterize(v, f, K, M, 96, 96)
    assert z[48, 48] == pytest.approx(3.0, abs=2e-3)          # front of the unit sphere
    area = (fid >= 0).sum()
    rad_px = K[0, 0] * np.tan(np.arcsin(1 / 4.0))              # silhouette radius of a sphere
    assert area == pytest.approx(np.pi * rad_px ** 2, rel=0.03)
    vv = np.concatenate([v, near_plane])
    ff = np.concatenate([f, [[len(v), len(v) + 1, len(v) + 2], [len(v), len(v) + 2, len(v) + 3]]])
    fid2, _, z2 = rasterize(vv, ff, K, M, 96, 96)
    assert np.all(fid2[z2 < np.inf] >= len(f)) and z2[48, 48] == pytest.approx(2.0)


def test_normal_mode_colours_and_shading():
    v, f = icosphere(4)
    K, M = _front_camera(dist=4.0, size=64)
    n = render_normals(v, f, K, M, 64, 64, mode="normal")
    assert np.abs(n[32, 32].astype(int) - [128, 128, 255]).max() <= 3   # facing the viewer
    assert n[32, 50, 0] > 200 > 60 > n[32, 14, 0]                   # x component flips side to side
    s = render_normals(v, f, K, M, 64, 64, mode="shaded", background=0)
    assert s[0, 0].tolist() == [0, 0, 0] and s[32, 32, 0] > s[32, 45, 0] > 0
    with pytest.raises(ValueError):
        render_normals(v, f, K, M, 8, 8, mode="bogus")


def test_orbit_views_frame_the_sphere_from_all_sides():
    center, r = np.array([1.0, 2.0, 3.0]), 0.5
    views = orbit_views(center, r, 4, width=80, height=60, up=np.array([0, 1.0, 0]))
    v, f = icosphere(3, r)
    for w in views:
        uv, z = project(center[None], w.K, w.cam_from_world)
        assert np.allclose(uv[0], [40, 30]) and z[0] > r
        fid, _, _ = rasterize(v + center, f, w.K, w.cam_from_world, w.width, w.height)
        rows, cols = np.nonzero(fid >= 0)
        assert rows.min() > 0 and rows.max() < 59 and cols.min() > 0 and cols.max() < 79
    centres = np.array([-w.cam_from_world[:3, :3].T @ w.cam_from_world[:3, 3] for w in views])
    assert np.linalg.norm(centres - centres.mean(0), axis=1).std() < 1e-9   # evenly around
    assert np.allclose(up_from_cameras([w.cam_from_world for w in views]) @ [0, 1, 0], 1, atol=0.1)


def test_render_points_lands_on_projected_pixel():
    K, M = _front_camera(size=32)
    P = np.array([[0.3, -0.2, 0.0], [0.375, -0.25, 1.0]])     # same ray from (0, 0, -4)
    col = np.array([[1.0, 0, 0], [0, 0, 1.0]])
    im = render_points(P, col, K, M, 32, 32, radius_px=1, background=0)
    uv, _ = project(P[:1], K, M)
    u, w = np.floor(uv[0]).astype(int)
    assert im[w, u].tolist() == [255, 0, 0]                    # the nearer point wins
    assert (im.sum(2) > 0).sum() == 1
