"""evaluate: exact-answer tests of distances, DTU/T&T metrics, Sim(3)+ICP alignment, pose and depth
errors, and the stage run on a tiny posed scene built from an icosphere."""
from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from runner.context import StageContext, StageInputError
from stages.common.align import similarity_matrix
from stages.common.cameras import Camera, write_camera_set
from stages.common.io import write_exr, write_json, write_mask, write_ply
from stages.common.render import icosphere, orbit_views, rasterize
from stages.evaluate import Params, evaluate, run
from stages.evaluate.align import icp_refine, transform
from stages.evaluate.distances import (brute_force_distance, closest_point_on_triangles, closest_points,
                                       mesh_distance, radius_thin, sample_surface)
from stages.evaluate.geometry import compare_meshes
from stages.evaluate.poses import camera_alignment, match_cameras, pose_errors

FAST = dict(spacing_rel=0.02, max_dist_rel=0.1)


def test_point_triangle_distance_matches_independent_reference():
    rng = np.random.default_rng(0)
    A, B, C = rng.normal(size=(3, 20000, 3))
    P = rng.normal(size=(20000, 3)) * 2
    d = np.linalg.norm(P - closest_point_on_triangles(P, A, B, C), axis=1)
    n = np.cross(B - A, C - A)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = ((P - A) * n).sum(1)
    X = P - h[:, None] * n
    inside = np.all([((np.cross(E - S, X - S)) * n).sum(1) >= 0 for S, E in ((A, B), (B, C), (C, A))], 0)

    def seg(S, E):
        t = np.clip(((P - S) * (E - S)).sum(1) / ((E - S) ** 2).sum(1), 0, 1)
        return np.linalg.norm(P - (S + (E - S) * t[:, None]), axis=1)
    ref = np.where(inside, np.abs(h), np.minimum(np.minimum(seg(A, B), seg(B, C)), seg(C, A)))
    assert np.abs(d - ref).max() < 1e-9


def test_mesh_distance_equals_brute_force_and_caps():
    v, f = icosphere(2)
    rng = np.random.default_rng(1)
    P = rng.normal(size=(1500, 3)) * rng.random((1500, 1)) * 1.6
    ref = brute_force_distance(P, v, f)
    d = mesh_distance(P, v, f, cap=10.0)
    assert np.abs(d - ref).max() < 1e-6 * ref.max()      # vcglib returns float32 distances
    d2 = mesh_distance(P, v, f, cap=0.2)
    near = ref < 0.2 - 1e-6
    assert np.abs(d2[near] - ref[near]).max() < 1e-7 and np.all(np.isinf(d2[ref > 0.2 + 1e-6]))
    q, dq = closest_points(P[near], v, f, cap=0.2)
    assert np.allclose(np.linalg.norm(P[near] - q, axis=1), ref[near], atol=1e-9)


def test_radius_thinning_is_dtu_sequential_order():
    rng = np.random.default_rng(2)
    y = rng.random((2000, 3))
    kept = radius_thin(y, 0.06, np.random.default_rng(5))
    prio = np.random.default_rng(5).permutation(len(y))
    from scipy.spatial import cKDTree
    tree, alive, seq = cKDTree(y), np.ones(len(y), bool), []
    for i in np.argsort(prio):
        if alive[i]:
            seq.append(i)
            alive[tree.query_ball_point(y[i], 0.06)] = False
    assert np.array_equal(np.sort(seq), kept)
    assert cKDTree(y[kept]).query(y[kept], k=2)[0][:, 1].min() > 0.06


def test_identical_meshes_give_zero_and_f1_one():
    v, f = icosphere(4)
    m, _ = compare_meshes(v, f, v, f, 1.0, **FAST)
    assert m["chamfer_rel"] < 1e-4 * 1e-2      # GT-vs-GT floor far below 0.01% of the radius
    assert m["f1"] == 1.0 and m["fscore"]["0.01"]["f1"] == 1.0


@pytest.mark.parametrize("e", [0.004, 0.02])
def test_scaled_sphere_chamfer_is_e_r(e):
    v, f = icosphere(4, radius=2.0)
    m, _ = compare_meshes(v * (1 + e), f, v, f, 2.0, **FAST)
    # faces of a level-4 icosphere sit at ~0.99 r: the offset between the two is e * 0.99 r
    assert m["chamfer"] == pytest.approx(e * 2.0, rel=0.02)
    assert m["accuracy"] == pytest.approx(m["completeness"], rel=0.02)
    expect_f1 = 1.0 if e * 2.0 * 0.995 < 0.005 * 2.0 else 0.0
    assert m["f1"] == expect_f1


def test_half_missing_mesh_hurts_completeness_not_accuracy():
    v, f = icosphere(4)
    top = f[v[f].mean(1)[:, 2] > 0]
    m, _ = compare_meshes(v, top, v, f, 1.0, **FAST)
    assert m["accuracy"] < 1e-9 and m["precision"] == 1.0
    # DTU drops distances beyond max_dist (0.1 r): only the band near the cut counts ...
    assert m["completeness"] > 0.003 and 0.45 < m["recall"] < 0.56
    assert 0.4 < m["completeness_outlier_share"] < 0.5
    # ... while the clamped variant charges every missing point max_dist
    assert m["chamfer_clamped_rel"] == pytest.approx(0.5 * (0.1 * m["completeness_outlier_share"]
                                                            + m["completeness"] * (1 - m["completeness_outlier_share"])), rel=1e-6)


def _posed_cameras(n=10, radius=1.0, size=96):
    views = orbit_views(np.zeros(3), radius, n, width=size, height=size, elevation_deg=25)
    views += orbit_views(np.zeros(3), radius, n // 2, width=size, height=size, elevation_deg=-30)
    return [Camera(f"v{i:02d}", v.width, v.height, v.K, v.cam_from_world) for i, v in enumerate(views)]


def _move(cams, S):
    """Cameras expressed in the frame x' = S^-1 x (S: gt_from_rec similarity)."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    out = []
    for c in cams:
        E = c.cam_from_world @ S / s
        E[3] = [0, 0, 0, 1]
        out.append(Camera(c.id, c.width, c.height, c.K, E))
    return out


def _known_sim3():
    return similarity_matrix(1.7, cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0], np.array([0.4, -1.0, 2.0]))


def test_sim3_from_cameras_recovers_known_transform_and_pose_errors():
    gt = _posed_cameras()
    S = _known_sim3()
    est = _move(gt, S)
    # one wild camera: the trimmed fit must ignore it
    bad = est[0].cam_from_world.copy()
    bad[:3, 3] += 0.7
    est[0] = Camera(est[0].id, est[0].width, est[0].height, est[0].K, bad)
    pairs = match_cameras(est, gt)
    M, inl = camera_alignment(pairs)
    assert np.abs(M - S).max() < 1e-8 and not inl[0]
    pe = pose_errors(pairs, M, 1.0)
    assert pe["rot_deg_median"] < 1e-6 and pe["center_err_rel_median"] < 1e-8
    assert pe["views"][0]["center_err_rel"] > 0.1


def test_icp_recovers_small_rigid_offset():
    v, f = icosphere(3)
    v = v * np.array([1.0, 0.8, 0.6])            # an ellipsoid so rotations are observable
    D = similarity_matrix(1.0, cv2.Rodrigues(np.array([0.02, -0.015, 0.01]))[0], np.array([0.01, -0.02, 0.015]))
    pts, _ = sample_surface(v, f, 3000, np.random.default_rng(4))
    rec_pts = transform(pts, np.linalg.inv(D))      # reconstruction frame = GT moved by D^-1
    M, info = icp_refine(rec_pts, v, f, np.eye(4), max_dist=0.2, iters=40)
    assert np.abs(M - D).max() < 2e-4, (M, D)
    assert info["rms_after"] < 1e-3 < info["rms_before"]


def _scene(tmp, S, prior_noise=0.0, with_mesh=True):
    """GT folder (mesh, cameras, depth, masks) + estimated cameras/depth/mesh in a rec frame."""
    v, f = icosphere(4, radius=0.5)
    v = v * np.array([1.0, 0.9, 0.7])
    gt_cams = _posed_cameras(radius=0.5)
    gt = tmp / "gt"
    gt.mkdir()
    write_ply(gt / "mesh.ply", v, f)
    write_camera_set(gt, gt_cams, np.eye(4))
    (gt / "index.json").rename(gt / "cameras.json")
    dep, msk = [], []
    est_cams = _move(gt_cams, S)
    wfu = similarity_matrix(2.0, np.eye(3), np.array([0.1, 0.2, 0.3]))   # unit -> rec world
    ddir = tmp / "depth"
    ddir.mkdir()
    entries = []
    rng = np.random.default_rng(6)
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    for c in gt_cams:
        _, _, z = rasterize(v, f, c.K, c.cam_from_world, c.width, c.height)
        z = np.where(np.isfinite(z), z, 0).astype(np.float32)
        write_exr(gt / f"{c.id}_depth.exr", z)
        write_mask(gt / f"{c.id}_mask.png", z > 0)
        dep.append({"id": c.id, "file": f"{c.id}_depth.exr"})
        msk.append({"id": c.id, "file": f"{c.id}_mask.png"})
        prior = z / s / 2.0 * (1 + prior_noise * rng.standard_normal(z.shape))
        conf = np.where(np.arange(z.size).reshape(z.shape) % 4 == 0, 0.2, 0.9).astype(np.float32)
        write_exr(ddir / f"{c.id}.exr", prior.astype(np.float32))
        write_exr(ddir / f"{c.id}_conf.exr", conf)
        entries.append({"id": c.id, "depth": f"{c.id}.exr", "confidence": f"{c.id}_conf.exr",
                        "width": c.width, "height": c.height})
    write_json(ddir / "index.json", {"schema": "depth_set", "frame": "unit", "units": "unit sphere",
                                     "depths": entries})
    write_json(gt / "index.json", {"schema": "gt", "available": True, "mesh": "mesh.ply",
                                   "cameras": "cameras.json", "depths": dep, "masks": msk,
                                   "radius": 0.5, "center": [0, 0, 0]})
    write_camera_set(tmp / "cams", est_cams, wfu)
    mdir = tmp / "mesh"
    mdir.mkdir()
    write_ply(mdir / "mesh.ply", transform(v, np.linalg.inv(S)), f)
    write_json(mdir / "index.json", {"schema": "mesh", "file": "mesh.ply", "frame": "world",
                                     "vertices": len(v), "faces": len(f)})
    inputs = {"gt": gt, "cameras": tmp / "cams", "depth": ddir, "mesh": mdir if with_mesh else None,
              "sdf": None, "masks": None}
    return inputs


def _validate(doc: dict, schema: str) -> None:
    import jsonschema
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    jsonschema.validate(doc, json.loads((root / f"data_schemas/{schema}.schema.json").read_text()))


def test_stage_on_posed_scene_aligns_and_scores_perfectly(tmp_path):
    inputs = _scene(tmp_path, _known_sim3())
    ctx = StageContext.for_test(tmp_path, inputs=inputs, outputs=["metrics", "figures"])
    run(ctx, Params(spacing_rel=0.02, icp_points=3000))
    m = json.loads((tmp_path / "out/metrics/metrics.json").read_text())
    _validate(m, "metrics")
    _validate(json.loads((tmp_path / "out/figures/index.json").read_text()), "figures")
    assert m["has_gt"] and m["alignment"]["mode"] == "cameras+icp"
    # ICP against GT samples (point-to-plane) may move a perfect alignment by ~1e-5 of the scale
    assert np.abs(np.array(m["gt_from_rec"]) - _known_sim3()).max() < 1e-4
    assert m["chamfer_rel"] < 2e-5 and m["f1"] == 1.0
    assert m["pose"]["rot_deg_max"] < 1e-5
    d = m["depth"]
    assert d["absrel_median"] < 1e-5 and d["coverage"] == pytest.approx(0.75, abs=0.01)
    assert d["absrel_all_median"] < 1e-5
    figs = json.loads((tmp_path / "out/figures/index.json").read_text())["figures"]
    assert {g["file"] for g in figs} >= {"distance_hist.png", "error_points.png", "pose_errors.png"}
    assert all((tmp_path / "out/figures" / g["file"]).stat().st_size > 1000 for g in figs)
    took = json.loads((tmp_path / "out/timings.json").read_text())        # how long: beside, not inside
    assert {"icp_s", "geometry_s", "total_s"} <= set(took) and "timings" not in m
    from runner.files import folder_digest                 # the same inputs: the same bytes (the report stays cached)
    ctx2 = StageContext.for_test(tmp_path / "again", inputs=inputs, outputs=["metrics", "figures"])
    run(ctx2, Params(spacing_rel=0.02, icp_points=3000))
    for out in ("metrics", "figures"):
        assert folder_digest(ctx.output(out))[0] == folder_digest(ctx2.output(out))[0], out


def test_depth_block_measures_prior_noise(tmp_path):
    inputs = _scene(tmp_path, _known_sim3(), prior_noise=0.01, with_mesh=False)
    m = evaluate(inputs["gt"], tmp_path / "m", tmp_path / "f", Params(), cameras=inputs["cameras"],
                 depth=inputs["depth"])
    # |N(0, 0.01)| has median 0.01 * 0.6745 and mean 0.01 * 0.7979
    assert m["depth"]["absrel_median"] == pytest.approx(0.006745, rel=0.05)
    assert m["depth"]["absrel_mean"] == pytest.approx(0.007979, rel=0.05)
    assert m["chamfer"] is None and m["has_gt"] is True


def test_no_gt_writes_nulls(tmp_path):
    gt = tmp_path / "gt"
    gt.mkdir()
    write_json(gt / "index.json", {"schema": "gt", "available": False, "mesh": None, "cameras": None})
    sdf = tmp_path / "sdf"
    sdf.mkdir()
    write_json(sdf / "index.json", {"schema": "sdf_model", "weights": "model.pt", "config": {},
                                    "heldout": {"psnr": {"v1": 30.5, "v2": 29.5}, "mean_psnr": 30.0}})
    m = evaluate(gt, tmp_path / "m", tmp_path / "f", sdf=sdf)
    assert m["psnr"] == 30.0 and m["heldout"]["psnr"]["v2"] == 29.5
    _validate(json.loads((tmp_path / "m/metrics.json").read_text()), "metrics")
    assert m["has_gt"] is False and all(m[k] is None for k in ("chamfer", "f1", "chamfer_rel", "pose"))
    assert json.loads((tmp_path / "f/index.json").read_text())["figures"] == []


def test_explicit_camera_alignment_without_gt_cameras_fails_clearly(tmp_path):
    inputs = _scene(tmp_path, _known_sim3())
    idx = json.loads((inputs["gt"] / "index.json").read_text())
    idx["cameras"] = None
    write_json(inputs["gt"] / "index.json", idx)
    with pytest.raises(StageInputError, match="evaluate.align"):
        evaluate(inputs["gt"], tmp_path / "m", tmp_path / "f", Params(align="cameras"),
                 cameras=inputs["cameras"], mesh=inputs["mesh"])


@pytest.mark.slow
def test_one_million_points_timing():
    v, f = icosphere(6)
    P, _ = sample_surface(v, f, 1_000_000, np.random.default_rng(0))
    P += np.random.default_rng(1).normal(size=P.shape) * 0.002
    t0 = time.monotonic()
    d = mesh_distance(P, v, f, cap=0.1)
    dt = time.monotonic() - t0
    print(f"1M point-to-surface distances on {len(f)} faces: {dt:.1f} s")
    assert np.isfinite(d).all() and dt < 60


def test_mask_culling_removes_floaters_outside_all_masks():
    v, f = icosphere(3)
    blob_v, blob_f = icosphere(1, 0.2)
    rv = np.concatenate([v, blob_v + [1.5, 0, 0]])
    rf = np.concatenate([f, blob_f + len(v)])
    views = []
    for c in _posed_cameras(radius=2.0, size=64):      # wide views: the floater is in every image
        fid, _, _ = rasterize(v, f, c.K, c.cam_from_world, c.width, c.height)
        views.append((c.K, c.cam_from_world, np.where(fid >= 0, 255, 0).astype(np.uint8)))
    raw, _ = compare_meshes(rv, rf, v, f, 1.0, **FAST)
    cut, _ = compare_meshes(rv, rf, v, f, 1.0, cull_views=views, cull_dilate_px=2, **FAST)
    assert raw["precision"] < 0.97 and cut["precision"] == 1.0
    assert cut["sampling"]["rec_points_culled"] == raw["sampling"]["rec_points"] - cut["sampling"]["rec_points"] > 0


def test_mask_set_culling_in_the_reconstruction_frame(tmp_path):
    S = _known_sim3()
    inputs = _scene(tmp_path, S)
    gi = json.loads((inputs["gt"] / "index.json").read_text())
    ms = tmp_path / "masks"
    ms.mkdir()
    ents = []
    for e in gi["masks"]:
        (ms / e["file"]).write_bytes((inputs["gt"] / e["file"]).read_bytes())
        ents.append({"id": e["id"], "file": e["file"], "width": 96, "height": 96})
    write_json(ms / "index.json", {"schema": "mask_set", "foreground_value": 255, "masks": ents})
    gi["masks"] = None
    write_json(inputs["gt"] / "index.json", gi)
    from stages.common.io import read_ply
    v, f, _ = read_ply(inputs["mesh"] / "mesh.ply")
    bv, bf = icosphere(1, 0.03)
    floater = transform(bv + [0, 0, 0.5], np.linalg.inv(S))        # above the object, in the rec frame
    write_ply(inputs["mesh"] / "mesh.ply", np.concatenate([v, floater]), np.concatenate([f, bf + len(v)]))
    p = Params(spacing_rel=0.02, icp_points=2000, cull_dilate_rel=0.0)
    raw = evaluate(inputs["gt"], tmp_path / "m0", tmp_path / "f0", Params(**{**p.__dict__, "cull_masks": False}),
                   mesh=inputs["mesh"], cameras=inputs["cameras"])
    cut = evaluate(inputs["gt"], tmp_path / "m1", tmp_path / "f1", p, mesh=inputs["mesh"],
                   cameras=inputs["cameras"], masks=ms)
    assert cut["culled_by"] == "mask_set" and cut["sampling"]["rec_points_culled"] > 0
    assert raw["precision"] < 0.999 and cut["precision"] == 1.0


def _with_far_slab(v, f, z=6.0, half=300.0):
    """The mesh plus a huge square two-triangle slab far above it (a room the reconstruction also holds)."""
    s = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return np.concatenate([v, s]), np.concatenate([f, np.array([[0, 1, 2], [0, 2, 3]]) + len(v)])


def test_crop_scores_only_inside_the_sphere():
    v, f = icosphere(4)
    rv, rf = _with_far_slab(v, f)
    m, _ = compare_meshes(rv, rf, v, f, 1.0, crop=(np.zeros(3), 1.2), **FAST)
    assert m["chamfer_rel"] < 1e-6 and m["f1"] == 1.0
    assert m["crop"]["radius"] == 1.2 and m["crop"]["rec_faces"] == len(f) and m["crop"]["rec_faces_total"] == len(rf)
    assert m["sampling"]["spacing_raised"] is None
    # the crop is exact: a GT that holds more (a table top) only counts inside the sphere
    tv, tf = _with_far_slab(v, f, z=-0.5, half=3.0)
    m2, arr = compare_meshes(v, f, tv, tf, 1.0, crop=(np.zeros(3), 1.0), **FAST)
    assert (np.linalg.norm(arr["gt_points"], axis=1) <= 1.0 + 1e-12).all()
    assert 0.0 < m2["recall"] < 1.0                       # the disc inside the sphere is missing in rec


def test_oversized_reconstruction_raises_the_spacing_instead_of_failing():
    v, f = icosphere(4)
    rv, rf = _with_far_slab(v, f)
    m, _ = compare_meshes(rv, rf, v, f, 1.0, max_points=20_000, **FAST)   # no crop: the slab sets the budget
    assert m["sampling"]["spacing_raised"]["to"] > 1.0 and m["chamfer"] is not None
    big, bf = icosphere(4, radius=0.999)                                # inside the crop: a lot of area
    m, _ = compare_meshes(np.concatenate([v, big]), np.concatenate([f, bf + len(v)]), v, f, 1.0,
                          crop=(np.zeros(3), 1.5), max_points=20_000, **FAST)
    r = m["sampling"]["spacing_raised"]
    assert r is not None and r["from"] == pytest.approx(0.02) and r["to"] > 0.02
    assert m["sampling"]["spacing"] == r["to"] and m["precision"] == 1.0


def test_stage_crops_to_the_gt_eval_sphere_and_never_fails_on_a_room(tmp_path):
    S = _known_sim3()
    inputs = _scene(tmp_path, S)
    from stages.common.io import read_ply
    v, f, _ = read_ply(inputs["mesh"] / "mesh.ply")
    gv, gf, _ = read_ply(inputs["gt"] / "mesh.ply")
    rv, rf = _with_far_slab(*(transform(gv, np.eye(4)), gf), z=3.0, half=200.0)   # in the GT frame
    write_ply(inputs["mesh"] / "mesh.ply", transform(rv, np.linalg.inv(S)), rf)
    p = Params(spacing_rel=0.02, icp_points=3000, cull_masks=False)
    kw = dict(mesh=inputs["mesh"], cameras=inputs["cameras"])
    # no eval_sphere: cropped to the GT bounding sphere x 1.5; a tight sample budget: coarser, recorded
    m = evaluate(inputs["gt"], tmp_path / "m0", tmp_path / "f0", Params(**{**p.__dict__, "max_points": 2000}), **kw)
    _validate(m, "metrics")
    assert m["crop"]["source"] == "gt bounding sphere x 1.5" and m["crop"]["radius"] == pytest.approx(0.75)
    assert m["sampling"]["spacing_raised"]["to"] > m["sampling"]["spacing_raised"]["from"]
    assert any("spacing raised" in n for n in m["notes"]) and m["chamfer_rel"] < 1e-3 and m["f1"] == 1.0
    # with an eval_sphere in the GT index: that sphere, scored like the GT alone
    gi = json.loads((inputs["gt"] / "index.json").read_text())
    gi["eval_sphere"] = {"center": [0.0, 0.0, 0.0], "radius": 0.55}
    write_json(inputs["gt"] / "index.json", gi)
    _validate(gi, "gt")
    m = evaluate(inputs["gt"], tmp_path / "m1", tmp_path / "f1", p, **kw)
    assert m["crop"]["source"] == "gt eval_sphere" and m["crop"]["radius"] == 0.55
    assert m["chamfer_rel"] < 2e-5 and m["f1"] == 1.0 and m["sampling"]["spacing_raised"] is None
    # the GT has masks, but with an eval_sphere the sphere decides what is scored: no mask culling
    m = evaluate(inputs["gt"], tmp_path / "m2", tmp_path / "f2", Params(spacing_rel=0.02, icp_points=3000), **kw)
    assert m["culled_by"] is None and m["chamfer_rel"] < 2e-5
