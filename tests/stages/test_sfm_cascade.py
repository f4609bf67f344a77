"""sfm cascade: logged retries, merging, retrieval matching, failure lines; slow tests print the issue's figures.

The slow tests render built-in objects with exact cameras and print one ``[name]`` line each:
registered count, how many of those lie within 5 deg of their true rotation, median rotation error
after Sim(3) alignment, the tries and the stage's wall time. A registered image counts towards a
target only when its pose is right (within 5 deg): a wrong pose is worse than none downstream.
"""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import resource
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import stages.sfm as sfm
from runner.context import StageInputError
from stages.common.align import rotation_error_deg
from stages.common.cameras import Camera
from stages.ingest.objects import BUILTIN_OBJECTS, THIN_OBJECTS
from stages.sfm import cascade, colmap, learned
from bench.sfm import pose_summary, synthetic_image_set
from tests.stages.test_sfm import run_stage


# -- fast: pycolmap's synthetic datasets (no images), one second each --------------------------
def synthetic_db(db: Path, frames: int = 12, points: int = 25, seed: int = 0) -> pycolmap.Reconstruction:
    """A database of matched, verified keypoints of ``points`` points seen by all ``frames`` images of
    one known PINHOLE camera (pycolmap.synthesize_dataset); returns the ground-truth model."""
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig, o.num_points3D = 1, 1, frames, points
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_width, o.camera_height, o.camera_params = 640, 480, [500.0, 500.0, 320.0, 240.0]
    o.camera_has_prior_focal_length = True
    pycolmap.set_random_seed(seed)
    d = pycolmap.Database.open(db)
    try:
        return pycolmap.synthesize_dataset(o, d)
    finally:
        d.close()


def _names(rec: pycolmap.Reconstruction) -> tuple[str, ...]:
    return tuple(sorted(rec.images[i].name for i in rec.reg_image_ids()))


def _max_rotation_error(rec: pycolmap.Reconstruction, gt: pycolmap.Reconstruction) -> float:
    """Largest rotation error after aligning the first image's rotation (rotations only)."""
    R = {rec.images[i].name: rec.images[i].cam_from_world().rotation.matrix() for i in rec.reg_image_ids()}
    G = {gt.images[i].name: gt.images[i].cam_from_world().rotation.matrix() for i in gt.reg_image_ids()}
    n0 = sorted(R)[0]
    A = R[n0].T @ G[n0]
    return max(rotation_error_deg(R[n] @ A, G[n]) for n in R)


def _prepared_work(tmp: Path, points: int = 25) -> tuple[Path, pycolmap.Reconstruction]:
    work = tmp / "colmap"
    work.mkdir()
    gt = synthetic_db(work / "database.db", points=points)
    for step in ("extract", "match"):  # features and matches are in place: the cascade only maps
        colmap.mark_done(work, step)
    return work, gt


def test_cascade_relaxes_thresholds_after_a_failed_first_try_and_stops(tmp_path):
    """25 points per pair: COLMAP's 30-inlier absolute-pose threshold registers nothing, the relaxed
    try registers all 12 and ends the cascade (global and merge never run); a rerun resumes."""
    work, gt = _prepared_work(tmp_path)
    plan = cascade.Plan(("first", "relaxed", "global", "merge"), 0.95)
    res = cascade.run_cascade(tmp_path, [colmap.CameraGroup(_names(gt))], work, colmap.SfmOptions(num_threads=1), plan)
    steps = [(a.step, a.registered) for a in res.attempts]
    assert steps[0][0] == "first" and steps[0][1] < 12 and steps[1] == ("relaxed", 12) and len(steps) == 2, steps
    assert res.attempts[res.chosen].step == "relaxed" and len(res.registered) == 12 and res.unregistered == []
    assert _max_rotation_error(res.reconstruction, gt) < 0.01
    line = res.attempts[1].line()
    assert "relaxed" in line and "12 of 12 registered" in line and " s" in line
    again = cascade.run_cascade(tmp_path, [colmap.CameraGroup(_names(gt))], work, colmap.SfmOptions(num_threads=1), plan)
    assert [a.step for a in again.attempts] == ["first", "relaxed"] and "refine_s" in again.timings
    assert again.attempts == res.attempts and len(again.registered) == 12


def test_global_mapper_try_and_skipped_steps_are_logged(tmp_path):
    work, gt = _prepared_work(tmp_path)
    plan = cascade.Plan(("first", "wider", "merge", "global"), 0.95)
    res = cascade.run_cascade(tmp_path, [colmap.CameraGroup(_names(gt))], work, colmap.SfmOptions(num_threads=1), plan)
    by = {a.step: a for a in res.attempts}
    assert by["wider"].skipped == "matching is exhaustive already" and by["merge"].skipped
    assert "skipped" in by["wider"].line() and by["global"].registered == 12 and by["global"].median_error_px < 0.01
    assert _max_rotation_error(res.reconstruction, gt) < 0.05


def test_merge_joins_partial_models_that_share_images(tmp_path):
    """Two overlapping halves (images 0-7 and 4-11), one moved by a similarity: merged into one model
    of 12 images with the ground-truth rotations."""
    work, gt = _prepared_work(tmp_path, points=60)
    names = _names(gt)
    a, b = pycolmap.Reconstruction(gt), pycolmap.Reconstruction(gt)
    for rec, drop in ((a, names[8:]), (b, names[:4])):
        for i in list(rec.reg_image_ids()):
            if rec.images[i].name in drop:
                rec.deregister_frame(rec.images[i].frame_id)
    q = np.array([0.1, 0.2, 0.3, 0.9]) / np.linalg.norm([0.1, 0.2, 0.3, 0.9])
    b.transform(pycolmap.Sim3d(2.0, pycolmap.Rotation3d(q), np.array([1.0, -2.0, 3.0])))
    merged = colmap.merge_models([a, b], work / "database.db", tmp_path, tmp_path / "merge", colmap.SfmOptions(num_threads=1))
    assert merged is not None and merged.num_reg_images() == 12 and merged.num_points3D() > 50
    assert _max_rotation_error(merged, gt) < 0.01
    # models that share fewer than 3 images are left alone
    c = pycolmap.Reconstruction(gt)
    for i in list(c.reg_image_ids()):
        if c.images[i].name not in names[10:]:
            c.deregister_frame(c.images[i].frame_id)
    assert colmap.merge_models([a, c], work / "database.db", tmp_path, tmp_path / "m2", colmap.SfmOptions()) is None


def test_continue_mapping_registers_the_images_a_model_left_out(tmp_path):
    """A model of 9 of 12 images (3 de-registered): their pairs are matched again in a copy of the
    database and pycolmap's mapper, continued from the model, registers all 12 at the true rotations;
    the other pairs keep their matches."""
    work, gt = _prepared_work(tmp_path, points=60)
    names = _names(gt)
    start = pycolmap.Reconstruction(gt)
    for i in list(start.reg_image_ids()):
        if start.images[i].name in names[9:]:
            start.deregister_frame(start.images[i].frame_id)
    assert start.num_reg_images() == 9
    opts = colmap.SfmOptions(num_threads=1, match_max_ratio=0.85, verify_min_inlier_ratio=0.1,
                             thresholds=colmap.RELAXED)
    rec, db2, pairs = colmap.continue_mapping(start, work / "database.db", tmp_path, tmp_path / "left", opts)
    assert pairs == 3 * 11 - 3 and db2.parent == tmp_path / "left" and (work / "database.db").exists()
    assert rec is not None and rec.num_reg_images() == 12 and _max_rotation_error(rec, gt) < 0.05


def test_refine_drops_images_the_outlier_filter_leaves_with_too_few_points(tmp_path):
    """One image observes only 14 of 60 points and 6 of those are gross outliers: the outlier filter
    deletes them, and the image, left with fewer than 12 points, is de-registered instead of keeping
    a pose that the bundle adjustment no longer constrains; every other image stays."""
    rec = synthetic_db(tmp_path / "database.db", points=60)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5
    pycolmap.synthesize_noise(noise, rec)
    weak = sorted(rec.reg_image_ids())[3]
    seen = [k for k, p2 in enumerate(rec.images[weak].points2D) if p2.has_point3D()]
    for k in seen[14:]:
        rec.delete_observation(weak, k)
    for k in seen[:6]:  # moved points: large errors in every image that sees them
        pid = rec.images[weak].points2D[k].point3D_id
        rec.points3D[pid].xyz = rec.points3D[pid].xyz + 0.5
    assert rec.images[weak].num_points3D == 14
    out = colmap.refine(rec, colmap.SfmOptions(num_threads=1), fixed=True)
    assert weak not in set(rec.reg_image_ids()) and rec.num_reg_images() == 11, out
    assert out["refine_dropped_images"] == 1 and out["refine_removed_points"] >= 6
    assert min(rec.images[i].num_points3D for i in rec.reg_image_ids()) >= 12


def _turned(rec: pycolmap.Reconstruction, ids, deg: float, about_centre: bool) -> None:
    """Turn the poses of images ``ids`` by ``deg`` about the x axis: each about its own centre
    (``about_centre``; its relative poses to every other image change) or all together about the
    world origin (their poses among themselves stay, those to the rest change)."""
    q = pycolmap.Rotation3d(np.array([math.sin(math.radians(deg) / 2), 0.0, 0.0, math.cos(math.radians(deg) / 2)]))
    turn = pycolmap.Rigid3d(q, np.zeros(3))
    for i in ids:
        im = rec.images[i]
        c = im.projection_center()
        pose = turn * im.cam_from_world() if about_centre else im.cam_from_world() * turn.inverse()
        if about_centre:  # keep the centre where it was
            pose = pycolmap.Rigid3d(pose.rotation, -(pose.rotation.matrix() @ c))
        rec.frames[im.frame_id].set_cam_from_world(im.camera_id, pose)


def test_epipolar_check_de_registers_images_their_verified_pairs_contradict(tmp_path):
    """pycolmap's synthetic model and its verified pairs: every pair agrees with the true poses. One
    image turned 30 deg about its own centre (the vase's top view posed on a few near-planar points
    took a pose 36-44 deg off that those points fit): all its pairs contradict it and it alone is
    de-registered. Three images turned 40 deg together about the origin (the totem's global model
    posed 4 images apart): they agree among themselves, their pairs to the rest contradict, and the
    three are de-registered; an image whose only checked pair contradicts one of them stays."""
    gt = synthetic_db(tmp_path / "database.db", points=60)
    db = tmp_path / "database.db"
    checks, tol = colmap.epipolar_checks(gt, db)
    assert tol == colmap.EPIPOLAR_MIN_PX and len(checks) == 66 and {c.verdict for c in checks} == {"agrees"}
    assert colmap.inconsistent_images(checks) == []
    ids = sorted(gt.reg_image_ids())
    one = pycolmap.Reconstruction(gt)
    _turned(one, [ids[4]], 30.0, about_centre=True)
    checks, _ = colmap.epipolar_checks(one, db)
    assert {c.verdict for c in checks if one.images[ids[4]].name in (c.a, c.b)} == {"contradicts"}
    assert {c.verdict for c in checks if one.images[ids[4]].name not in (c.a, c.b)} == {"agrees"}
    assert colmap.drop_inconsistent_images(one, db) == [one.images[ids[4]].name]
    assert sorted(one.reg_image_ids()) == ids[:4] + ids[5:]
    group = pycolmap.Reconstruction(gt)
    _turned(group, ids[:3], 40.0, about_centre=False)
    checks, _ = colmap.epipolar_checks(group, db)
    names = {group.images[i].name for i in ids[:3]}
    assert all((c.verdict == "agrees") == ((c.a in names) == (c.b in names)) for c in checks)
    assert colmap.drop_inconsistent_images(group, db) == sorted(names) and group.num_reg_images() == 9
    # group rule: only groups contradicted by the largest go; an image linked only to them stays
    P = colmap.PairCheck
    checks = [P("a", "b", 50, 1.0, None, "agrees"), P("b", "c", 50, 1.0, None, "agrees"),
              P("c", "a", 50, 1.0, None, "agrees"), P("x", "y", 40, 1.0, None, "agrees"),
              P("x", "a", 30, 0.1, 0.9, "contradicts"), P("z", "y", 30, 0.1, 0.9, "contradicts"),
              P("q", "b", 99, 0.1, 0.1, "unclear")]
    assert colmap.inconsistent_images(checks) == ["x", "y"]
    # per image: agreeing pairs under half of its checked inlier matches
    checks += [P("w", "a", 20, 1.0, None, "agrees"), P("w", "c", 30, 0.2, 0.9, "contradicts")]
    assert colmap.inconsistent_images(checks) == ["x", "y", "w"]
    assert colmap.inconsistent_images(checks, weak={"x", "y"}) == ["x", "y"]   # w's pose is well supported


def test_retrieval_matches_a_subset_of_pairs_with_a_vocabulary_of_the_scenes_own_descriptors(tmp_path):
    """Retrieval: a vocabulary tree built from the database (nothing downloaded), each image matched
    with its nearest images only; the pair graph is linked."""
    db = tmp_path / "database.db"
    synthetic_db(db, frames=16, points=200)
    d = pycolmap.Database.open(db)
    d.clear_matches()
    d.clear_two_view_geometries()
    d.close()
    colmap.match(db, colmap.SfmOptions(matching="retrieval", retrieval_neighbors=4, num_threads=1), tmp_path)
    assert (tmp_path / "vocab_tree.bin").exists()
    d = pycolmap.Database.open(db)
    pairs = d.num_matched_image_pairs()
    d.close()
    assert 16 * 4 / 2 <= pairs < 16 * 15 / 2, pairs


def test_graph_groups():
    assert colmap.graph_groups(5, [(0, 1), (1, 2), (3, 4)]) == [[0, 1, 2], [3, 4]]
    assert colmap.graph_groups(3, []) == [[0], [1], [2]]


def _result(groups: list[int], static: int = 0) -> colmap.SfmResult:
    atts = [cascade.Attempt("first", "x", 3, 9, (3, 3, 3), 0.4, 1.0), cascade.Attempt("wider", "x", 0, 9, (), None, 0.0,
                                                                                     "matching is exhaustive already")]
    return colmap.SfmResult(pycolmap.Reconstruction(), [], [], [3, 3, 3], {}, atts,
                            colmap.PairGraph(tuple(groups), 12, static))


def test_failure_reason_blames_the_photos_only_after_exhaustive_matching():
    res = _result([3, 3, 3])
    assert "unrelated scenes" in cascade.failure_reason(res, "exhaustive", 30)
    cut = cascade.failure_reason(res, "retrieval", 30)
    assert "unrelated" not in cut and "retrieval matching (30 nearest images each)" in cut and "exhaustive" in cut
    assert "unrelated" not in cascade.failure_reason(res, "sequential", 30)
    assert "mapper could not chain them" in cascade.failure_reason(_result([9]), "exhaustive", 30)
    assert "no image pair has 15 verified matches" in cascade.failure_reason(_result([1, 1, 1]), "retrieval", 30)
    assert "no camera movement" in cascade.failure_reason(_result([9], static=12), "exhaustive", 30)
    assert cascade.tries_summary(res) == "first 3, wider skipped"


def test_one_static_pair_among_many_views_is_no_evidence_of_a_still_camera():
    """The tower over the sphere: the first try verified 1 pair of 20 views, PLANAR_OR_PANORAMIC; the
    cascade stopped and blamed the photos. Only static pairs that link most images say so."""
    tower = colmap.PairGraph((2,) + (1,) * 18, 1, 1)
    assert not tower.shows_no_movement()
    assert "no camera movement" not in cascade.failure_reason(
        colmap.SfmResult(pycolmap.Reconstruction(), [], [], [], {}, [], tower, 0), "exhaustive", 30)
    assert colmap.PairGraph((9,), 12, 12).shows_no_movement()
    assert colmap.PairGraph((5, 4), 8, 8).shows_no_movement()          # 5 of 9 linked, all static
    assert not colmap.PairGraph((9,), 12, 11).shows_no_movement()      # one pair moves
    assert not colmap.PairGraph((2, 1), 1, 1).shows_no_movement()      # fewer than 3 linked


def test_everything_failing_is_one_line_naming_every_try(tmp_path):
    """Noise images: every try registers nothing; the error lists each try and what it registered."""
    from stages.common.io import write_image_set
    rng = np.random.default_rng(0)
    write_image_set(tmp_path / "in", [f"n{k}" for k in range(4)], [rng.integers(0, 255, (48, 48, 3), np.uint8)] * 4)
    with pytest.raises(StageInputError) as e:
        run_stage(tmp_path, tmp_path / "in", sfm.Params(num_threads=1))
    msg = str(e.value)
    assert "\n" not in msg and "of 4 images registered after 10 tries" in msg, msg
    for step in cascade.DEFAULT_CASCADE:
        assert step in msg, (step, msg)


def tiny_learned_models(tmp: Path, gt: pycolmap.Reconstruction) -> tuple[Path, Path]:
    """ONNX stand-ins in the LightGlue-ONNX layout. Features: image k (every pixel = k) -> the
    ground-truth keypoints of synthetic image k, one-hot descriptors of their 3D point; matcher: the
    best descriptor product per keypoint of the first image."""
    import onnx
    from onnx import TensorProto, helper
    ims = [gt.images[i] for i in sorted(gt.reg_image_ids())]
    pids = sorted(gt.point3D_ids())
    kp = np.zeros((len(ims), len(pids), 2), np.float32)
    for k, im in enumerate(ims):
        for p2 in im.points2D:
            if p2.has_point3D():
                kp[k, pids.index(p2.point3D_id)] = p2.xy
    n, d = len(pids), len(pids)
    f = helper.make_graph([
        helper.make_node("ReduceMean", ["image"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "c255"], ["m255"]), helper.make_node("Round", ["m255"], ["r"]),
        helper.make_node("Cast", ["r"], ["k"], to=TensorProto.INT64),
        helper.make_node("Unsqueeze", ["k", "ax0"], ["k1"]),
        helper.make_node("Gather", ["table", "k1"], ["keypoints"], axis=0),
        helper.make_node("Gather", ["scoretab", "k1"], ["scores"], axis=0),
        helper.make_node("Gather", ["desctab", "k1"], ["descriptors"], axis=0)], "feats",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "H", "W"])],
        [helper.make_tensor_value_info("keypoints", TensorProto.FLOAT, [1, n, 2]),
         helper.make_tensor_value_info("scores", TensorProto.FLOAT, [1, n]),
         helper.make_tensor_value_info("descriptors", TensorProto.FLOAT, [1, n, d])],
        initializer=[helper.make_tensor("c255", TensorProto.FLOAT, [], [255.0]),
                     helper.make_tensor("ax0", TensorProto.INT64, [1], [0]),
                     helper.make_tensor("table", TensorProto.FLOAT, list(kp.shape), kp.ravel().tolist()),
                     helper.make_tensor("scoretab", TensorProto.FLOAT, [len(ims), n], [1.0] * (len(ims) * n)),
                     helper.make_tensor("desctab", TensorProto.FLOAT, [len(ims), n, d],
                                        np.tile(np.eye(n, dtype=np.float32), (len(ims), 1, 1)).ravel().tolist())])
    m = helper.make_graph([
        helper.make_node("Transpose", ["desc1"], ["d1t"], perm=[0, 2, 1]),
        helper.make_node("MatMul", ["desc0", "d1t"], ["sim"]),
        helper.make_node("ArgMax", ["sim"], ["best"], axis=2, keepdims=0),
        helper.make_node("ReduceMax", ["sim"], ["sc"], axes=[2], keepdims=0),
        helper.make_node("Shape", ["best"], ["shp"]),
        helper.make_node("Gather", ["shp", "one"], ["len"], axis=0),
        helper.make_node("Range", ["zero", "len", "one"], ["idx"]),
        helper.make_node("Reshape", ["best", "col"], ["b2"]), helper.make_node("Reshape", ["idx", "col"], ["i2"]),
        helper.make_node("Concat", ["i2", "b2"], ["matches"], axis=1),
        helper.make_node("Reshape", ["sc", "flat"], ["mscores"])], "match",
        [helper.make_tensor_value_info(nm, TensorProto.FLOAT, [1, None, w]) for nm, w in
         (("kpts0", 2), ("kpts1", 2), ("desc0", d), ("desc1", d))],
        [helper.make_tensor_value_info("matches", TensorProto.INT64, [None, 2]),
         helper.make_tensor_value_info("mscores", TensorProto.FLOAT, [None])],
        initializer=[helper.make_tensor("one", TensorProto.INT64, [], [1]),
                     helper.make_tensor("zero", TensorProto.INT64, [], [0]),
                     helper.make_tensor("col", TensorProto.INT64, [2], [-1, 1]),
                     helper.make_tensor("flat", TensorProto.INT64, [1], [-1])])
    paths = tmp / "feats.onnx", tmp / "match.onnx"
    for g, path in zip((f, m), paths):
        onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return paths


def test_learned_try_maps_with_the_users_onnx_features_and_matcher(tmp_path):
    """The learned try: keypoints and matches from ONNX files go into a pycolmap database, pycolmap
    verifies and maps them (here: the exact keypoints of a synthetic scene, so all 12 register)."""
    import cv2
    gt = synthetic_db(tmp_path / "gt.db", points=40)
    names = _names(gt)
    imgs = tmp_path / "images"
    imgs.mkdir()
    for k, nm in enumerate(names):  # image k is flat grey k: the stand-in feature model keys on it
        cv2.imwrite(str(imgs / nm), np.full((480, 640, 3), k, np.uint8))
    feats, matcher = tiny_learned_models(tmp_path, gt)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    plan = cascade.Plan(("learned",), 0.95, learned=learned.LearnedModels(feats, matcher))
    res = cascade.run_cascade(imgs, [colmap.CameraGroup(names, K)], tmp_path / "colmap",
                              colmap.SfmOptions(num_threads=1), plan)
    att = res.attempts[0]
    assert att.step == "learned" and not att.skipped and att.registered == 12, att
    assert _max_rotation_error(res.reconstruction, gt) < 0.05
    d = pycolmap.Database.open(tmp_path / "colmap" / "learned" / "database.db")
    assert d.num_keypoints_for_image(1) == 40 and d.num_matched_image_pairs() == 66
    d.close()


def test_learned_models_are_checked_before_anything_runs(tmp_path):
    from stages.common.io import write_image_set
    write_image_set(tmp_path / "in", ["a", "b", "c"], [np.zeros((32, 32, 3), np.uint8)] * 3)
    with pytest.raises(StageInputError, match=r"sfm.features_onnx: needs sfm.matcher_onnx too"):
        run_stage(tmp_path, tmp_path / "in", sfm.Params(features_onnx="x.onnx"))
    (tmp_path / "bad.onnx").write_text("not onnx")
    with pytest.raises(StageInputError, match=r"sfm.features_onnx model .*bad.onnx: not a loadable ONNX model"):
        run_stage(tmp_path, tmp_path / "in", sfm.Params(features_onnx="bad.onnx", matcher_onnx="bad.onnx"))


def test_auto_matching_is_exhaustive_up_to_the_limit_then_retrieval():
    from stages.common.io import Entry, ImageSet
    def opts(n: int) -> colmap.SfmOptions:
        index = ImageSet(Path("."), tuple(Entry(f"i{k}", f"i{k}.png", 256, 256) for k in range(n)))
        return sfm._options(sfm.Params(), index, "PINHOLE")[0]
    assert opts(150).matching == "exhaustive" and opts(151).matching == "retrieval"
    plan = sfm._options(sfm.Params(target_registered_fraction=0.9), ImageSet(Path("."), (Entry("a", "a.png", 256, 256),)),
                        "PINHOLE")[1]
    assert plan.small_images and plan.target_fraction == 0.9 and plan.steps == cascade.DEFAULT_CASCADE


def test_unknown_cascade_step_is_refused(tmp_path):
    from stages.common.io import write_image_set
    write_image_set(tmp_path / "in", ["a", "b", "c"], [np.zeros((32, 32, 3), np.uint8)] * 3)
    with pytest.raises(StageInputError, match=r"sfm.cascade: unknown step 'tuneed'; use steps from first, wider"):
        run_stage(tmp_path, tmp_path / "in", sfm.Params(cascade=("first", "tuneed")))


def test_even_area_orbit_spreads_views_over_the_sphere():
    from stages.ingest.synthetic import orbit_cameras
    M = orbit_cameras(20, 1, elev_deg=(-90.0, 90.0), even_area=True)
    c = np.array([-m[:3, :3].T @ m[:3, 3] for m in M])
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(c @ c.T, -1, 1))) + 999 * np.eye(20)
    nn = ang.min(1)
    assert nn.min() > 30 and nn.max() < 50 and c[:, 2].min() < -0.9 and c[:, 2].max() > 0.9, np.round(nn)


# -- slow: the targets on rendered objects ---------------------------------------------
def synthetic_input(tmp: Path, obj: str, views: int, res: int, seed: int, **kw) -> dict[str, Camera]:
    return synthetic_image_set(tmp / "in", obj, views, res, seed, **kw)[1]


def _timings(tmp: Path) -> dict:
    """The sfm run's timings.json (no artifact holds timings)."""
    return json.loads((Path(tmp) / "out" / "timings.json").read_text())


def _line(name: str, k: int, n: int, e: dict, stats: dict, tail: str, timings: dict) -> str:
    tries = ", ".join(f"{a['step']} {a['registered']} ({timings['tries_s'][a['step']]:.0f} s)" for a in stats["attempts"])
    return (f"\n[{name}] registered {k}/{n}, {e['within_5deg']} within 5 deg of GT, median rot "
            f"{e['median_rot_deg']:.3f} deg (max {e['max_rot_deg']:.1f}), tries: {tries}; kept {stats['chosen_try']}, {tail}")


def report(name: str, tmp: Path, gt: dict[str, Camera], params: sfm.Params) -> tuple[int, dict, dict, float]:
    """Run the stage; print and return (registered, pose summary, camera_set index, wall s)."""
    cams, _, idx, wall = run_stage(tmp, tmp / "in", params)
    e = pose_summary(cams, gt)
    print(_line(name, len(cams), len(gt), e, idx["stats"], f"wall {wall:.0f} s", _timings(tmp)))
    return len(cams), e, idx, wall


@pytest.mark.slow
def test_demo_object_at_10_views(tmp_path):
    gt = synthetic_input(tmp_path, "vase", 10, 256, 0)
    k, e, _, _ = report("demo 10 views 256 px", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= 9 and e["within_5deg"] >= 9 and e["median_rot_deg"] <= 1.0


@pytest.mark.slow
def test_demo_object_at_128_px(tmp_path):
    gt = synthetic_input(tmp_path, "vase", 40, 128, 0)
    k, e, _, _ = report("demo 40 views 128 px", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= 38 and e["within_5deg"] >= 38


@pytest.mark.slow
def test_demo_distractors(tmp_path):
    gt = synthetic_input(tmp_path, "vase", 40, 256, 0, distractors=True, background="sky")
    k, e, _, _ = report("demo_distractors 40 views", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= 38 and e["within_5deg"] >= 38


# The thin CSG objects fail (2026-12-20, two runs): chair 14-15 of 20, creature 11-13 and tower 17 registered
# with no pose within 5 deg; their verified pairs' own relative poses are off too (chair at 40 views: median
# 7 deg from GT on pairs the model poses right). `python -m bench.sfm_pairs chair tower creature` (2026-12-24): only
# 3, 3 and 15 of 190 pairs carry 15 SIFT matches the exact cameras confirm (>= 19 needed; vase 42, bust 33).
_THIN_FAILS = pytest.mark.xfail(reason="thin objects over the sphere: the cascade's models are wrong (issue 18)", strict=False)


@pytest.mark.slow
@pytest.mark.parametrize("obj", [pytest.param(o, marks=_THIN_FAILS) if o in THIN_OBJECTS else o for o in BUILTIN_OBJECTS])
def test_every_object_at_20_views_over_the_sphere(tmp_path, obj):
    gt = synthetic_input(tmp_path, obj, 20, 256, 1, sphere=True)
    k, e, _, _ = report(f"{obj} 20 views sphere 256 px", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= math.ceil(0.95 * 20) and e["within_5deg"] >= math.ceil(0.95 * 20)


def _stage_in_child(tmp: str, params: sfm.Params, q) -> None:
    t = time.perf_counter()
    cams, _, idx, _ = run_stage(Path(tmp), Path(tmp) / "in", params)
    q.put((time.perf_counter() - t, [(c.id, c.cam_from_world.tolist()) for c in cams], idx["stats"], _timings(tmp)))


@pytest.mark.slow
@pytest.mark.parametrize("views", [200, 500])
def test_unordered_hundreds_of_views(tmp_path, views):
    """200 / 500 views of the bust in shuffled order (matching: auto); the stage runs in a child
    process so its peak memory is measured alone."""
    gt = synthetic_input(tmp_path, "bust", views, 256, 1)
    idx = json.loads((tmp_path / "in" / "index.json").read_text())
    idx["images"] = [idx["images"][k] for k in np.random.default_rng(0).permutation(views)]  # no order to lean on
    (tmp_path / "in" / "index.json").write_text(json.dumps(idx))
    q = mp.get_context("spawn").Queue()
    p = mp.get_context("spawn").Process(target=_stage_in_child, args=(str(tmp_path), sfm.Params(num_threads=2), q))
    p.start()
    wall, cams, stats, timings = q.get()
    p.join()
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    cams = [Camera(i, 256, 256, gt[i].K, np.array(M)) for i, M in cams]
    e = pose_summary(cams, gt)
    print(_line(f"bust {views} unordered views 256 px", len(cams), views, e, stats,
                f"matching {stats['options']['matching']}; sfm wall {wall:.0f} s (extract {timings.get('extract_s', 0):.0f} s, "
                f"match {timings.get('match_s', 0):.0f} s), peak memory {peak_mb:.0f} MB", timings))
    assert len(cams) >= 0.98 * views and e["within_5deg"] >= 0.98 * views
