"""masks stage: each step on tiny data, each ONNX path with tiny models built here, the stage end to end."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from runner.context import StageContext, StageInputError
from stages.common.cameras import Camera, write_camera_set
from stages.common.io import read_mask, read_rgb, write_image_set, write_mask
from stages import masks as M
from stages.masks import background as B
from stages.masks.detect import Detection, OnnxDetector, nms
from stages.masks.inpaint import OnnxInpainter, inpaint_cv
from stages.masks.multiview import transient_masks
from stages.masks.segment import SamSegmenter, grabcut_box

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


def _save(tmp: Path, name: str, nodes, inputs, outputs, inits=()) -> str:
    g = helper.make_graph(nodes, name, inputs, outputs, [numpy_helper.from_array(np.asarray(v), k) for k, v in inits])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    p = tmp / f"{name}.onnx"
    onnx.save(m, str(p))
    return str(p)


def _vi(name, shape):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def _textured(h, w, seed=0):
    rng = np.random.default_rng(seed)
    return np.clip(rng.normal(120, 40, (h, w, 3)), 0, 255).astype(np.uint8)


# -- background ---------------------------------------------------------------------------------
def test_dark_recipe_keeps_object_drops_black_table():
    im = np.full((120, 160, 3), 4, np.uint8)
    im[30:90, 40:120] = _textured(60, 80)
    im[50:55, 60:65] = 0                      # a dark spot inside the object (< 10 % of the image)
    im[5, 5] = 200                            # an isolated bright speck in the background
    bg = B.dark_background(im)
    assert not bg[32:88, 42:118].any() and bg[:20].all() and bg[5, 5]  # closing rounds corners by ~2 px
    assert B.choose_background("auto", [im]) == "dark"


def test_dark_recipe_keeps_thin_parts_and_the_holes_between_them():
    h = w = 256
    im = np.full((h, w, 3), 2, np.uint8)
    tex = _textured(h, w, 4)
    obj = np.zeros((h, w), bool)
    obj[40:50, 80:180] = True                 # top rail
    obj[150:160, 80:180] = True               # seat
    for x in range(85, 180, 16):
        obj[50:150, x] = True                 # 1-px spindles between them
    obj[160:240, 82] = obj[160:240, 177] = True   # 1-px legs
    im[obj] = np.maximum(tex[obj], 40)
    im[152:156, 120:124] = 0                  # a dark spot inside the seat: stays object
    bg = B.dark_background(im, hole_area=0.002)
    assert not bg[obj].any()                  # spindles, legs and the dark spot are object
    gaps = ~obj
    gaps[:50] = gaps[150:] = False
    gaps[:, :85] = gaps[:, 165:] = False         # the closed gaps, spindle to spindle
    assert bg[gaps].mean() > 0.99             # the 15-px gaps between spindles are background
    assert B.dark_background(im, hole_area=0.0)[gaps].mean() < 0.01   # the plain recipe fills them
    assert not B.dark_background(im, kernel=5)[160:240, 82].all()      # DTU's 5 px at 256 px erases the legs


def test_dark_recipe_keeps_lattice_openings_and_drops_thin_rims():
    im = np.full((256, 256, 3), 0, np.uint8)
    im[60:200, 60:200] = 160                  # a lattice: 160 grey bars ...
    for y in range(70, 200, 12):
        for x in range(70, 200, 12):
            im[y:y + 6, x:x + 6] = 0          # ... around 6 x 6 px openings (0.05 % of the image)
    im[59, 60:200] = 50                       # an anti-aliased rim row: the object covers ~30 % of it
    im[20:50, 20] = 90                        # a 1-px pole, partly covered: its own brightest pixel
    bg = B.dark_background(im, hole_area=5e-5, rim_share=0.5)
    assert bg[72, 72] and bg[190, 190]        # the openings stay background
    assert not B.dark_background(im, hole_area=0.002)[72, 72]     # the 0.2 % rule filled them
    assert bg[59, 100] and not B.dark_background(im, hole_area=5e-5)[59, 100]   # the rim row goes
    assert not bg[60:70, 60:200].any() and not bg[20:50, 20].any()   # bars, their edges and the pole stay


def test_feathered_foreground_keeps_every_object_pixel():
    """The soft border ramps inside the foreground: parts 1-2 px thin and the silhouette's outer pixels
    stay >= 128 (the mask_set's foreground rule), removed pixels are 0, the interior 255."""
    from stages.masks.core import soft_foreground
    removed = np.ones((40, 40), bool)
    removed[5:35, 5:25] = False               # a block
    removed[10:30, 30] = False                # a 1-px leg
    removed[10:30, 33:35] = False             # a 2-px bar
    for feather in (0, 2, 4):
        fg = soft_foreground(removed, feather)
        assert ((fg >= 128) == ~removed).all() and (fg[removed] == 0).all()
        assert fg[20, 15] == 255
    fg = soft_foreground(removed, 2)
    assert fg[20, 5] == fg[20, 30] == 128 < fg[20, 6] < fg[20, 7] <= 255 == fg[20, 9]   # the ramp: edge 128, then up


def test_sky_is_the_bright_smooth_region_touching_the_top():
    h, w = 160, 200
    im = np.zeros((h, w, 3), np.uint8)
    im[:, :] = np.array([110, 160, 235])[None, None] - np.arange(h)[:, None, None] // 8
    im[70:] = _textured(h - 70, w, 1)        # building below the skyline
    im[40:70, 80:120] = _textured(30, 40, 2)  # a tower into the sky
    sky = B.sky_background(im)
    gt = np.zeros((h, w), bool)
    gt[:70] = True
    gt[40:70, 80:120] = False
    assert _iou(sky, gt) > 0.93
    assert not B.sky_background(_textured(h, w, 3)).any()


def test_onnx_sky_segmenter(tmp_path):
    # 3-class "segmenter": class 2 (sky) score = blue - red, the others 0
    w = np.zeros((3, 3, 1, 1), np.float32)
    w[2, 0], w[2, 2] = -1.0, 1.0
    path = _save(tmp_path, "sky", [helper.make_node("Conv", ["x", "w"], ["y"])], [_vi("x", [1, 3, "h", "w"])],
                 [_vi("y", [1, 3, "h", "w"])], [("w", w)])
    im = np.zeros((64, 96, 3), np.uint8)
    im[:24] = (60, 120, 230)
    im[24:] = (180, 150, 120)
    sky = B.OnnxSky(path, sky_class=2, norm="unit")(im)
    assert sky[:20].all() and not sky[28:].any()
    with pytest.raises(StageInputError, match="sky segmentation model .*sky_class=5"):
        B.OnnxSky(path, sky_class=5, norm="unit")(im)


# -- detection + segmentation -------------------------------------------------------------------
def test_nms_counts_support():
    boxes = np.array([[0, 0, 10, 20], [1, 1, 11, 21], [50, 50, 60, 70]], float)
    assert nms(boxes, np.array([0.9, 0.8, 0.7]), 0.3) == [(0, 2), (2, 1)]


def _yolo(tmp_path, layout: str):
    """Tiny detector [1,3,64,64] -> v8 [1, 84, 2] or v5 [1, 2, 85]: a person box and a class-60 box at
    fixed letterboxed coordinates; scores (and v5 objectness) = the input's mean, so a dark image has none."""
    pred = np.zeros((2, 84), np.float32)
    pred[0, :4], pred[0, 4 + 0] = (32, 32, 20, 10), 1.0   # person: cx, cy, w, h in the 64x64 frame
    pred[1, :4], pred[1, 4 + 60] = (10, 40, 8, 8), 1.0    # dining table: not a distractor class
    if layout == "v5":
        pred = np.concatenate([pred[:, :4], np.ones((2, 1), np.float32), pred[:, 4:]], 1)[None]
        is_box = np.zeros(pred.shape, bool); is_box[0, :, :4] = True
    else:
        pred = np.ascontiguousarray(pred.T[None])
        is_box = np.zeros(pred.shape, bool); is_box[0, :4] = True
    nodes = [helper.make_node("ReduceMean", ["x"], ["m"], keepdims=0),
             helper.make_node("Mul", ["pred", "m"], ["ps"]),
             helper.make_node("Where", ["is_box", "pred", "ps"], ["y"])]
    return _save(tmp_path, f"yolo_{layout}", nodes, [_vi("x", [1, 3, 64, 64])], [_vi("y", list(pred.shape))],
                 [("pred", pred), ("is_box", is_box)])


@pytest.mark.parametrize("layout", ["v8", "v5"])
def test_onnx_detector_letterbox_and_classes(tmp_path, layout):
    det = OnnxDetector(_yolo(tmp_path, layout), ("person", "animal"), score_thr=0.3, layout=layout)
    im = np.full((50, 100, 3), 255, np.uint8)  # r = 0.64, letterbox pad 16 px top and bottom
    out = det(im)
    assert [d.label for d in out] == ["person"]
    np.testing.assert_allclose(out[0].box, ((22) / 0.64, (27 - 16) / 0.64, 42 / 0.64, (37 - 16) / 0.64), atol=1e-3)
    assert det(np.zeros((50, 100, 3), np.uint8)) == []


def test_onnx_detector_wrong_model_fails_in_one_line(tmp_path):
    path = _save(tmp_path, "bad", [helper.make_node("Identity", ["x"], ["y"])], [_vi("x", [1, 3])], [_vi("y", [1, 3])])
    with pytest.raises(StageInputError, match=r"detector model .*bad.onnx: expected 1 input\(s\) of rank \[4\]") as e:
        OnnxDetector(path, ("person",))
    assert "\n" not in str(e.value)
    with pytest.raises(StageInputError, match="file not found"):
        OnnxDetector(str(tmp_path / "nope.onnx"), ("person",))


def test_grabcut_segments_the_figure_in_its_box():
    im = _textured(200, 200, 4) // 2 + 60
    yy, xx = np.mgrid[:200, :200]
    fig = ((xx - 100) / 22.0) ** 2 + ((yy - 105) / 60.0) ** 2 <= 1   # a person-like upright blob
    im[fig] = (200, 40, 40)
    m = grabcut_box(im, (68, 35, 132, 175))
    assert _iou(m, fig) > 0.85


def _sam_pair(tmp_path):
    enc = _save(tmp_path, "sam_enc", [helper.make_node("AveragePool", ["image"], ["p"], kernel_shape=[16, 16],
                                                       strides=[16, 16]),
                                      helper.make_node("Conv", ["p", "w"], ["image_embeddings"])],
                [_vi("image", [1, 3, 1024, 1024])], [_vi("image_embeddings", [1, 256, 64, 64])],
                [("w", np.full((256, 3, 1, 1), 1 / 3, np.float32))])
    g = (np.arange(256, dtype=np.float32) + 0.5) * 4.0                 # low-res pixel centres, 1024 frame
    sl = lambda o, a, b, c: helper.make_node("Slice", ["point_coords", a, b, c], [o])  # noqa: E731
    nodes = [sl("x0", "s0", "e1", "ax"), sl("x1", "s1", "e2", "ax")]   # [1,1,2] each: (x, y) of corner
    nodes += [helper.make_node("Gather", [f"x{k}", "i0"], [f"c{k}x"], axis=2) for k in (0, 1)]
    nodes += [helper.make_node("Gather", [f"x{k}", "i1"], [f"c{k}y"], axis=2) for k in (0, 1)]
    nodes += [helper.make_node("Sub", ["gx", "c0x"], ["a"]), helper.make_node("Sub", ["c1x", "gx"], ["b"]),
              helper.make_node("Sub", ["gy", "c0y"], ["c"]), helper.make_node("Sub", ["c1y", "gy"], ["d"]),
              helper.make_node("Min", ["a", "b", "c", "d"], ["m0"]),
              helper.make_node("ReduceMean", ["image_embeddings"], ["e"], keepdims=0),
              helper.make_node("Mul", ["e", "zero"], ["ez"]),
              helper.make_node("Add", ["m0", "ez"], ["m1"]),
              helper.make_node("Reshape", ["m1", "shape"], ["masks"]),
              helper.make_node("ReduceMax", ["masks"], ["iou_predictions"], axes=[2, 3], keepdims=0)]
    ins = [_vi("image_embeddings", [1, 256, 64, 64]), _vi("point_coords", [1, "n", 2]), _vi("point_labels", [1, "n"]),
           _vi("mask_input", [1, 1, 256, 256]), _vi("has_mask_input", [1]), _vi("orig_im_size", [2])]
    inits = [("s0", np.array([0], np.int64)), ("s1", np.array([1], np.int64)), ("e1", np.array([1], np.int64)),
             ("e2", np.array([2], np.int64)), ("ax", np.array([1], np.int64)), ("i0", np.array(0, np.int64)),
             ("i1", np.array(1, np.int64)), ("gx", g[None, :]), ("gy", g[:, None]), ("zero", np.float32(0)),
             ("shape", np.array([1, 1, 256, 256], np.int64))]
    dec = _save(tmp_path, "sam_dec", nodes, ins, [_vi("masks", [1, 1, 256, 256]), _vi("iou_predictions", [1, 1])], inits)
    return enc, dec


def test_onnx_sam_box_prompt_end_to_end(tmp_path):
    enc, dec = _sam_pair(tmp_path)
    im = _textured(100, 200, 5)
    box = (50.0, 20.0, 150.0, 80.0)
    m = SamSegmenter(enc, dec)(im, [Detection(box, 1.0, "person")])[0]
    gt = np.zeros((100, 200), bool)
    gt[20:80, 50:150] = True
    assert m.shape == (100, 200) and _iou(m, gt) > 0.95
    with pytest.raises(StageInputError, match="SAM decoder model .*expected 6 input"):
        SamSegmenter(enc, enc)


# -- inpainting ---------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["telea", "ns", "fsr"])
def test_cv_inpainting_fills_only_the_hole(method):
    yy, xx = np.mgrid[:96, :128]
    im = np.stack([xx * 2, yy * 2, np.full_like(xx, 90)], -1).astype(np.uint8)
    hole = np.zeros((96, 128), bool)
    hole[40:56, 50:70] = True
    dirty = im.copy()
    dirty[hole] = (255, 0, 255)
    out = inpaint_cv(dirty, hole, method)
    assert np.array_equal(out[~hole], dirty[~hole])
    assert np.abs(out[hole].astype(int) - im[hole]).mean() < 12


def test_onnx_lama_style_inpainter(tmp_path):
    nodes = [helper.make_node("Sub", ["one", "mask"], ["keep"]), helper.make_node("Mul", ["image", "keep"], ["a"]),
             helper.make_node("Mul", ["mask", "half"], ["b"]), helper.make_node("Add", ["a", "b"], ["output"])]
    path = _save(tmp_path, "lama", nodes, [_vi("image", [1, 3, "h", "w"]), _vi("mask", [1, 1, "h", "w"])],
                 [_vi("output", [1, 3, "h", "w"])], [("one", np.float32(1)), ("half", np.float32(0.5))])
    im = _textured(40, 56, 6)
    hole = np.zeros((40, 56), bool)
    hole[10:20, 10:30] = True
    out = OnnxInpainter(path)(im, hole)
    assert np.array_equal(out[~hole], im[~hole]) and np.all(np.abs(out[hole].astype(int) - 127) <= 1)


# -- multi-view check ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synthetic():
    """The renderer's distractor variant (black DTU-like background), rendered once for this module."""
    from stages.ingest.synthetic import render_synthetic
    return render_synthetic("vase", views=10, resolution=112, seed=0, distractors=True, background="black")


def _unit(sc) -> np.ndarray:
    wfu = np.eye(4)
    wfu[:3, :3] *= sc.radius
    wfu[:3, 3] = sc.center
    return wfu


def test_multiview_check_flags_pasted_distractors_with_exact_depth(synthetic):
    sc = synthetic
    res = sc.images.shape[1]
    cams = [Camera(i, res, res, sc.K, sc.cam_from_world[k]) for k, i in enumerate(sc.ids)]
    tm, _ = transient_masks(list(sc.images), cams, _unit(sc), depths=[d / sc.radius for d in sc.depth], side=res)
    obj = sc.masks & ~sc.distractor_masks
    over = sc.masks & sc.distractor_masks       # sprites in front of the object: other views see the object
    false_pos = sum((t & o).sum() for t, o in zip(tm, obj)) / obj.sum()
    recall = sum((t & o).sum() for t, o in zip(tm, over)) / max(1, over.sum())
    assert false_pos < 0.1 and recall > 0.6, (false_pos, recall)


# -- the stage ----------------------------------------------------------------------------------
def _scene_folders(tmp: Path, sc, with_K=True):
    ids = list(sc.ids)
    res = sc.images.shape[2]
    idx = write_image_set(tmp / "images", ids, list(sc.images))
    if with_K:  # sfm image_sets may carry K per image: the stage must keep it
        for e in idx["images"]:
            e["K"] = sc.K.tolist()
        (tmp / "images" / "index.json").write_text(json.dumps(idx))
    cams = [Camera(i, res, sc.images.shape[1], sc.K, sc.cam_from_world[k]) for k, i in enumerate(ids)]
    write_camera_set(tmp / "cameras", cams, _unit(sc))
    return ids


def _ctx(tmp: Path, scene_dir: Path | None = None, scene_config=None):
    return StageContext.for_test(tmp, inputs={"images": tmp / "images", "cameras": tmp / "cameras",
                                              "scene": scene_dir or tmp / "scene"},
                                 outputs=["masks", "images", "figures"], stage="masks", scene_dir=scene_dir,
                                 scene_config=scene_config)


def _validate(folder: Path, schema: str):
    jsonschema = pytest.importorskip("jsonschema")
    sch = json.loads((Path(__file__).resolve().parents[2] / "data_schemas" / f"{schema}.schema.json").read_text())
    jsonschema.validate(json.loads((folder / "index.json").read_text()), sch)


def test_stage_end_to_end_on_the_synthetic_distractor_scene(tmp_path, synthetic):
    sc = synthetic
    res = sc.images.shape[1]
    ids = _scene_folders(tmp_path, sc)
    ctx = _ctx(tmp_path)
    M.run(ctx, M.Params(multiview="on", mv_side=res, dilate_px=1))
    out = tmp_path / "out"
    for name, schema in (("masks", "mask_set"), ("images", "image_set"), ("figures", "figures")):
        _validate(out / name, schema)
    midx = json.loads((out / "masks" / "index.json").read_text())
    iidx = json.loads((out / "images" / "index.json").read_text())
    assert [e["id"] for e in midx["masks"]] == ids == [e["id"] for e in iidx["images"]]
    assert "K" in iidx["images"][0] and midx["background"] == "dark" and len(midx["distractors"]) == len(ids)
    assert midx["outlines_object"] is True and midx["background_share"] >= 0.10   # the black backdrop around the object
    inter = union = fg_inter = fg_union = 0
    for k, i in enumerate(ids):
        d = read_mask(out / "masks" / f"{i}.distractors.png") > 127
        fg = read_mask(out / "masks" / f"{i}.png")
        assert fg.shape == (res, res) and fg.dtype == np.uint8
        gt_obj = sc.masks[k] & ~sc.distractor_masks[k]
        inter += (d & sc.distractor_masks[k]).sum(); union += (d | sc.distractor_masks[k]).sum()
        fg_inter += ((fg >= 128) & gt_obj).sum(); fg_union += ((fg >= 128) | gt_obj).sum()
        im_in, im_out = sc.images[k], read_rgb(out / "images" / f"{i}.png")
        assert np.array_equal(im_in[~d], im_out[~d])           # only distractor pixels are inpainted
    print(f"synthetic 10x112px: distractor IoU {inter / union:.3f}, object IoU {fg_inter / fg_union:.3f}")
    assert inter / union > 0.3 and fg_inter / fg_union > 0.6, (inter / union, fg_inter / fg_union)
    figs = json.loads((out / "figures" / "index.json").read_text())["figures"]
    assert {f["file"] for f in figs} >= {"detections.png", "masks.png"}
    assert all((out / "figures" / f["file"]).is_file() for f in figs)


def test_user_masks_override_everything(tmp_path):
    ims = [_textured(40, 60, k) for k in range(3)]
    ids = ["000000_rgb", "000001_rgb", "000002_rgb"]
    write_image_set(tmp_path / "images", ids, ims)
    K = np.array([[50.0, 0, 30], [0, 50, 20], [0, 0, 1]])
    write_camera_set(tmp_path / "cameras", [Camera(i, 60, 40, K, np.eye(4)) for i in ids], np.eye(4))
    scene = tmp_path / "scene"
    (scene / "my_masks").mkdir(parents=True)
    for k in range(3):  # DTU-style names, at twice the resolution
        m = np.zeros((80, 120), np.uint8)
        m[20:60, 30 + k:90] = 255
        write_mask(scene / "my_masks" / f"{k:03d}.png", m)
    ctx = _ctx(tmp_path, scene, {"masks": "my_masks"})
    M.run(ctx, M.Params())
    m0 = read_mask(tmp_path / "out" / "masks" / "000000_rgb.png")
    assert m0.shape == (40, 60) and m0[20, 30] == 255 and m0[5, 5] == 0
    assert json.loads((tmp_path / "out" / "masks" / "index.json").read_text())["source"] == "user"
    (scene / "my_masks" / "002.png").unlink()
    with pytest.raises(StageInputError, match=r"no user mask for 1 view\(s\) \(000002_rgb\)"):
        M.run(_ctx(tmp_path, scene, {"masks": "my_masks"}), M.Params())


def test_a_dark_backdrop_in_a_corner_does_not_outline_the_object(tmp_path):
    """DTU's 384 px crops: the object and its table fill the frame, the dark recipe finds a black corner
    in a few views (2.4 % of the pixels there). Such masks do not outline the object: the mask_set says
    so, and MaskSet.outlines_object (what the sdf and depth stages read) follows it."""
    from stages.common.io import MaskSet
    ims = [_textured(60, 80, k) for k in range(4)]
    ims[0][:30, :40] = 0                                   # 25 % of one view, 6.25 % of all pixels
    ids = [f"v{k}" for k in range(4)]
    write_image_set(tmp_path / "images", ids, ims)
    K = np.array([[60.0, 0, 40], [0, 60, 30], [0, 0, 1]])
    write_camera_set(tmp_path / "cameras", [Camera(i, 80, 60, K, np.eye(4)) for i in ids], np.eye(4))
    (tmp_path / "scene").mkdir()
    M.run(_ctx(tmp_path), M.Params())
    midx = json.loads((tmp_path / "out" / "masks" / "index.json").read_text())
    assert midx["background"] == "dark"
    assert 0.05 < midx["background_share"] < 0.075 and midx["outlines_object"] is False
    assert read_mask(tmp_path / "out" / "masks" / "v0.png")[5, 5] == 0   # the corner is still background
    assert not MaskSet.read(tmp_path / "out" / "masks").outlines_object
    _validate(tmp_path / "out" / "masks", "mask_set")
    shutil.rmtree(tmp_path / "out")
    M.run(_ctx(tmp_path), M.Params(outline_min_share=0.05))   # the same corner, a lower bar
    assert MaskSet.read(tmp_path / "out" / "masks").outlines_object


def test_bad_inputs_fail_first_in_one_line(tmp_path):
    write_image_set(tmp_path / "images", ["a"], [_textured(20, 30)])
    with pytest.raises(StageInputError, match="cameras.*has no index"):
        M.run(_ctx(tmp_path), M.Params())
    write_camera_set(tmp_path / "cameras", [Camera("a", 31, 20, np.eye(3), np.eye(4))], np.eye(4))
    with pytest.raises(StageInputError, match="camera a is 31x20 but its image is 30x20"):
        M.run(_ctx(tmp_path), M.Params())
    write_camera_set(tmp_path / "cameras", [Camera("a", 30, 20, np.eye(3), np.eye(4))], np.eye(4))
    (tmp_path / "enc.onnx").write_bytes(b"only one half of the pair")
    with pytest.raises(StageInputError, match="give both ONNX files of the SAM pair"):
        M.run(_ctx(tmp_path), M.Params(sam_encoder=str(tmp_path / "enc.onnx")))
    with pytest.raises(StageInputError, match="masks.sam_encoder: '/nonexistent.onnx' not found"):
        M.run(_ctx(tmp_path), M.Params(sam_encoder="/nonexistent.onnx"))
    with pytest.raises(StageInputError, match="points outside the scene folder"):
        M.run(_ctx(tmp_path), M.Params(detector_model="../x.onnx"))


def test_onnx_detector_and_sam_run_through_the_stage(tmp_path):
    enc, dec = _sam_pair(tmp_path)
    det = _yolo(tmp_path, "v8")
    im = np.full((50, 100, 3), 255, np.uint8)
    im[:, :, 0] = np.arange(100, dtype=np.uint8)[None] + 100
    write_image_set(tmp_path / "images", ["v0"], [im])
    write_camera_set(tmp_path / "cameras", [Camera("v0", 100, 50, np.eye(3), np.eye(4))], np.eye(4))
    summary = M.mask_scene(tmp_path / "images", tmp_path / "cameras", tmp_path / "m", tmp_path / "i", tmp_path / "f",
                           M.Params(background="none", detector_layout="v8", dilate_px=0, feather_px=0),
                           models={"detector_model": Path(det), "sam_encoder": Path(enc), "sam_decoder": Path(dec)})
    assert summary["counts"] == [1]
    d = read_mask(tmp_path / "m" / "v0.distractors.png") > 0
    gt = np.zeros((50, 100), bool)
    gt[round(11 / 0.64):round(21 / 0.64), round(22 / 0.64):round(42 / 0.64)] = True
    assert _iou(d, gt) > 0.8
    fg = read_mask(tmp_path / "m" / "v0.png")
    assert not (fg[d] > 0).any() and (fg[~d] == 255).all()


def test_real_photos_hog_people_and_sky(shared_data):
    p = shared_data("sacre_coeur_hloc") / "images" / "02928139_3448003521.jpg"
    import cv2
    from stages.masks.core import ring_share
    from stages.masks.detect import detect_hog
    im = read_rgb(p)
    im = cv2.resize(im, (im.shape[1] * 3 // 4, im.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA)
    sky = B.sky_background(im)
    assert 0.1 < sky[: im.shape[0] // 4].mean() and sky[-im.shape[0] // 4:].mean() < 0.01
    dets = [d for d in detect_hog(im, 64) if ring_share(sky, d.box) <= 0.3]
    people = [d for d in dets if d.box[1] > im.shape[0] * 0.55]  # the crowd on the steps
    assert len(people) >= 3, dets


def test_backdrop_mode_and_auto_choices():
    h, w = 120, 160
    im = np.full((h, w, 3), (120, 110, 95), np.uint8)   # plain grey-brown ground, no sky
    im[20:100, 50:110] = _textured(80, 60, 7)
    assert not B.sky_background(im).any()
    bd = B.sky_background(im, backdrop=True)
    assert bd[:, :40].all() and not bd[25:95, 55:105].any()
    K = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    same = [Camera(str(k), w, h, K, np.eye(4)) for k in range(3)]
    from stages.masks.core import one_camera
    assert one_camera(same) and not one_camera(same + [Camera("x", w, h, K * [[1.2], [1.2], [1]], np.eye(4))])
