"""The built-in renderer: exact depth/masks/normals, GT mesh, determinism, distractor variant."""
from __future__ import annotations

import numpy as np
import pytest

from stages.common.cameras import backproject, project
from stages.ingest.objects import OBJECTS
from stages.ingest.synthetic import render_synthetic


@pytest.fixture(scope="module")
def vase():
    return render_synthetic("vase", views=10, resolution=64, seed=3)


def test_shapes_and_mask_is_depth(vase):
    n = 10
    assert vase.images.shape == (n, 64, 64, 3) and vase.images.dtype == np.uint8
    assert vase.depth.shape == (n, 64, 64) and vase.depth.dtype == np.float32
    assert vase.cam_from_world.shape == (n, 4, 4) and vase.ids == [f"view_{i:03d}" for i in range(n)]
    assert np.array_equal(vase.masks, vase.depth > 0)
    assert 0.1 < vase.masks.mean() < 0.7
    # black background: pixels with no object sub-sample are exactly black
    assert vase.images[vase.coverage == 0].max() == 0
    # K: principal point at the image centre, pixel centres at +0.5
    assert np.allclose(vase.K[:2, 2], [32, 32])


def test_depth_lies_on_the_implicit_surface(vase):
    for i in range(3):
        P = backproject(vase.depth[i], vase.K, vase.cam_from_world[i])[vase.masks[i]]
        f = vase.implicit(P)
        assert np.abs(f).max() < 2e-5, np.abs(f).max()
        assert np.abs(vase.sdf(P)).max() < 2e-5
    # a point just outside along the normal has sdf ~ +eps
    P = backproject(vase.depth[0], vase.K, vase.cam_from_world[0])[vase.masks[0]]
    N = vase.normals[0][vase.masks[0]]
    assert np.allclose(np.linalg.norm(N, axis=1), 1, atol=1e-4)
    s = vase.sdf(P + 2e-3 * N)
    assert np.median(s) == pytest.approx(2e-3, rel=0.1)


def _bilinear(img: np.ndarray, uv: np.ndarray):
    """Bilinear sample of [H, W] at continuous pixel coords (centres at +0.5): (values, corners)."""
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    a, b = x - x0, y - y0
    c = np.stack([img[y0, x0], img[y0, x0 + 1], img[y0 + 1, x0], img[y0 + 1, x0 + 1]], 1)
    return (1 - a) * (1 - b) * c[:, 0] + a * (1 - b) * c[:, 1] + (1 - a) * b * c[:, 2] + a * b * c[:, 3], c


def test_depth_is_the_first_hit(vase):
    """Dense samples from the camera to the hit point are all outside the object (f > 0)."""
    rng = np.random.default_rng(0)
    M = vase.cam_from_world[1]
    c = -M[:3, :3].T @ M[:3, 3]
    P = backproject(vase.depth[1], vase.K, M)[vase.masks[1]]
    P = P[rng.choice(len(P), 300, replace=False)]
    s = np.linspace(0, 1, 2000)[:-3]                       # stop ~4e-3 before the hit
    Q = c + (P - c)[:, None, :] * s[None, :, None]
    assert vase.implicit(Q.reshape(-1, 3)).min() > 0


def test_cross_view_reprojection(vase):
    """A pixel of view i back-projected and projected into view j lands on j's surface point; the
    test is sensitive to half a pixel (it catches a pixel-centre or pose-convention error)."""
    C = np.array([-M[:3, :3].T @ M[:3, 3] for M in vase.cam_from_world])
    h = vase.depth.shape[1]
    for i in range(2):
        j = int(np.argsort(np.linalg.norm(C - C[i], axis=1))[1])        # nearest other camera
        P = backproject(vase.depth[i], vase.K, vase.cam_from_world[i])[vase.masks[i]]
        uv, z = project(P, vase.K, vase.cam_from_world[j])
        errs = []
        for shift in (0.0, 0.5):
            q = uv + shift
            ok = (q > 1).all(1) & (q < h - 1).all(1)
            dj, corners = _bilinear(vase.depth[j], q[ok])
            smooth = (corners > 0).all(1) & (np.ptp(corners, axis=1) < 0.05)
            e = np.abs(dj - z[ok])[smooth]
            errs.append(np.median(e[e < 0.02]))                          # occluded points are far off
            if shift == 0:
                assert (e < 0.02).sum() > 200
        assert errs[0] < 1.5e-3 and errs[1] > 2 * errs[0], errs


def test_mesh_is_closed_and_matches_surface(vase):
    V, F = vase.vertices, vase.faces
    assert np.abs(vase.implicit(V)).max() < 1e-5
    cent = V[F].mean(1)
    assert np.abs(vase.sdf(cent)).max() < 1e-4     # flat triangles vs the curved patch
    # watertight: every undirected edge is used exactly twice, with opposite orientation
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = e[:, 0] * len(V) + e[:, 1]
    rev = e[:, 1] * len(V) + e[:, 0]
    assert len(np.unique(key)) == len(key)
    assert np.isin(rev, key).all()
    # outward orientation: positive volume
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    assert vol > 0
    assert vase.radius == pytest.approx(np.linalg.norm(V - vase.center, axis=1).max())
    assert 0.8 < vase.radius < 1.2


def test_determinism_and_seed():
    a = render_synthetic("column", views=2, resolution=32, seed=1)
    b = render_synthetic("column", views=2, resolution=32, seed=1)
    c = render_synthetic("column", views=2, resolution=32, seed=2)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.depth, b.depth)
    assert not np.array_equal(a.cam_from_world, c.cam_from_world)


def test_distractor_variant_differs_only_where_masks_say():
    clean = render_synthetic("vase", views=3, resolution=64, seed=5)
    dirty = render_synthetic("vase", views=3, resolution=64, seed=5, distractors=True, background="sky")
    assert np.array_equal(clean.depth, dirty.depth)
    assert dirty.distractor_masks.any(axis=(1, 2)).all()                  # clutter in every view
    assert not clean.distractor_masks.any()
    changed = (clean.images != dirty.images).any(-1)
    allowed = (dirty.distractor_alpha > 0) | (clean.coverage < 1)
    assert not (changed & ~allowed).any()
    assert changed[dirty.distractor_masks].mean() > 0.9
    # distractors partly occlude the object in at least one view, and differ from view to view
    assert (dirty.distractor_masks & clean.masks).any()
    assert not np.array_equal(dirty.distractor_masks[0], dirty.distractor_masks[1])
    # the sky is not black
    assert dirty.images[clean.coverage == 0].mean() > 60


@pytest.mark.parametrize("obj", OBJECTS)
def test_every_object_renders(obj):
    sc = render_synthetic(obj, views=2, resolution=32, seed=0)
    assert sc.masks.any(axis=(1, 2)).all()
    assert 0.7 < sc.radius < 1.25
    assert np.abs(sc.implicit(sc.vertices[::97])).max() < 1e-5


@pytest.fixture(scope="module")
def room():
    return render_synthetic("vase", views=4, resolution=64, seed=0, background="room")


def test_room_background_has_no_black_and_keeps_the_object_gt(room):
    black = render_synthetic("vase", views=4, resolution=64, seed=0)
    assert (room.images.max(-1) > 25).all()                               # the room behind every pixel
    assert np.array_equal(room.depth, black.depth) and np.array_equal(room.masks, black.masks)
    assert np.array_equal(room.normals, black.normals) and np.array_equal(room.coverage, black.coverage)
    full = room.coverage == 1                                             # object pixels are unchanged
    assert np.array_equal(room.images[full], black.images[full])
    assert room.table_z == pytest.approx(room.vertices[:, 2].min()) and black.table_z is None
    assert black.eval_sphere is None and room.eval_sphere[1] == room.radius


def test_room_table_top_is_where_expected(room):
    import torch
    from stages.common.cameras import pixel_rays
    from stages.ingest.room import TABLE_RADIUS, Room
    rm = Room(room.table_z, 0)
    for k in range(len(room.ids)):
        o, d = pixel_rays(room.K, room.cam_from_world[k], 64, 64)
        t, n, alb = rm.hit(torch.from_numpy(o).float(), torch.from_numpy(d).float())
        t = t.numpy()
        tp = (room.table_z - o[:, 2]) / d[:, 2]                           # the analytic plane z = table_z
        P = o + tp[:, None] * d
        on_top = (tp > 0) & ((P[:, :2] ** 2).sum(1) < (TABLE_RADIUS - 0.01) ** 2)
        assert on_top.mean() > 0.1                                        # the table fills part of the view
        assert np.allclose(t[on_top], tp[on_top], rtol=1e-4)
        assert np.allclose(n.numpy()[on_top], [0, 0, 1])
        bg = (room.coverage[k] == 0).ravel() & on_top                     # wood: red > green > blue
        rgb = room.images[k].reshape(-1, 3)[bg].astype(float).mean(0)
        assert rgb[0] > rgb[1] > rgb[2]
        assert np.isfinite(t).all() and (t > 0).all()                     # every ray meets the room


def test_room_gt_mesh_is_object_plus_table_top_in_the_sphere(room):
    V, F = room.gt_mesh()
    c, r = room.eval_sphere
    z0 = room.table_z
    tri = V[F]
    flat = (np.abs(tri[:, :, 2] - z0) < 1e-9).all(1)
    nz = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    assert (nz[flat] > 0).all()                      # only the disc lies on the table; the object's bottom is gone
    disc = tri[flat]
    edges = np.linalg.norm(disc - np.roll(disc, 1, axis=1), axis=2)
    assert edges.max() <= 0.005 * r * (1 + 1e-9)
    cent = disc.mean(1)
    assert (room.implicit(cent + [0, 0, 1e-4 * r]) >= 0).all()           # none under the object
    assert (np.linalg.norm(disc - c, axis=2).min(1) <= r).all()          # clipped to the sphere
    # every table-top point inside the sphere and clear of the object is covered by the disc
    rng = np.random.default_rng(0)
    rho = np.sqrt(r * r - (z0 - c[2]) ** 2)
    q = np.c_[c[:2] + rng.uniform(-rho, rho, (4000, 2)), np.full(4000, z0)]
    q = q[(np.linalg.norm(q - c, axis=1) < r) & (room.sdf(q + [0, 0, 1e-3]) > 0.01)]
    assert len(q) > 500
    from scipy.spatial import cKDTree
    assert cKDTree(cent).query(q)[0].max() < 0.005 * r
    # the object part: every object face off the table is kept
    Vo, Fo = room.vertices, room.faces
    n_bottom = ((np.abs(Vo[Fo][:, :, 2] - z0) < 1e-9).all(1)).sum()
    assert n_bottom > 0 and len(F) - len(disc) == len(Fo) - n_bottom


def test_room_needs_cameras_above_the_table():
    with pytest.raises(ValueError, match="table top"):
        render_synthetic("vase", views=3, resolution=32, seed=0, background="room", sphere=True)
