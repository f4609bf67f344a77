"""mesh stage: an analytic sphere SDF through extraction, cleanup and world_from_unit."""
from __future__ import annotations

import numpy as np
import torch

from runner.context import StageContext
from stages.common.cameras import Camera, look_at, write_camera_set
from stages.common.io import read_index, read_ply, write_json, write_mask

from stages.mesh import Params, run
from stages.mesh.cleanup import cull_by_masks, cull_unseen
from stages.mesh.extract import sparse_marching_cubes

A = np.array([[0.0, -2.0, 0, 1.0], [2.0, 0, 0, -0.5], [0, 0, 2.0, 0.25], [0, 0, 0, 1]])  # rotate + scale 2


class SphereSDF(torch.nn.Module):
    def __init__(self, r: float, c: tuple[float, float, float]):
        super().__init__()
        self.r = r
        self.register_buffer("c", torch.tensor(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x - self.c, dim=-1) - self.r


def _model(tmp, r=0.5, c=(0.1, 0.0, -0.05), extra=None):
    d = tmp / "model"; d.mkdir(parents=True)
    torch.jit.script(SphereSDF(r, c)).save(str(d / "sdf.pt"))
    write_json(d / "index.json", {"schema": "sdf_model", "weights": "sdf.pt", "sdf_function": "sdf.pt",
                                  "config": {}, "world_from_unit": A.tolist(), **(extra or {})})
    cams = [Camera(f"v{i}", 32, 32, np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]),
                   look_at(np.array([3.0 * np.cos(i), 3.0 * np.sin(i), 0.5]), A[:3, 3])) for i in range(3)]
    write_camera_set(tmp / "cameras", cams, A)
    return d


def test_sphere_radius_in_world_units(tmp_path):
    model = _model(tmp_path)
    ctx = StageContext.for_test(tmp_path, inputs={"model": model, "cameras": tmp_path / "cameras", "masks": None},
                                outputs=["mesh", "figures"])
    run(ctx, Params(resolution=64, coarse_resolution=16, chunk=4))
    from data_schemas.payload import check_artifact
    check_artifact(ctx.output("mesh"), "mesh", "mesh.mesh")
    check_artifact(ctx.output("figures"), "figures", "mesh.figures")
    idx = read_index(ctx.output("mesh"))
    v, f, _ = read_ply(ctx.output("mesh") / idx["file"])
    assert idx["frame"] == "world" and idx["faces"] == len(f) and idx["vertices"] == len(v)
    assert idx["components"] == 1 and idx["watertight"], idx
    centre_w = A[:3, :3] @ np.array([0.1, 0.0, -0.05]) + A[:3, 3]
    rad = np.linalg.norm(v - centre_w, axis=1)
    assert abs(rad.mean() - 1.0) < 5e-3 and rad.std() < 5e-3, (rad.mean(), rad.std())
    assert idx["signed_volume"] > 0  # outward normals
    assert abs(idx["signed_volume"] - 4 / 3 * np.pi) < 0.05
    assert idx["extraction"]["evaluated_points"] < idx["extraction"]["dense_points"]
    assert read_index(ctx.output("figures"))["figures"][0]["file"] == "mesh_normals.png"


def test_chunked_equals_single_chunk_and_cleanup_options(tmp_path):
    f = lambda x: np.linalg.norm(x, axis=1) - 0.6
    v1, f1, _ = sparse_marching_cubes(f, 48, 12, 1.0, chunk=12)
    v2, f2, s2 = sparse_marching_cubes(f, 48, 12, 1.0, chunk=3)
    assert s2["chunks"] > 1 and len(f1) == len(f2) and len(v1) == len(v2)
    assert np.allclose(np.sort(v1, 0), np.sort(v2, 0), atol=1e-6)
    # two spheres: keep_largest drops the small one; decimation meets the face budget
    model = _model(tmp_path)
    from stages.mesh import make_mesh
    import stages.mesh as M
    two = lambda x: np.minimum(np.linalg.norm(x, axis=1) - 0.5, np.linalg.norm(x - np.array([0.8, 0, 0]), axis=1) - 0.1)
    orig = M.load_sdf
    M.load_sdf = lambda *a, **k: two
    try:
        idx = make_mesh(model, tmp_path / "cameras", None, tmp_path / "m", tmp_path / "fg",
                        Params(resolution=64, coarse_resolution=16, keep_largest=True, target_faces=2000))
    finally:
        M.load_sdf = orig
    assert idx["components"] == 1 and idx["faces"] <= 2000


def test_mask_culling_removes_faces_outside_masks():
    v = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.6, 0.6, 0], [0.7, 0.6, 0], [0.6, 0.7, 0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    K = np.array([[20.0, 0, 16], [0, 20.0, 16], [0, 0, 1]])
    M = look_at(np.array([0, 0, 3.0]), np.zeros(3), up=np.array([0, 1.0, 0]))
    m = np.zeros((32, 32), np.uint8); m[12:20, 12:20] = 255
    v2, f2, n = cull_by_masks(v, f, [("a", K, M, 32, 32)], {"a": m}, dilate=0)
    assert n == 1 and len(f2) == 1 and np.allclose(v2[f2[0]].mean(0), v[f[0]].mean(0))


def test_mask_culling_by_a_vote_of_views_keeps_what_one_mask_loses():
    """Three views with the same camera: triangle 0 lies inside every mask, triangle 1 outside one
    mask only (a thin part that view's mask lost), triangle 2 outside all three (a web across a gap).
    A vote of two views drops only the web; the one-view rule drops the thin part too."""
    v = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.6, 0.6, 0], [0.7, 0.6, 0], [0.6, 0.7, 0],
                  [-0.6, -0.6, 0], [-0.5, -0.6, 0], [-0.6, -0.5, 0]])
    f = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    K = np.array([[20.0, 0, 16], [0, 20.0, 16], [0, 0, 1]])
    M = look_at(np.array([0, 0, 3.0]), np.zeros(3), up=np.array([0, 1.0, 0]))
    full = np.zeros((32, 32), np.uint8); full[12:20, 12:20] = 255
    uv = (v[3:6] @ M[:3, :3].T + M[:3, 3]) @ K.T
    u, w = np.floor(uv[:, :2] / uv[:, 2:]).astype(int).T
    full[w.min() - 1:w.max() + 2, u.min() - 1:u.max() + 2] = 255       # the thin part, in the masks
    lost = full.copy(); lost[w.min() - 1:w.max() + 2, u.min() - 1:u.max() + 2] = 0
    cams = [(c, K, M, 32, 32) for c in "abc"]
    masks = {"a": full, "b": full, "c": lost}
    v2, f2, n = cull_by_masks(v, f, cams, masks, dilate=0, min_views=2)
    assert n == 1 and sorted(np.round(v2[f2].mean(1)[:, 0], 3)) == sorted(np.round(v[f[:2]].mean(1)[:, 0], 3))
    _, f1, n1 = cull_by_masks(v, f, cams, masks, dilate=0, min_views=1)
    assert n1 == 2 and len(f1) == 1


def test_a_distractor_is_no_evidence_of_background_for_the_cull(tmp_path):
    """Where a distractor hides the object, the mask says background; the cull reads it as object."""
    from stages.mesh import silhouettes
    fg = np.zeros((16, 16), bool); fg[4:12, 4:8] = True
    dist = np.zeros((16, 16), bool); dist[4:12, 8:12] = True              # in front of the object's right half
    write_mask(tmp_path / "a.png", fg); write_mask(tmp_path / "a.distractors.png", dist)
    write_json(tmp_path / "index.json", {"schema": "mask_set", "foreground_value": 255,
                                         "masks": [{"id": "a", "file": "a.png", "width": 16, "height": 16}],
                                         "distractors": [{"id": "a", "file": "a.distractors.png", "width": 16, "height": 16}]})
    m = silhouettes(tmp_path)["a"]
    assert (m[4:12, 4:12] > 127).all() and int((m > 127).sum()) == 64


def test_mask_culling_auto_follows_the_sdf_stage_background(tmp_path):
    """A ball and a small web beside it that every mask sees as background: auto drops the web for an
    object fit against its masks (constant background), keeps it where the sdf stage modelled a
    background (nerf), and 'off' keeps it too."""
    from stages.mesh import make_mesh
    import stages.mesh as M
    two = lambda x: np.minimum(np.linalg.norm(x, axis=1) - 0.5, np.linalg.norm(x - np.array([0.8, 0, 0]), axis=1) - 0.1)
    orig, out = M.load_sdf, {}
    M.load_sdf = lambda *a, **k: two
    try:
        for bg, mode in (("constant", "auto"), ("nerf", "auto"), ("constant", "off")):
            root = tmp_path / f"{bg}_{mode}"
            model = _model(root, extra={"config": {"params": {"background": bg}}})
            k = np.arange(12) + 0.5
            el, az = np.arcsin(1 - 2 * k / 12), np.pi * (1 + 5 ** 0.5) * k
            dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
            K = np.array([[40.0, 0, 32], [0, 40.0, 32], [0, 0, 1]])
            cams = [Camera(f"v{i}", 64, 64, K, look_at(A[:3, 3] + 8.0 * d, A[:3, 3])) for i, d in enumerate(dirs)]
            write_camera_set(root / "cameras", cams, A)
            (root / "masks").mkdir()
            for c in cams:                              # the big ball's silhouette (world radius 1.0, 5 % margin) about A's origin
                u, w = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
                d = np.stack([(u - 32) / 40, (w - 32) / 40, np.ones_like(u)], -1) @ c.cam_from_world[:3, :3]
                d /= np.linalg.norm(d, axis=-1, keepdims=True)
                o = c.center - A[:3, 3]
                b = d @ o
                write_mask(root / "masks" / f"{c.id}.png", b * b - (o @ o - 1.05 ** 2) > 0)
            write_json(root / "masks" / "index.json", {"schema": "mask_set", "foreground_value": 255, "masks": [
                {"id": c.id, "file": f"{c.id}.png", "width": 64, "height": 64} for c in cams]})
            idx = make_mesh(model, root / "cameras", root / "masks", root / "m", root / "fg",
                            Params(resolution=64, coarse_resolution=16, cull_masks=mode))
            out[(bg, mode)] = (idx["components"], idx["extraction"]["culled_faces"])
    finally:
        M.load_sdf = orig
    assert out[("constant", "auto")][0] == 1 and out[("constant", "auto")][1] > 0
    assert out[("nerf", "auto")] == (2, 0) and out[("constant", "off")] == (2, 0)


def test_visibility_culling_drops_what_no_camera_sees():
    """A triangle in view stays; one hidden behind it and one outside the frustum go."""
    near = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0, 0.5, 0]])
    v = np.concatenate([near, near * 0.5 + [0, 0, -1.0], near * 0.1 + [5.0, 0, 0]])
    f = np.arange(9).reshape(3, 3)
    K = np.array([[20.0, 0, 16], [0, 20.0, 16], [0, 0, 1]])
    M = look_at(np.array([0, 0, 3.0]), np.zeros(3), up=np.array([0, 1.0, 0]))
    v2, f2, n = cull_unseen(v, f, [("a", K, M, 32, 32)])
    assert n == 2 and len(f2) == 1 and np.allclose(v2[f2[0]], near)


def test_cull_unseen_auto_follows_the_sdf_stage_background(tmp_path):
    """A ball with a cavity: no camera sees the cavity's wall. auto culls it when the sdf stage
    modelled a background (nerf), keeps everything for a masked object (constant)."""
    from stages.mesh import make_mesh
    import stages.mesh as M
    shell = lambda x: np.maximum(np.linalg.norm(x, axis=1) - 0.7, 0.4 - np.linalg.norm(x, axis=1))
    orig = M.load_sdf
    M.load_sdf = lambda *a, **k: shell
    out = {}
    try:
        for bg in ("constant", "nerf"):
            model = _model(tmp_path / bg, extra={"config": {"params": {"background": bg}}})
            k = np.arange(16) + 0.5                                  # 16 wide cameras all around (Fibonacci)
            el, az = np.arcsin(1 - 2 * k / 16), np.pi * (1 + 5 ** 0.5) * k
            dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
            K = np.array([[24.0, 0, 32], [0, 24.0, 32], [0, 0, 1]])
            write_camera_set(tmp_path / bg / "cameras", [Camera(f"v{i}", 64, 64, K, look_at(A[:3, 3] + 4.0 * d, A[:3, 3]))
                                                         for i, d in enumerate(dirs)], A)
            make_mesh(model, tmp_path / bg / "cameras", None, tmp_path / bg / "m", tmp_path / bg / "fg",
                      Params(resolution=64, coarse_resolution=16))
            v, f, _ = read_ply(tmp_path / bg / "m" / "mesh.ply")
            r = np.linalg.norm((v - A[:3, 3]) @ np.linalg.inv(A[:3, :3]).T, axis=1)[f].mean(1)
            out[bg] = (int((r < 0.55).sum()), int((r > 0.55).sum()), read_index(tmp_path / bg / "m"))
    finally:
        M.load_sdf = orig
    (inner_c, outer_c, ic), (inner_n, outer_n, inn) = out["constant"], out["nerf"]
    assert inner_c > 1000 and ic["extraction"]["unseen_faces"] == 0
    assert inner_n == 0 and outer_n > 0.98 * outer_c and inn["extraction"]["unseen_faces"] >= inner_c


def test_open_at_bound_drops_the_sphere_cap_under_a_plane(tmp_path):
    """A table top (f = z, inside below) clipped by the sphere gets a hemispherical cap; open_at_bound
    removes exactly that cap (an open disc of radius ~bound stays) and leaves an object inside the
    sphere untouched."""
    from stages.mesh import make_mesh
    import stages.mesh as M
    model = _model(tmp_path)
    orig = M.load_sdf

    def mesh(fn, name, **kw):
        M.load_sdf = lambda *a, **k: fn
        try:
            make_mesh(model, tmp_path / "cameras", None, tmp_path / name, tmp_path / f"{name}_fig",
                      Params(resolution=64, coarse_resolution=16, **kw))
        finally:
            M.load_sdf = orig
        v, f, _ = read_ply(tmp_path / name / "mesh.ply")
        vu = (v - A[:3, 3]) @ np.linalg.inv(A[:3, :3]).T          # back to the unit frame
        return vu, f, read_index(tmp_path / name)

    plane = lambda x: x[:, 2] - 0.1
    vc, fc, ic = mesh(plane, "closed", open_at_bound=False)
    vo, fo, io = mesh(plane, "open")
    assert ic["watertight"] and ic["extraction"]["bound_cap_faces"] == 0
    assert not io["watertight"] and io["boundary_edges"] > 0
    assert io["extraction"]["bound_cap_faces"] > 0.5 * io["faces"]           # the cap is bigger than the disc
    assert np.abs(vo[:, 2] - 0.1).max() < 0.05                               # what is left is the table top
    rim = np.linalg.norm(vo[:, :2], axis=1).max()
    assert 0.9 < rim <= 1.0                                                  # ... out to the sphere
    ball = lambda x: np.linalg.norm(x, axis=1) - 0.7
    vb, fb, ib = mesh(ball, "ball")
    assert ib["extraction"]["bound_cap_faces"] == 0 and ib["watertight"]


def test_weld_merges_close_vertices_and_drops_degenerate_faces():
    from stages.common.meshlab import weld
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1 + 1e-7, 0, 0], [1, 1, 0], [0, 1 + 1e-7, 0], [0.5, 0.5, 1e-8]])
    f = np.array([[0, 1, 2], [3, 4, 5], [1, 3, 6]])              # two triangles sharing an edge; one sliver
    v2, f2 = weld(v, f, tol=1e-5)
    assert len(v2) == 5 and len(f2) == 2
    assert np.allclose(v2[f2[1]], [[1, 0, 0], [1, 1, 0], [0, 1, 0]], atol=1e-6)   # order kept
