"""sfm cascade: logged retries, merging, retrieval matching, failure lines; slow tests print the issue's figures.

The slow tests render built-in objects with exact cameras and print one ``[name]`` line each:
registered count, median rotation error after Sim(3) alignment, the tries and the stage's wall time.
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
from stages.sfm import cascade, colmap
from tests.stages.test_sfm import pose_errors, run_stage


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
        colmap._mark(work, step)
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


def _result(graph: list[int]) -> colmap.SfmResult:
    atts = [cascade.Attempt("first", "x", 3, 9, (3, 3, 3), 0.4, 1.0), cascade.Attempt("wider", "x", 0, 9, (), None, 0.0,
                                                                                     "matching is exhaustive already")]
    return colmap.SfmResult(pycolmap.Reconstruction(), [], [], [3, 3, 3], {}, atts, graph)


def test_failure_reason_blames_the_photos_only_after_exhaustive_matching():
    res = _result([3, 3, 3])
    assert "unrelated scenes" in cascade.failure_reason(res, "exhaustive", 30)
    cut = cascade.failure_reason(res, "retrieval", 30)
    assert "unrelated" not in cut and "retrieval matching (30 nearest images each)" in cut and "exhaustive" in cut
    assert "unrelated" not in cascade.failure_reason(res, "sequential", 30)
    assert "mapper could not chain them" in cascade.failure_reason(_result([9]), "exhaustive", 30)
    assert "no image pair has 15 verified matches" in cascade.failure_reason(_result([1, 1, 1]), "retrieval", 30)
    assert cascade.tries_summary(res) == "first 3, wider skipped"


def test_everything_failing_is_one_line_naming_every_try(tmp_path):
    """Noise images: every try registers nothing; the error lists each try and what it registered."""
    from stages.common.io import write_image_set
    rng = np.random.default_rng(0)
    write_image_set(tmp_path / "in", [f"n{k}" for k in range(4)], [rng.integers(0, 255, (48, 48, 3), np.uint8)] * 4)
    with pytest.raises(StageInputError) as e:
        run_stage(tmp_path, tmp_path / "in", sfm.Params(num_threads=1))
    msg = str(e.value)
    assert "\n" not in msg and "of 4 images registered after 7 tries" in msg, msg
    for step in cascade.DEFAULT_CASCADE:
        assert step in msg, (step, msg)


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
    from bench.sfm import synthetic_image_set
    return synthetic_image_set(tmp / "in", obj, views, res, seed, **kw)[1]


def report(name: str, tmp: Path, gt: dict[str, Camera], params: sfm.Params) -> tuple[int, float, dict, float]:
    """Run the stage; print and return (registered, median rotation error deg, camera_set index, wall s)."""
    cams, _, idx, wall = run_stage(tmp, tmp / "in", params)
    rot = pose_errors(cams, gt)[0]
    tries = ", ".join(f"{a['step']} {a['registered']} ({a['seconds']:.0f} s)" for a in idx["stats"]["attempts"])
    print(f"\n[{name}] registered {len(cams)}/{len(gt)}, median rot {rot:.3f} deg, tries: {tries}; "
          f"kept {idx['stats']['chosen_try']}, wall {wall:.0f} s")
    return len(cams), rot, idx, wall


@pytest.mark.slow
def test_demo_object_at_10_views(tmp_path):
    gt = synthetic_input(tmp_path, "vase", 10, 256, 0)
    k, rot, _, _ = report("demo 10 views 256 px", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= 9 and rot <= 1.0


@pytest.mark.slow
def test_demo_object_at_128_px(tmp_path):
    gt = synthetic_input(tmp_path, "vase", 40, 128, 0)
    k, rot, _, _ = report("demo 40 views 128 px", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= 38


@pytest.mark.slow
def test_demo_distractors(tmp_path):
    gt = synthetic_input(tmp_path, "vase", 40, 256, 0, distractors=True, background="sky")
    k, rot, _, _ = report("demo_distractors 40 views", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= 38


@pytest.mark.slow
@pytest.mark.parametrize("obj", ["vase", "column", "bust", "totem", "urn"])
def test_every_object_at_20_views_over_the_sphere(tmp_path, obj):
    gt = synthetic_input(tmp_path, obj, 20, 256, 1, sphere=True)
    k, rot, _, _ = report(f"{obj} 20 views sphere 256 px", tmp_path, gt, sfm.Params(num_threads=2))
    assert k >= math.ceil(0.95 * 20)


def _stage_in_child(tmp: str, params: sfm.Params, q) -> None:
    t = time.perf_counter()
    cams, _, idx, _ = run_stage(Path(tmp), Path(tmp) / "in", params)
    q.put((time.perf_counter() - t, [(c.id, c.cam_from_world.tolist()) for c in cams], idx["stats"]))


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
    wall, cams, stats = q.get()
    p.join()
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    cams = [Camera(i, 256, 256, gt[i].K, np.array(M)) for i, M in cams]
    rot = pose_errors(cams, gt)[0]
    tries = ", ".join(f"{a['step']} {a['registered']}" for a in stats["attempts"])
    print(f"\n[bust {views} unordered views 256 px] registered {len(cams)}/{views}, median rot {rot:.3f} deg, matching "
          f"{stats['options']['matching']}, tries: {tries}; sfm wall {wall:.0f} s (extract {stats.get('extract_s', 0):.0f} s, "
          f"match {stats.get('match_s', 0):.0f} s), peak memory {peak_mb:.0f} MB")
    assert len(cams) >= 0.98 * views
