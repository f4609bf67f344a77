"""The ingest stage: photo reading (orientation, bit depth, colour, downscaling, ids, bad files),
synthetic scenes through run(ctx), GT validation (mesh, cameras), outputs valid against the schemas."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest
from PIL import Image, ImageOps

from runner.context import StageContext, StageInputError
from stages.common.io import read_exr, read_index, read_mask, read_ply, read_rgb
from stages.ingest import Params, ingest_photos, run

REPO = Path(__file__).resolve().parents[2]
OUTS = ["images", "gt", "figures"]


def _valid(folder: Path, schema: str) -> dict:
    s = json.loads((REPO / "data_schemas" / f"{schema}.schema.json").read_text())
    idx = read_index(folder)
    jsonschema.validate(idx, s)
    return idx


def _photo(rng, h=120, w=160) -> np.ndarray:
    """A smooth random photo (survives JPEG chroma subsampling), [h, w, 3] uint8."""
    small = rng.integers(0, 256, (h // 8 + 2, w // 8 + 2, 3)).astype(np.float32)
    return np.clip(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


def _run(tmp: Path, cfg: dict | None = None, params: Params = Params()) -> StageContext:
    ctx = StageContext.for_test(tmp, inputs={"scene": tmp / "scene"}, outputs=OUTS, stage="ingest",
                                scene_dir=tmp / "scene", scene_config=cfg or {})
    run(ctx, params)
    return ctx


def test_bad_files_named_in_one_line(tmp_path):
    img = tmp_path / "scene" / "images"
    img.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for n in ("a.jpg", "b.png"):
        Image.fromarray(_photo(rng)).save(img / n)
    (img / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg" * 10)
    (img / "empty.png").write_bytes(b"")
    (img / "notes.txt").write_text("ignored: not an image extension")
    with pytest.raises(StageInputError) as e:
        _run(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and "only 2 usable image(s), need >= 3" in msg
    assert "corrupt.jpg (unreadable" in msg and "empty.png (empty file)" in msg and "notes.txt" not in msg
    # with a third good image the stage succeeds and lists what it skipped
    Image.fromarray(_photo(rng)).save(img / "c.jpg")
    Image.fromarray(_photo(rng, 20, 20)).save(img / "tiny.png")
    ctx = _run(tmp_path)
    idx = _valid(ctx.output("images"), "image_set")
    assert [e["id"] for e in idx["images"]] == ["a", "b", "c"]
    assert any(s.startswith("tiny.png (too small") for s in idx["skipped"])
    gt = _valid(ctx.output("gt"), "gt")
    assert gt["available"] is False and gt["mesh"] is None
    fig = _valid(ctx.output("figures"), "figures")
    assert (ctx.output("figures") / fig["figures"][0]["file"]).is_file()


@pytest.mark.parametrize("orientation", [3, 6, 8])
def test_exif_orientation(tmp_path, orientation):
    img = tmp_path / "images"
    img.mkdir()
    a = _photo(np.random.default_rng(1), 60, 90)
    im = Image.fromarray(a)
    ex = im.getexif()
    ex[0x0112] = orientation
    im.save(img / "x.png", exif=ex)           # PNG: lossless, exact comparison
    im.save(img / "y.jpg", exif=ex, quality=95)
    Image.fromarray(a).save(img / "z.png")
    log = __import__("logging").getLogger("t")
    ingest_photos(img, tmp_path / "o", tmp_path / "g", tmp_path / "f", Params(), log)
    ref = np.asarray(ImageOps.exif_transpose(Image.open(img / "x.png")))
    got = read_rgb(tmp_path / "o" / "x.png")
    assert got.shape == ref.shape and np.array_equal(got, ref)
    assert got.shape[:2] == ((90, 60) if orientation in (6, 8) else (60, 90))
    j = read_rgb(tmp_path / "o" / "y.png")
    assert j.shape == ref.shape and np.abs(j.astype(int) - ref).mean() < 12


def test_bit_depth_gray_alpha_and_downscale(tmp_path):
    img = tmp_path / "scene" / "images"
    img.mkdir(parents=True)
    rng = np.random.default_rng(2)
    a8 = _photo(rng, 100, 400)
    cv2.imwrite(str(img / "deep.png"), (a8[..., ::-1].astype(np.uint16) * 257))      # 16-bit BGR
    g = rng.integers(0, 256, (100, 400), dtype=np.uint8)
    cv2.imwrite(str(img / "gray.png"), g)
    rgba = np.dstack([a8, np.full((100, 400), 255, np.uint8)])
    rgba[:50, :, 3] = 0                                                             # top half transparent
    Image.fromarray(rgba, "RGBA").save(img / "alpha.png")
    cv2.imwrite(str(img / "big.tif"), a8[..., ::-1])
    ctx = _run(tmp_path, {"intrinsics": {"fx": 300.0, "fy": 310.0, "cx": 200.0, "cy": 50.0}},
               Params(max_size=400))
    out = ctx.output("images")
    assert np.array_equal(read_rgb(out / "deep.png"), a8)
    gg = read_rgb(out / "gray.png")
    assert np.array_equal(gg[..., 0], g) and np.array_equal(gg[..., 1], g) and np.array_equal(gg[..., 2], g)
    al = read_rgb(out / "alpha.png")
    assert al[:50].max() == 0 and np.array_equal(al[50:], a8[50:])
    # downscale to 200 px: size halves, K halves, content = area average
    log = __import__("logging").getLogger("t")
    ingest_photos(img, tmp_path / "o2", tmp_path / "g2", tmp_path / "f2", Params(max_size=200), log,
                  K=np.array([[300.0, 0, 200], [0, 310, 50], [0, 0, 1]]))
    idx = read_index(tmp_path / "o2")
    e = {x["id"]: x for x in idx["images"]}["big"]
    assert (e["width"], e["height"]) == (200, 50)
    assert np.allclose(e["K"], [[150, 0, 100], [0, 155, 25], [0, 0, 1]])
    small = read_rgb(tmp_path / "o2" / "big.png").astype(float)
    ref = a8.reshape(50, 2, 200, 2, 3).mean((1, 3))
    assert np.abs(small - ref).max() <= 1.0
    full = {x["id"]: x for x in read_index(out)["images"]}["big"]
    assert np.allclose(full["K"], [[300, 0, 200], [0, 310, 50], [0, 0, 1]])


def test_ids_sanitised_sorted_unique_and_stable(tmp_path):
    img = tmp_path / "images"
    img.mkdir()
    rng = np.random.default_rng(3)
    names = ["IMG 001.JPG", "b.png", "a(1).jpeg", "b.jpg", ".hidden.jpg"]
    for n in names:
        Image.fromarray(_photo(rng, 40, 40)).save(img / n, format="PNG" if n.endswith("png") else "JPEG")
    log = __import__("logging").getLogger("t")
    ids = []
    for k in range(2):
        ingest_photos(img, tmp_path / f"o{k}", tmp_path / f"g{k}", tmp_path / f"f{k}", Params(), log)
        ids.append([e["id"] for e in read_index(tmp_path / f"o{k}")["images"]])
    assert ids[0] == ids[1] == ["IMG_001", "a_1_", "b", "b_png"]


def test_synthetic_scene_through_run(tmp_path):
    cfg = {"source": "synthetic", "object": "totem", "views": 4, "resolution": 48, "seed": 2, "distractors": True}
    ctx = _run(tmp_path, cfg)
    idx = _valid(ctx.output("images"), "image_set")
    assert len(idx["images"]) == 4 and all(len(e["K"]) == 3 for e in idx["images"])
    gt = _valid(ctx.output("gt"), "gt")
    g = ctx.output("gt")
    assert gt["available"] and gt["background"] == "sky" and 0.7 < gt["radius"] < 1.3
    cams = json.loads((g / gt["cameras"]).read_text())
    jsonschema.validate(cams, json.loads((REPO / "data_schemas" / "camera_set.schema.json").read_text()))
    from stages.ingest.synthetic import render_synthetic
    sc = render_synthetic("totem", 4, 48, 2, distractors=True, background="sky")
    d = read_exr(g / gt["depths"][1]["file"])
    assert np.array_equal(d, sc.depth[1])
    assert np.array_equal(read_mask(g / gt["masks"][1]["file"]) > 0, sc.masks[1])
    assert np.array_equal(read_mask(g / gt["distractor_masks"][1]["file"]) > 0, sc.distractor_masks[1])
    assert np.array_equal(read_rgb(ctx.output("images") / "view_001.png"), sc.images[1])
    V, F, _ = read_ply(g / "mesh.ply")
    assert np.allclose(V, sc.vertices, atol=1e-6) and np.array_equal(F, sc.faces)
    assert np.allclose(cams["cameras"][2]["cam_from_world"], sc.cam_from_world[2])
    assert len(_valid(ctx.output("figures"), "figures")["figures"]) == 2


def test_synthetic_config_errors(tmp_path):
    for cfg, word in [({"object": "teapot"}, "object"), ({"views": 2}, "views"), ({"background": "pink"}, "background"),
                      ({"resolution": "big"}, "resolution")]:
        with pytest.raises(StageInputError, match=f"scene.yaml {word}"):
            _run(tmp_path / word, {"source": "synthetic", **cfg})


def test_photo_gt_mesh_and_cameras(tmp_path):
    from stages.common.cameras import Camera
    from stages.common.camera_formats import write_transforms_json
    from stages.ingest.synthetic import render_synthetic
    sc = render_synthetic("urn", 4, 64, 0)
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    for i, im in zip(sc.ids, sc.images):
        Image.fromarray(im).save(scene / "images" / f"{i}.png")
    cams = [Camera(i, 64, 64, sc.K, M) for i, M in zip(sc.ids, sc.cam_from_world)]
    write_transforms_json(scene / "transforms.json", cams, files={i: f"images/{i}.png" for i in sc.ids})
    with open(scene / "gt.obj", "w") as f:      # OBJ with quads and a negative index
        f.write("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1/1 2/2 -1\n")
    ctx = _run(tmp_path, {"gt_mesh": "gt.obj", "gt_cameras": "transforms.json"}, Params(max_size=32))
    gt = _valid(ctx.output("gt"), "gt")
    V, F, _ = read_ply(ctx.output("gt") / "mesh.ply")
    assert len(V) == 5 and F.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 4]]
    assert gt["radius"] == pytest.approx(np.sqrt(3) / 2)
    got = json.loads((ctx.output("gt") / "cameras.json").read_text())["cameras"]
    assert [c["id"] for c in got] == sc.ids
    assert np.allclose(got[3]["cam_from_world"], sc.cam_from_world[3], atol=1e-9)
    assert got[3]["width"] == 32 and np.allclose(got[3]["K"], np.diag([0.5, 0.5, 1]) @ sc.K)
    with pytest.raises(StageInputError, match="outside the scene folder"):
        _run(tmp_path / "x", {"gt_mesh": "../gt.obj"})


def test_synthetic_room_scene_writes_the_eval_sphere_and_table_gt(tmp_path):
    from runner.spec import load_scene
    from stages.common.io import GtIndex
    from stages.ingest import synthetic_config
    demo, room = load_scene(REPO, "demo").config, load_scene(REPO, "demo_room").config
    assert room == {**demo, "background": "room"} and synthetic_config(room)["background"] == "room"
    assert "masks" not in room                                       # the pipeline gets no masks for it
    cfg = {"source": "synthetic", "object": "urn", "views": 3, "resolution": 32, "seed": 1, "background": "room"}
    ctx = _run(tmp_path, cfg)
    gt = _valid(ctx.output("gt"), "gt")
    assert gt["background"] == "room"
    es = gt["eval_sphere"]
    assert es["radius"] == gt["radius"] and es["center"] == gt["center"]
    assert GtIndex.read(ctx.output("gt")).eval_sphere[1] == es["radius"]
    V, F, _ = read_ply(ctx.output("gt") / "mesh.ply")
    z0 = V[:, 2].min()
    on_table = (np.abs(V[F][:, :, 2] - z0) < 1e-6).all(1)
    assert on_table.sum() > 1000                                     # the table-top disc around the urn
    assert (read_rgb(ctx.output("images") / "view_000.png").max(-1) > 25).all()
    for k in range(3):                                               # GT masks: the object only
        assert 0 < (read_mask(ctx.output("gt") / gt["masks"][k]["file"]) > 0).mean() < 0.8
