"""Rendering any triangle mesh with the built-in renderer (``mesh:`` scenes): normalisation, up axis,
exact depth on the mesh, the mesh's own texture or photo tiles, and the ingest stage's checks."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from runner.context import StageContext, StageInputError
from stages.common.cameras import backproject
from stages.common.io import read_index, read_ply, read_rgb, write_ply
from stages.common.render import icosphere
from stages.ingest import Params, run, synthetic_cameras
from stages.ingest.meshfile import load_mesh
from stages.ingest.mesh_field import MESH_RADIUS
from stages.ingest.synthetic import render_synthetic


def _box(half=(0.2, 0.6, 0.3)) -> tuple[np.ndarray, np.ndarray]:
    """A closed box, faces wound outwards, subdivided so it has enough vertices."""
    V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def _write_textured_obj(folder: Path, colour=(200, 30, 30)) -> Path:
    """An icosphere OBJ with per-corner texture coordinates, a material and a one-colour texture."""
    V, F = icosphere(2, 0.5)
    uv = np.stack([0.5 + 0.5 * np.arctan2(V[:, 1], V[:, 0]) / np.pi, 0.5 + V[:, 2]], 1)
    img = np.zeros((16, 16, 3), np.uint8)
    img[:] = colour
    cv2.imwrite(str(folder / "tex.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    (folder / "ball.mtl").write_text("newmtl m\nmap_Kd tex.png\n")
    lines = ["mtllib ball.mtl"] + [f"v {x} {y} {z}" for x, y, z in V] + [f"vt {u} {v}" for u, v in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    (folder / "ball.obj").write_text("\n".join(lines) + "\n")
    return folder / "ball.obj"


def test_mesh_render_is_exact_and_normalised(tmp_path):
    V, F = _box()
    write_ply(tmp_path / "box.ply", V, F)
    sc = render_synthetic("box", views=4, resolution=48, seed=0, mesh=load_mesh(tmp_path / "box.ply", "mesh"), up="y")
    assert np.array_equal(sc.masks, sc.depth > 0) and sc.masks.any(axis=(1, 2)).all()
    # normalised: bounding-box centre at the origin, bounding radius MESH_RADIUS, file y (long side) -> world z
    ext = sc.vertices.max(0) - sc.vertices.min(0)
    assert np.allclose(sc.vertices.mean(0), 0, atol=1e-9) and sc.radius == pytest.approx(MESH_RADIUS)
    assert ext[2] == pytest.approx(2 * ext[1]) and ext[2] == pytest.approx(3 * ext[0])
    for i in range(4):
        P = backproject(sc.depth[i], sc.K, sc.cam_from_world[i])[sc.masks[i]]
        assert np.abs(sc.sdf(P)).max() < 1e-5                              # on the mesh
        n = sc.normals[i][sc.masks[i]]
        assert np.median(sc.sdf(P + 3e-3 * n)) > 1.5e-3                   # outwards (smooth across the edges)
    lum = sc.images.astype(float).mean(-1)[sc.coverage == 1]
    assert lum.std() > 12                                                  # photo tiles on an untextured mesh
    # the same cameras as the renderer's other scenes, and as synthetic_cameras says
    cams = synthetic_cameras({"mesh": "box.ply", "views": 4, "resolution": 48, "seed": 0})
    assert [c.id for c in cams] == sc.ids and np.allclose(cams[2].cam_from_world, sc.cam_from_world[2])
    assert np.allclose(cams[0].K, sc.K)


def test_textured_obj_uses_its_own_texture(tmp_path):
    obj = _write_textured_obj(tmp_path)
    m = load_mesh(obj, "mesh")
    assert m.texture == tmp_path / "tex.png" and m.face_texcoords.shape == m.faces.shape
    sc = render_synthetic("ball", views=3, resolution=48, seed=0, mesh=m, up="z")
    rgb = sc.images[sc.coverage == 1].astype(float)
    # the red texture (albedo floor 0.12 keeps green at ~half of red in sRGB), shaded
    assert ((rgb[:, 0] > 1.5 * rgb[:, 1]) & (np.abs(rgb[:, 1] - rgb[:, 2]) < 3)).mean() > 0.95
    assert rgb[:, 0].std() > 5                                             # Lambert shading varies
    P = backproject(sc.depth[0], sc.K, sc.cam_from_world[0])[sc.masks[0]]
    n = sc.normals[0][sc.masks[0]]
    assert np.median(sc.sdf(P + 3e-3 * n)) == pytest.approx(3e-3, rel=0.05)   # outward normals


def test_mesh_scene_through_the_ingest_stage(tmp_path):
    scene = tmp_path / "scene"
    scene.mkdir()
    _write_textured_obj(scene)
    cfg = {"source": "synthetic", "mesh": "ball.obj", "up": "z", "views": 3, "resolution": 40, "seed": 2,
           "elevation": [-90, 90]}
    ctx = StageContext.for_test(tmp_path / "w", inputs={"scene": scene}, outputs=["images", "gt", "figures"],
                                stage="ingest", scene_dir=scene, scene_config=cfg)
    run(ctx, Params())
    idx = read_index(ctx.output("images"))
    assert idx["synthetic"]["mesh"] == "ball.obj" and idx["synthetic"]["elevation"] == [-90.0, 90.0]
    gt = read_index(ctx.output("gt"))
    V, F, _ = read_ply(ctx.output("gt") / gt["mesh"])
    assert len(F) == 320 and gt["radius"] == pytest.approx(MESH_RADIUS)
    cams = json.loads((ctx.output("gt") / gt["cameras"]).read_text())["cameras"]
    el = [np.degrees(np.arcsin(-np.linalg.inv(np.array(c["cam_from_world"]))[2, 2])) for c in cams]
    assert min(el) < -25 and max(el) > 25                                  # the whole sphere, not the band
    assert read_rgb(ctx.output("images") / "view_000.png").shape == (40, 40, 3)


@pytest.mark.parametrize("cfg, message", [
    ({"mesh": "ball.obj", "object": "vase"}, "object and mesh"),
    ({"mesh": "missing.obj"}, "file not found"),
    ({"mesh": "ball.obj", "up": "w"}, "scene.yaml up"),
    ({"mesh": "ball.obj", "elevation": [30, 10]}, "scene.yaml elevation"),
    ({"mesh": "../ball.obj"}, "outside the scene folder"),
    ({"mesh": "points.ply"}, "has no faces"),
    ({"mesh": "broken_tex.obj"}, "texture broken.png cannot be read"),
])
def test_mesh_scene_bad_input_named_in_one_line(tmp_path, cfg, message):
    scene = tmp_path / "scene"
    scene.mkdir()
    _write_textured_obj(scene)
    write_ply(scene / "points.ply", np.random.default_rng(0).normal(size=(10, 3)))
    (scene / "broken.png").write_bytes(b"not a png")
    (scene / "broken.mtl").write_text("newmtl m\nmap_Kd broken.png\n")
    (scene / "broken_tex.obj").write_text((scene / "ball.obj").read_text().replace("ball.mtl", "broken.mtl"))
    ctx = StageContext.for_test(tmp_path / "w", inputs={"scene": scene}, outputs=["images", "gt", "figures"],
                                stage="ingest", scene_dir=scene, scene_config={"source": "synthetic", **cfg})
    with pytest.raises(StageInputError, match=message):
        run(ctx, Params())


def test_spot_from_shared_data(shared_data):
    """The textured scan-like mesh of ../shared/data renders with its own texture (skipped when absent)."""
    src = shared_data("mesh_spot_textured")
    sc = render_synthetic("cow", views=2, resolution=64, seed=0, mesh=load_mesh(src / "cow.obj", "mesh"), up="y")
    assert sc.masks.mean() > 0.05 and sc.radius == pytest.approx(MESH_RADIUS)
    rgb = sc.images[sc.coverage == 1].astype(float)
    assert rgb.std(0).min() > 10                                           # the cow's patches
