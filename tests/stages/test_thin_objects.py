"""The thin-part objects (CSG of exact SDF primitives): exact depth and masks, textured images, the
thin parts really thin, a watertight GT mesh close to the exact surface, and the safety claims the
sphere tracer relies on (part bounds, Lipschitz bounds, exactness near the surface)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.common.cameras import backproject
from stages.ingest.csg import NEAR, Box, Capsule, Capsules, CSGField, RoundCone, Sphere, Torus
from stages.ingest.csg_objects import build_csg_object
from stages.ingest.objects import THIN_OBJECTS
from stages.ingest.synthetic import render_synthetic


@pytest.fixture(scope="module", params=THIN_OBJECTS)
def scene(request):
    """4 views at 48 px, GT mesh at 192 cells per axis (the default 768 is in the slow test)."""
    return render_synthetic(request.param, views=4, resolution=48, seed=0, gt_resolution=192)


def test_masks_are_depth_and_images_are_textured(scene):
    assert np.array_equal(scene.masks, scene.depth > 0)
    assert scene.masks.any(axis=(1, 2)).all() and scene.masks.mean() < 0.5
    assert scene.images[scene.coverage == 0].max() == 0                  # black background
    lum = scene.images.astype(float).mean(-1)[scene.coverage == 1]
    assert lum.std() > 12, lum.std()                                       # photo texture, not flat paint
    assert 0.75 < scene.radius < 1.0


def test_depth_lies_on_the_exact_surface(scene):
    for i in range(len(scene.ids)):
        P = backproject(scene.depth[i], scene.K, scene.cam_from_world[i])[scene.masks[i]]
        assert np.abs(scene.sdf(P)).max() < 5e-6
        n = scene.normals[i][scene.masks[i]]
        assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
        assert np.median(scene.sdf(P + 2e-3 * n)) == pytest.approx(2e-3, rel=0.2)   # normals point outwards


def test_depth_is_the_first_hit(scene):
    M = scene.cam_from_world[0]
    c = -M[:3, :3].T @ M[:3, 3]
    P = backproject(scene.depth[0], scene.K, M)[scene.masks[0]]
    s = np.linspace(0, 1, 3000)[:-3]                                      # stop ~3e-3 before the hit
    Q = c + (P - c)[:, None, :] * s[None, :, None]
    assert scene.implicit(Q.reshape(-1, 3)).min() > 0


def test_thin_parts_are_at_most_2_percent_of_the_radius(scene):
    """At each thin part's medial point the exact SDF (the implicit f, exact there; the first-order
    sdf divides by a vanishing gradient on the medial axis) is -width/2, its medial radius, and the
    part ends within width/2 on both sides along ``across``."""
    fld = scene.field
    assert len(fld.obj.thin) >= 2
    for t in fld.obj.thin:
        p, a = np.array(t.point), np.array(t.across)
        assert t.width <= 0.02 * scene.radius, (t.name, t.width, scene.radius)
        assert scene.implicit(p[None])[0] == pytest.approx(-t.width / 2, abs=2e-4), t.name
        out = np.stack([p + (t.width / 2 + 1e-3) * a, p - (t.width / 2 + 1e-3) * a])
        assert (scene.implicit(out) > 0).all(), t.name


def _watertight(V: np.ndarray, F: np.ndarray) -> bool:
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = e[:, 0] * len(V) + e[:, 1]
    return len(np.unique(key)) == len(key) and bool(np.isin(e[:, 1] * len(V) + e[:, 0], key).all())


def test_gt_mesh_is_watertight_and_outward(scene):
    V, F = scene.vertices, scene.faces
    assert _watertight(V, F)
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    assert vol > 0
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    c = V[F].mean(1)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    big = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1) > 1e-6
    assert np.median(scene.sdf(c[big] + 2e-3 * n[big])) > 0             # face normals point outwards


@pytest.mark.slow
@pytest.mark.parametrize("obj", THIN_OBJECTS)
def test_gt_mesh_at_full_resolution_matches_the_exact_sdf(obj):
    """The default GT mesh (768 cells per axis): vertices within 1.5e-3 of the exact surface (the
    largest errors sit where parts meet at creases), 99.9 % within 5e-4, and exact surface points
    (rendered depth) within 1e-3 of the mesh."""
    import open3d as o3d
    sc = render_synthetic(obj, views=6, resolution=64, seed=1)
    d = np.abs(sc.sdf(sc.vertices))
    assert d.max() < 1.5e-3 and np.quantile(d, 0.999) < 5e-4, (d.max(), np.quantile(d, 0.999))
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(sc.vertices.astype(np.float32)), o3d.core.Tensor(sc.faces.astype(np.uint32)))
    P = np.concatenate([backproject(sc.depth[i], sc.K, sc.cam_from_world[i])[sc.masks[i]] for i in range(6)])
    dist = rs.compute_distance(o3d.core.Tensor(P.astype(np.float32))).numpy()
    assert dist.max() < 1e-3, dist.max()
    assert _watertight(sc.vertices, sc.faces)


# -- the CSG machinery ---------------------------------------------------------------------------
def _grad_norm(f, P, h=1e-5):
    g = torch.stack([f(P + h * e) - f(P - h * e) for e in torch.eye(3, dtype=P.dtype)], 1) / (2 * h)
    return g.norm(dim=1)


def test_primitives_are_exact_distances():
    """Exact SDFs have |grad f| = 1 and p - f(p) grad f(p) lands on the surface; a round cone with
    equal radii is a capsule; Capsules is the min of its capsules."""
    rng = np.random.default_rng(0)
    P = torch.from_numpy(rng.uniform(-0.6, 0.6, (4000, 3)))
    prims = [Sphere((0.1, 0, 0), 0.2), Capsule((0, 0, -0.2), (0.1, 0.2, 0.3), 0.05),
             RoundCone((0, 0, -0.2), (0.1, 0.2, 0.3), 0.12, 0.02), RoundCone((0.2, 0, 0), (-0.1, 0, 0.2), 0.01, 0.1),
             Box((0, 0.1, 0), (0.2, 0.1, 0.3), 0.03), Torus((0, 0, 0.1), 0.3, 0.05, (0.3, 0.1, 1.0))]
    h = 1e-5
    for p in prims:
        g = torch.stack([p(P + h * e) - p(P - h * e) for e in torch.eye(3, dtype=P.dtype)], 1) / (2 * h)
        name = type(p).__name__
        assert np.quantile(np.abs(g.norm(dim=1).numpy() - 1), 0.99) < 1e-4, name
        Q = P - p(P)[:, None] * g
        assert np.quantile(np.abs(p(Q).numpy()), 0.99) < 1e-6, name
    a, b = (0.0, 0.0, -0.2), (0.1, 0.2, 0.3)
    assert torch.allclose(RoundCone(a, b, 0.05, 0.05)(P), Capsule(a, b, 0.05)(P), atol=1e-12)
    caps = [Capsule(a, b, 0.05), Capsule((0.3, 0, 0), (0.3, 0.4, 0), 0.01)]
    batch = Capsules([(a, b), ((0.3, 0, 0), (0.3, 0.4, 0))], [0.05, 0.01])
    assert torch.allclose(batch(P), torch.minimum(caps[0](P), caps[1](P)), atol=1e-8)   # expanded form
    assert torch.allclose(batch(P.float()), torch.minimum(caps[0](P), caps[1](P)).float(), atol=2e-6)


@pytest.mark.parametrize("obj", THIN_OBJECTS)
def test_part_bounds_lipschitz_and_exactness(obj):
    """What sphere tracing relies on: every part's f >= |x - centre| - radius, its slope stays below
    its lipschitz bound, and the field is the exact union below NEAR and a lower bound above."""
    o = build_csg_object(obj, 0)
    fld = CSGField(o)
    rng = np.random.default_rng(1)
    X = torch.from_numpy(rng.uniform(-1, 1, (6000, 3)))
    Y = X + torch.from_numpy(rng.normal(0, 0.01, X.shape))
    for part in o.parts:
        fx, fy = part(X), part(Y)
        assert (fx >= (X - torch.from_numpy(part.center)).norm(dim=1) - part.radius - 1e-12).all()
        assert ((fx - fy).abs() <= part.lipschitz * (X - Y).norm(dim=1) + 1e-12).all()
        lo, hi = part.box()
        inside = X[fx <= 0].numpy()
        assert ((inside >= lo) & (inside <= hi)).all()
    assert np.abs(np.array([c for p in o.parts for c in p.box()])).max() < fld.cube
    full = torch.stack([p(X) for p in o.parts], 1).min(1).values
    f = fld.f(X)
    assert (f <= full + 1e-12).all()
    near = full < NEAR
    assert near.sum() > 100 and torch.equal(f[near], full[near])
