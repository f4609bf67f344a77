"""Tests of the depth stage: operators, plane sweep on an exact analytic scene, consistency, the GT
backend through three frames, robust alignment, and the ONNX backend with tiny onnx.helper models."""
from __future__ import annotations

import json

import cv2
import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from runner.context import StageContext, StageInputError
from stages.common.cameras import backproject
from stages.common.io import read_exr, read_index
from stages.depth import Params, run
from stages.depth.align import fit_scale_shift
from stages.depth.ops import GuidedFilter, box_mean, mean_of_smallest
from tests.stages.depth_helpers import PLANE_Z, make_scene


def _ctx(tmp, scene, masks=True):
    ins = {k: scene / k for k in ("images", "cameras", "points", "gt")}
    ins["masks"] = scene / "masks" if masks else None
    return StageContext.for_test(tmp, inputs=ins, outputs=["depth", "figures"])


def _read(out):
    idx = read_index(out)
    return idx, {e["id"]: (read_exr(out / e["depth"]), read_exr(out / e["confidence"])) for e in idx["depths"]}


# -- operators ------------------------------------------------------------------------------------
def test_box_guided_and_selection_match_references():
    rng = np.random.default_rng(0)
    x = rng.random((37, 41)).astype(np.float32)
    ref = cv2.boxFilter(x, -1, (5, 5), borderType=cv2.BORDER_ISOLATED)
    ours = box_mean(torch.from_numpy(x)[None, None], 2)[0, 0].numpy()
    assert np.abs(ours[2:-2, 2:-2] - ref[2:-2, 2:-2]).max() < 1e-5  # interior: identical windows
    cnt = cv2.boxFilter(np.ones_like(x), -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
    clipped = cv2.boxFilter(x, -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT) / cnt
    assert np.abs(ours - clipped).max() < 1e-5                     # border: mean over covered pixels
    g = rng.random((37, 41)).astype(np.float32)
    gf = GuidedFilter(torch.from_numpy(g)[None, None], 3, 1e-2)(torch.from_numpy(x)[None, None])[0, 0].numpy()
    ref_gf = cv2.ximgproc.guidedFilter(g, x, 3, 1e-2)
    assert np.abs(gf - ref_gf)[7:-7, 7:-7].max() < 1e-4  # OpenCV reflects at the border
    cs = [torch.from_numpy(rng.random((2, 5, 6)).astype(np.float32)) for _ in range(5)]
    want = torch.stack(cs).topk(3, dim=0, largest=False).values.mean(0)
    assert torch.allclose(mean_of_smallest(cs, 3), want, atol=1e-6)


def test_robust_alignment_with_outliers():
    rng = np.random.default_rng(1)
    p = rng.uniform(0.2, 1.0, 200)
    y = 2.5 * p - 0.3
    y[:70] = rng.uniform(-1, 3, 70)                               # 35% gross outliers
    fit = fit_scale_shift(p, y, with_shift=True)
    assert abs(fit.scale - 2.5) < 1e-9 and abs(fit.shift + 0.3) < 1e-9
    assert 0.6 < fit.inliers.mean() <= 0.67
    fit_s = fit_scale_shift(p, 1.7 * p, with_shift=False)
    assert abs(fit_s.scale - 1.7) < 1e-12 and fit_s.shift == 0.0


# -- plane sweep ----------------------------------------------------------------------------------
def test_plane_sweep_recovers_sphere(tmp_path):
    gt = make_scene(tmp_path / "s", n_views=10, size=72)
    run(_ctx(tmp_path, tmp_path / "s"), Params(num_planes=48, figure_views=2))
    idx, maps = _read(tmp_path / "out" / "depth")
    assert idx["frame"] == "unit" and idx["units"] == "unit sphere" and len(idx["depths"]) == 10
    rels, covs, allrel = [], [], []
    for i, e in enumerate(idx["depths"]):
        d, c = maps[e["id"]]
        assert d.dtype == np.float32 and d.shape == (72, 72) and c.min() >= 0 and c.max() <= 1
        fg = gt["fg"][i]
        assert (d[~fg] == 0).all() and (c[~fg] == 0).all()        # masks restrict to the foreground
        rel = np.abs(d - gt["depths"][i]) / np.maximum(gt["depths"][i], 1e-6)
        rels.append(rel[fg & (c >= 0.5)])
        allrel.append(rel[fg])
        covs.append((c[fg] >= 0.5).mean())
        assert 2 <= len(e["sources"]) <= 5 and e["id"] not in e["sources"]
    assert np.median(np.concatenate(rels)) < 0.01, np.median(np.concatenate(rels))
    assert np.mean(covs) > 0.5, np.mean(covs)
    assert np.median(np.concatenate(allrel)) < 0.02
    figs = json.loads((tmp_path / "out" / "figures" / "index.json").read_text())
    assert figs["schema"] == "figures" and len(figs["figures"]) == 2
    assert all((tmp_path / "out" / "figures" / f["file"]).stat().st_size > 1000 for f in figs["figures"])


def test_consistency_check_accepts_exact_depth():
    from stages.depth.consistency import check_pair
    from stages.depth.views import load_views
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as tmp:
        gt = make_scene(Path(tmp), n_views=12, size=40, masks=False)
        views, _ = load_views(Path(tmp) / "images", Path(tmp) / "cameras", None)
    d = [torch.from_numpy(x) for x in gt["depths"]]
    ok, zr = check_pair(views[0], views[1], d[0], d[1], 1.0, 0.01, "cpu")
    fg = gt["fg"][0]
    assert ok[torch.from_numpy(fg)].float().mean() > 0.6               # visible in both, not occluded
    both = ok.numpy()
    assert np.abs(zr.numpy()[both] - gt["depths"][0][both]).max() < 0.01 * gt["depths"][0][both].max()
    bad = d[1] * 1.05
    assert check_pair(views[0], views[1], d[0], bad, 1.0, 0.01, "cpu")[0].float().mean() < 0.02


# -- GT backend -----------------------------------------------------------------------------------
def test_gt_backend_maps_depth_into_unit_frame(tmp_path):
    gt = make_scene(tmp_path / "s", n_views=4, size=32)
    run(_ctx(tmp_path, tmp_path / "s"), Params(backend="gt", figure_views=0))
    idx, maps = _read(tmp_path / "out" / "depth")
    assert abs(idx["gt_scale_to_unit"] - 1 / 0.7) < 1e-6 and idx["backend"] == "gt"
    for i, e in enumerate(idx["depths"]):
        d, c = maps[e["id"]]
        want = np.where(gt["fg"][i], gt["depths"][i], 0)
        assert np.allclose(d, want, rtol=1e-5, atol=1e-6) and ((c == 1) == (want > 0)).all()


def test_gt_backend_refuses_other_pixel_grid(tmp_path):
    make_scene(tmp_path / "s", n_views=3, size=32)
    from stages.common.io import write_exr
    write_exr(tmp_path / "s" / "gt" / "v001.depth.exr", np.ones((16, 16), np.float32))
    with pytest.raises(StageInputError, match="v001.depth.exr: GT depth is 16x16"):
        run(_ctx(tmp_path, tmp_path / "s"), Params(backend="gt", figure_views=0))


# -- ONNX backend ---------------------------------------------------------------------------------
def _const_model(path, in_shape, out_const):
    """X [1, 3, h, w] -> ReduceMean(X) * 0, average-pooled to out_const's size, + out_const [1, 1, h', w']."""
    h, w = in_shape
    oh, ow = out_const.shape
    nodes = [helper.make_node("ReduceMean", ["X"], ["m"], axes=[1], keepdims=1),
             helper.make_node("Mul", ["m", "zero"], ["z"])]
    src = "z"
    if (h, w) != (oh, ow):
        nodes.append(helper.make_node("AveragePool", ["z"], ["p"], kernel_shape=[2, 2], strides=[2, 2]))
        src = "p"
    nodes.append(helper.make_node("Add", [src, "C"], ["Y"]))
    graph = helper.make_graph(
        nodes, "tiny_depth", [helper.make_tensor_value_info("X", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)],
        initializer=[helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
                     helper.make_tensor("C", TensorProto.FLOAT, [1, 1, oh, ow], out_const.ravel().tolist())])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(path))


def _plane_view(tmp, w, h):
    """One camera over the textured plane; points = plane pixels back-projected (unit frame)."""
    K = np.array([[1.1 * w, 0, w / 2], [0, 1.1 * w, h / 2], [0, 0, 1.0]])
    first = make_scene(tmp, 1, w, height=h, sphere=False, backdrop=True, masks=False, K=K)
    z = first["depths"][0].astype(np.float64)
    pts = backproject(z, K, first["poses"][0])[z > 0][::3]
    gt = make_scene(tmp, 1, w, height=h, sphere=False, backdrop=True, masks=False, K=K, points_unit=pts)
    return gt, K


def _inv_depth_affine(K, pose):
    """(a, b, c) with 1 / z = a u + b v + c on the plane z_world = PLANE_Z (unit frame)."""
    R, t = pose[:3, :3], pose[:3, 3]
    n_c = R @ np.array([0, 0, 1.0])                 # plane normal in the camera frame
    delta = PLANE_Z - (-R.T @ t)[2]                 # n_c . X_cam = PLANE_Z - o_z
    return (n_c @ np.linalg.inv(K)) / delta


@pytest.mark.parametrize("family,w,h,in_shape,out_hw,size", [
    ("depth_anything_v2", 64, 64, (28, 28), (28, 28), 0),      # static input, half-res output -> resize
    ("midas", 64, 48, ("h", "w"), (32, 48), 64),                # dynamic input: 48 -> 64, 64 -> 96 (x32)
])
def test_onnx_relative_models_resized_aligned_written_exactly(tmp_path, family, w, h, in_shape, out_hw, size):
    gt, K = _plane_view(tmp_path / "s", w, h)
    abc = _inv_depth_affine(K, gt["poses"][0])
    oh, ow = out_hw
    u, v = np.meshgrid((np.arange(ow) + 0.5) * w / ow, (np.arange(oh) + 0.5) * h / oh)
    s_true, t_true = 2.0, -0.1
    C = ((abc[0] * u + abc[1] * v + abc[2]) - t_true) / s_true     # affine -> bilinear resize is exact
    _const_model(tmp_path / "m.onnx", in_shape, C.astype(np.float32))
    run(_ctx(tmp_path, tmp_path / "s", masks=False),
        Params(backend="onnx", model=str(tmp_path / "m.onnx"), family=family, input_size=size, figure_views=1))
    idx, maps = _read(tmp_path / "out" / "depth")
    e = idx["depths"][0]
    assert abs(e["scale"] - s_true) < 1e-4 and abs(e["shift"] - t_true) < 1e-4 and e["inlier_share"] > 0.8
    if family == "midas":
        assert e["input_shape"] == [64, 96]
    d, c = maps[e["id"]]
    z = gt["depths"][0]
    inner = (z > 0) & (np.pad(np.ones((h - 8, w - 8), bool), 4))
    assert d.shape == (h, w) and np.abs(d - z)[inner].max() < 1e-4 * z[inner].max()
    assert (c[inner] == 1).all()


def test_onnx_metric_model_scale_only(tmp_path):
    gt, K = _plane_view(tmp_path / "s", 32, 32)
    z = gt["depths"][0]
    _const_model(tmp_path / "m.onnx", (32, 32), (z / 3.0).astype(np.float32))  # "metres" = unit / 3
    run(_ctx(tmp_path, tmp_path / "s", masks=False),
        Params(backend="onnx", model=str(tmp_path / "m.onnx"), family="metric", figure_views=0))
    idx, maps = _read(tmp_path / "out" / "depth")
    e = idx["depths"][0]
    assert abs(e["scale"] - 3.0) < 1e-5 and e["shift"] == 0.0
    d, _ = maps[e["id"]]
    assert np.allclose(d[z > 0], z[z > 0], rtol=1e-5)


def test_onnx_wrong_models_fail_in_one_line(tmp_path):
    make_scene(tmp_path / "s", 1, 32, masks=False)
    bad = tmp_path / "junk.onnx"
    bad.write_bytes(b"not a model")
    x = helper.make_tensor_value_info("X", TensorProto.FLOAT, [3, 32, 32])
    g = helper.make_graph([helper.make_node("Identity", ["X"], ["Y"])], "r3", [x],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), str(tmp_path / "rank3.onnx"))
    x4 = helper.make_tensor_value_info("X", TensorProto.FLOAT, [1, 3, 28, 28])
    g = helper.make_graph([helper.make_node("ReduceMean", ["X"], ["Y"], axes=[2, 3], keepdims=0)], "cls", [x4],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), str(tmp_path / "cls.onnx"))
    cases = [("junk.onnx", "model junk.onnx: not a loadable ONNX model"),
             ("rank3.onnx", r"model rank3.onnx: expected one image input \[1, 3, H, W\]"),
             ("cls.onnx", r"model cls.onnx: output shape \[1, 3\] is not a depth map"),
             ("missing.onnx", "depth.model: '.*missing.onnx' not found")]
    for name, msg in cases:
        with pytest.raises(StageInputError, match=msg) as ei:
            run(_ctx(tmp_path, tmp_path / "s", masks=False),
                Params(backend="onnx", model=str(tmp_path / name), figure_views=0))
        assert "\n" not in str(ei.value)


# -- targets (slow) -------------------------------------------------------------------------------
@pytest.mark.slow
def test_demo_target_plane_sweep(tmp_path):
    """Issue 5 target on the demo scene (vase, 40 views, 256 px) with exact cameras: median AbsRel
    <= 0.5% over confident foreground with coverage >= 80%, <= 1% over all foreground."""
    import time
    from tests.stages.depth_helpers import depth_errors, synthetic_scene
    gt = synthetic_scene(tmp_path / "s", "vase", views=40, resolution=256)
    t0 = time.monotonic()
    run(_ctx(tmp_path, tmp_path / "s"), Params())
    seconds = time.monotonic() - t0
    _, maps = _read(tmp_path / "out" / "depth")
    err = depth_errors(maps, gt)
    print("demo plane_sweep", {k: round(v, 5) for k, v in err.items()}, f"stage {seconds:.1f}s")
    assert err["median_absrel_confident"] <= 0.005 and err["coverage"] >= 0.80
    assert err["median_absrel_all_fg"] <= 0.01


@pytest.mark.slow
def test_dtu_scan24_reprojected_depths_agree(tmp_path, shared_data):
    """DTU scan24 (MonoSDF crop) with its own cameras: confident depths reprojected into the source
    views agree with the depth found there (median relative disagreement well under 1%)."""
    from tests.stages.depth_helpers import dtu_scene, reprojection_disagreement
    dtu_scene(shared_data("dtu_scan24_monosdf"), tmp_path / "s", list(range(16, 28)))
    run(_ctx(tmp_path, tmp_path / "s", masks=False), Params(figure_views=3))
    dis = reprojection_disagreement(tmp_path / "out" / "depth", tmp_path / "s" / "cameras", 0.5)
    print("dtu scan24", dis)
    assert dis["median_rel"] < 0.005 and dis["pairs_pixels"] > 100_000


def test_inputs_checked_in_one_line(tmp_path):
    make_scene(tmp_path / "s", n_views=3, size=32)
    idx = json.loads((tmp_path / "s" / "cameras" / "index.json").read_text())
    idx["cameras"][1]["width"] = 40
    (tmp_path / "s" / "cameras" / "index.json").write_text(json.dumps(idx))
    with pytest.raises(StageInputError, match=r"v001.png: image is 32x32 but camera v001 is 40x32"):
        run(_ctx(tmp_path, tmp_path / "s"), Params(figure_views=0))
    with pytest.raises(StageInputError, match="the scene has no GT depth"):
        (tmp_path / "s" / "gt" / "index.json").write_text(json.dumps(
            {"schema": "gt", "available": False, "mesh": None, "cameras": None}))
        idx["cameras"][1]["width"] = 32
        (tmp_path / "s" / "cameras" / "index.json").write_text(json.dumps(idx))
        run(_ctx(tmp_path, tmp_path / "s"), Params(backend="gt", figure_views=0))
