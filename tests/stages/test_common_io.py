"""Shared helpers: artifact I/O round trips and byte-stable output (the cache relies on identical bytes),
atomic writes, the path-param rule, typed index readers, the held-out rule, PSNR, pixel rays, rigid poses."""
from __future__ import annotations

import hashlib
import time

import numpy as np

from stages.common.io import read_exr, read_ply, write_exr, write_ply


def test_exr_round_trip_and_identical_bytes_over_time(tmp_path):
    a = np.random.default_rng(0).random((7, 9)).astype(np.float32)
    write_exr(tmp_path / "a.exr", a)
    time.sleep(1.1)  # OpenImageIO would stamp a different DateTime
    write_exr(tmp_path / "b.exr", a)
    assert np.array_equal(read_exr(tmp_path / "a.exr"), a)
    h = [hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in ("a.exr", "b.exr")]
    assert h[0] == h[1]


def test_ply_round_trip(tmp_path):
    v = np.random.default_rng(1).random((10, 3))
    f = np.array([[0, 1, 2], [2, 3, 4]])
    write_ply(tmp_path / "m.ply", v, f, {"red": np.arange(10, dtype=np.uint8)})
    V, F, A = read_ply(tmp_path / "m.ply")
    assert np.abs(V - v).max() < 1e-6 and F.tolist() == f.tolist() and A["red"].tolist() == list(range(10))


def test_atomic_write_leaves_the_old_file_when_the_writer_fails(tmp_path):
    import pytest
    from runner.files import atomic_write
    p = tmp_path / "a.json"
    p.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as f:
            f.write("half of the new")
            raise RuntimeError("killed")
    assert p.read_text() == "old" and not list(tmp_path.glob("a.json*.tmp"))


def test_param_paths_one_rule(tmp_path):
    """Absolute as given; relative in the scene folder first, then the repository; never leaving them."""
    import pytest
    from runner.context import SceneInfo, StageContext, StageInputError, resolve_param_path
    scene, repo = tmp_path / "scene", tmp_path / "repo"
    for d in (scene, repo):
        (d / "models").mkdir(parents=True)
    (scene / "models/a.onnx").write_text("scene")
    (repo / "models/a.onnx").write_text("repo")
    (repo / "models/b.onnx").write_text("repo")
    (tmp_path / "outside.onnx").write_text("x")
    assert resolve_param_path("models/a.onnx", scene, repo).read_text() == "scene"
    assert resolve_param_path("models/b.onnx", scene, repo).read_text() == "repo"
    assert resolve_param_path(str(tmp_path / "outside.onnx"), scene, repo) is not None
    assert resolve_param_path("../outside.onnx", scene, repo) is None
    assert resolve_param_path("plane_sweep", scene, repo) is None
    ctx = StageContext("t", SceneInfo("t", scene), {}, {}, tmp_path, repo=repo)
    with pytest.raises(StageInputError, match="x.model: '../outside.onnx' points outside the scene folder"):
        ctx.param_path("../outside.onnx", "x.model")
    with pytest.raises(StageInputError, match="x.model: 'nope.onnx' not found"):
        ctx.param_path("nope.onnx", "x.model")


def test_typed_index_readers(tmp_path):
    import pytest
    from runner.context import StageInputError
    from stages.common.io import DepthSet, GtIndex, ImageSet, MaskSet, write_image_set, write_json
    write_image_set(tmp_path / "im", ["v0", "v1"], [np.zeros((4, 6, 3), np.uint8)] * 2)
    ims = ImageSet.read(tmp_path / "im")
    assert [(e.id, e.width, e.height) for e in ims.images] == [("v0", 6, 4), ("v1", 6, 4)]
    assert ims.path(ims.by_id()["v1"]) == tmp_path / "im/v1.png"
    (tmp_path / "m").mkdir()
    write_json(tmp_path / "m/index.json", {"schema": "mask_set", "masks": [{"id": "v0", "file": "v0.png",
               "width": 6, "height": 4}], "distractors": [{"id": "v0", "file": "v0.d.png", "width": 6, "height": 4}]})
    ms = MaskSet.read(tmp_path / "m")
    assert ms.files() == {"v0": tmp_path / "m/v0.png"} and ms.files(distractors=True) == {"v0": tmp_path / "m/v0.d.png"}
    (tmp_path / "d").mkdir()
    write_json(tmp_path / "d/index.json", {"schema": "depth_set", "frame": "unit", "depths": [
        {"id": "v0", "depth": "v0.exr", "confidence": "v0.c.exr", "width": 6, "height": 4, "coverage": 0.5}]})
    ds = DepthSet.read(tmp_path / "d")
    e = ds.depths[0]
    assert ds.depth_path(e).name == "v0.exr" and ds.confidence_path(e).name == "v0.c.exr" and e.fields["coverage"] == 0.5
    (tmp_path / "g").mkdir()
    write_json(tmp_path / "g/index.json", {"schema": "gt", "available": True, "mesh": "mesh.ply", "cameras": None,
                                           "depths": [{"id": "v0", "file": "v0.exr"}], "radius": 2.0, "center": [0, 0, 1]})
    gt = GtIndex.read(tmp_path / "g")
    assert gt.available and gt.depths == {"v0": "v0.exr"} and gt.masks == {} and gt.radius == 2.0
    with pytest.raises(StageInputError, match="not a depth_set index"):
        DepthSet.read(tmp_path / "g")
    with pytest.raises(StageInputError, match="image_set index missing"):
        ImageSet.read(tmp_path / "nothing")


def test_heldout_rule_and_psnr():
    from stages.common.evaluation import heldout_views, psnr
    assert heldout_views(20, 8) == [4, 12] and heldout_views(5, 0) == [] and heldout_views(1, 1) == []
    a = np.random.default_rng(0).random((8, 8))
    b = a + 0.1
    assert abs(psnr(a, b) - 20.0) < 1e-9                       # 10 log10(1 / 0.01)
    assert abs(psnr(a, b, data_range=2.0) - (20.0 + 10 * np.log10(4))) < 1e-9
    m = np.zeros((8, 8), bool)
    m[:2] = True
    c = b.copy()
    c[2:] = 0
    assert abs(psnr(a, c, m) - 20.0) < 1e-9 and psnr(a, a) == 100.0


def test_pixel_rays_and_backproject_agree():
    from stages.common.cameras import backproject, camera_rays, look_at, pixel_rays, project
    K = np.array([[50.0, 0, 16.5], [0, 55.0, 12.0], [0, 0, 1]])
    M = look_at(np.array([0.3, -2.0, 0.5]), np.zeros(3))
    rays = camera_rays(K, 32, 24)
    assert rays.shape == (32 * 24, 3) and np.allclose(rays[:, 2], 1)
    o, d = pixel_rays(K, M, 32, 24)
    depth = np.full((24, 32), 1.7)
    X = backproject(depth, K, M).reshape(-1, 3)
    assert np.allclose(np.cross(X - o, d), 0, atol=1e-12)      # the back-projected points lie on the rays
    uv, z = project(X, K, M)
    u, v = np.meshgrid(np.arange(32) + 0.5, np.arange(24) + 0.5)
    assert np.allclose(uv, np.stack([u.ravel(), v.ravel()], 1)) and np.allclose(z, 1.7)


def test_rigid_problem_names_what_is_wrong():
    from stages.common.cameras import look_at, rigid_problem
    M = look_at(np.array([0.0, -3.0, 1.0]), np.zeros(3))
    assert rigid_problem(M) is None
    bad = M.copy(); bad[0, 1] = np.nan
    assert "non-finite" in rigid_problem(bad)
    assert "4x4" in rigid_problem(M[:3])
    bad = M.copy(); bad[:3, :3] *= 1.2
    assert "not orthonormal" in rigid_problem(bad)
    bad = M.copy(); bad[3, 0] = 1.0
    assert "bottom row" in rigid_problem(bad)
