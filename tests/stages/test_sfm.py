"""sfm stage: SfM accuracy on real and synthetic data, pose import, normalisation, bad input."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

import stages.sfm as sfm
from bench.sfm import make_image_set
from data_schemas.payload import check_artifact
from runner.context import StageContext, StageInputError
from stages.common import camera_formats as cf
from stages.common.align import robust_umeyama, rotation_error_deg
from stages.common.cameras import Camera, look_at, read_camera_set
from stages.common.io import read_ply, write_image_set
from stages.sfm.normalize import compute_bounds

OUTS = ["images", "cameras", "points", "figures"]
KINDS = {"images": "image_set", "cameras": "camera_set", "points": "point_cloud", "figures": "figures"}


def run_stage(tmp: Path, images: Path, params: sfm.Params, config: dict | None = None, scene_dir: Path | None = None):
    ctx = StageContext.for_test(tmp, inputs={"images": images, "scene": scene_dir or tmp}, outputs=OUTS,
                                scene_dir=scene_dir or tmp, scene_config=config or {})
    t = time.perf_counter()
    sfm.run(ctx, params)
    wall = time.perf_counter() - t
    for name in OUTS:
        check_artifact(tmp / "out" / name, KINDS[name], f"sfm.{name}")
    cams, W, idx = read_camera_set(tmp / "out" / "cameras")
    return cams, W, idx, wall


def pose_errors(cams: list[Camera], gt: dict[str, Camera]) -> tuple[float, float, float]:
    """(median rotation error deg, median centre error, camera spread) after Sim(3) alignment to gt."""
    ce = np.array([c.center for c in cams])
    cg = np.array([np.linalg.inv(gt[c.id].cam_from_world)[:3, 3] for c in cams])
    s, R, t, _ = robust_umeyama(ce, cg)
    rot = [rotation_error_deg(c.cam_from_world[:3, :3] @ R.T, gt[c.id].cam_from_world[:3, :3]) for c in cams]
    cen = np.linalg.norm(s * ce @ R.T + t - cg, axis=1)
    spread = float(np.linalg.norm(cg - cg.mean(0), axis=1).max())
    return float(np.median(rot)), float(np.median(cen)), spread


# -- fast ---------------------------------------------------------------------------------------
def test_two_images_is_one_clear_line(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)
    write_image_set(tmp_path / "in", ["a", "b"], [rgb, rgb])
    with pytest.raises(StageInputError) as e:
        run_stage(tmp_path, tmp_path / "in", sfm.Params())
    assert "\n" not in str(e.value) and "only 2 image" in str(e.value) and "at least 3" in str(e.value)


def test_bad_scene_yaml_lines(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)
    write_image_set(tmp_path / "in", ["a", "b", "c"], [rgb] * 3)
    for cfg, msg in [({"poses": "magic"}, "poses"), ({"poses": "import"}, "cameras"),
                     ({"bounds": {"center": [0, 0], "radius": 1}}, "bounds.center"),
                     ({"poses": "import", "cameras": "nope.json"}, "does not exist")]:
        with pytest.raises(StageInputError, match=msg) as e:
            run_stage(tmp_path, tmp_path / "in", sfm.Params(), cfg)
        assert "\n" not in str(e.value)


def test_bounds_are_robust_to_outliers():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(5000, 3))
    pts = np.array([1.0, 2.0, 3.0]) + d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0, 1, (5000, 1)) ** (1 / 3)
    far = rng.normal(size=(250, 3)) * 50  # 5% wild points
    allp = np.concatenate([pts, far])
    cams = [Camera(str(i), 100, 100, np.eye(3), look_at(np.array([1.0, 2.0, 3.0]) + 4 * v, np.array([1.0, 2.0, 3.0])))
            for i, v in enumerate(np.eye(3))]
    b = compute_bounds(cams, allp, np.full(len(allp), 5), margin=1.1)
    assert np.linalg.norm(b.center - [1, 2, 3]) < 0.05 and 0.95 < b.radius < 1.25 and b.inside_share > 0.9
    # the naive bound (all points) would be ~50x too large
    assert b.radius < 0.05 * np.linalg.norm(allp - allp.mean(0), axis=1).max()
    c = compute_bounds(cams, None, None, method="cameras")
    np.testing.assert_allclose(c.center, [1, 2, 3], atol=1e-9)
    u = compute_bounds(cams, allp, None, user={"center": [0, 0, 0], "radius": 2.0})
    assert u.method == "user" and u.radius == 2.0
    np.testing.assert_allclose(u.world_from_unit @ [0, 0, 1, 1], [0, 0, 2, 1])


def test_bounds_enclose_an_unevenly_textured_object():
    """Sparse points crowd on the textured top of a column z in [-1, 1] (90% above z = 0.3): the
    percentile trim cuts the sparsely seen base, the take-back returns it, and the sphere holds both ends."""
    rng = np.random.default_rng(1)
    z = np.concatenate([rng.uniform(0.3, 1.0, 9000), rng.uniform(-1.0, 0.3, 1000)])
    a = rng.uniform(0, 2 * np.pi, len(z))
    pts = np.stack([0.3 * np.cos(a), 0.3 * np.sin(a), z], 1)
    cams = [Camera(str(i), 100, 100, np.eye(3), look_at(4 * v, np.zeros(3))) for i, v in enumerate(np.eye(3))]
    b = compute_bounds(cams, pts, None)
    ends = np.array([[0.3, 0, -1.0], [0.3, 0, 1.0]])
    assert np.all(np.linalg.norm(ends - b.center, axis=1) <= b.radius), (b.center, b.radius)
    assert b.radius < 2.0 * 1.25                                   # not blown up either
    lo = np.percentile(pts[:, 2], 2)                                # what the plain trim would keep
    assert lo > -0.8                                                # ... which would lose the base's last 0.2
    from stages.sfm.normalize import _trimmed
    assert _trimmed(pts, 2.0)[:, 2].min() < -0.99                   # the take-back keeps it


@pytest.mark.slow  # ~10-20 s: SIFT + matching + pycolmap triangulation with the known poses
def test_import_transforms_fox_subset(tmp_path, shared_data):
    root = shared_data("fox_instant_ngp")
    names = ["0001.jpg", "0002.jpg", "0003.jpg", "0004.jpg"]
    make_image_set(tmp_path / "in", [root / "images" / n for n in names], max_side=400)
    tj = json.loads((root / "transforms.json").read_text())
    tj["frames"] = [f for f in tj["frames"] if Path(f["file_path"]).name in names]
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "transforms.json").write_text(json.dumps(tj))
    cams, W, idx, _ = run_stage(tmp_path, tmp_path / "in", sfm.Params(max_num_features=1024, num_threads=2),
                                {"poses": "import", "cameras": "transforms.json"}, scene)
    gt = {c.id: c for c in cf.load_cameras(root / "transforms.json")}
    assert [c.id for c in cams] == [n[:-4] for n in names] and idx["source"] == "import:transforms"
    for c in cams:
        np.testing.assert_allclose(c.cam_from_world, gt[c.id].cam_from_world, atol=1e-5)  # file: ~6 digits
        np.testing.assert_allclose(c.center, np.linalg.inv(gt[c.id].cam_from_world)[:3, 3], atol=1e-9)
        assert abs(c.K[0, 0] - gt[c.id].K[0, 0] * 225 / 1080) < 0.02 * c.K[0, 0]  # scaled + undistorted pinhole
    # exports reproduce the camera_set
    for back in (cf.load_cameras(tmp_path / "out/cameras/transforms.json"),
                 cf.load_cameras(tmp_path / "out/cameras/colmap")):
        for a, b in zip(cams, back):
            np.testing.assert_allclose(b.cam_from_world, a.cam_from_world, atol=1e-9)
            np.testing.assert_allclose(b.K, a.K, atol=1e-9)
    v, _, attrs = read_ply(tmp_path / "out/points/points.ply")
    assert idx["stats"]["points_source"] == "triangulated" and len(v) > 100 and attrs["track_length"].min() >= 2
    # the points hold the room around the fox, so auto bounds take the object the photos frame
    # (since issue 17; this slow test still asked for the points sphere's > 80 % and failed: 61 %)
    assert idx["bounds"]["method"] == "object" and 0.5 < idx["bounds"]["points_inside_share"] < 0.9


def test_import_dtu_npz_honours_scale_mat(tmp_path, shared_data):
    root = shared_data("dtu_scan24_monosdf")
    files = sorted(root.glob("*_rgb.png"))
    idx = make_image_set(tmp_path / "in", files, max_side=96)  # as if ingest had downscaled 384 -> 96
    idx["images"] = [dict(e, orig_width=384, orig_height=384) for e in idx["images"]]
    (tmp_path / "in" / "index.json").write_text(json.dumps(idx))
    scene = tmp_path / "scene"
    scene.mkdir()
    shutil.copy(root / "cameras.npz", scene / "cameras.npz")  # 6 kB, into the test's tmp folder
    cams, W, idx, _ = run_stage(tmp_path, tmp_path / "in", sfm.Params(import_points="lookat"),
                                {"poses": "import", "cameras": "cameras.npz"}, scene)
    raw = np.load(root / "cameras.npz")
    np.testing.assert_allclose(W, raw["scale_mat_0"], atol=1e-9)
    assert len(cams) == 49 and idx["bounds"]["method"] == "file" and idx["unregistered"] == []
    full = {c.id: c for c in cf.load_cameras(root / "cameras.npz", image_ids=[c.id for c in cams],
                                              image_sizes={c.id: (384, 384) for c in cams})}
    for c in cams:  # the unit sphere's centre projects inside every (cropped, downscaled) image
        assert (c.width, c.height) == (96, 96)
        np.testing.assert_allclose(c.K[:2], full[c.id].K[:2] / 4, atol=1e-4)  # skew (2e-5) dropped
        uv = c.K @ (c.cam_from_world[:3, :3] @ W[:3, 3] + c.cam_from_world[:3, 3])
        assert 0 < uv[0] / uv[2] < 96 and 0 < uv[1] / uv[2] < 96


def test_identical_images_is_one_clear_line(tmp_path, shared_data):
    f = shared_data("fox_instant_ngp") / "images" / "0001.jpg"
    make_image_set(tmp_path / "in", [f] * 5, max_side=400)
    with pytest.raises(StageInputError) as e:
        run_stage(tmp_path, tmp_path / "in", sfm.Params(max_image_size=400, max_num_features=1024, num_threads=2))
    msg = str(e.value)
    assert "\n" not in msg and "of 5 images registered" in msg and "overlapping" in msg


@pytest.mark.slow  # SfM over 9 photos: ~25 s alone, ~95 s on the shared machine
def test_mixed_unrelated_sets_is_one_clear_line(tmp_path, shared_data):
    sets = [("fox_instant_ngp", ["0001.jpg", "0002.jpg", "0003.jpg"]), ("strecha_fountain_p11", ["0004.jpg", "0005.jpg", "0006.jpg"]),
            ("sceaux_castle_openmvg", ["100_7100.JPG", "100_7101.JPG", "100_7102.JPG"])]
    files = [shared_data(s) / "images" / n for s, ns in sets for n in ns]
    make_image_set(tmp_path / "in", files, max_side=400)
    with pytest.raises(StageInputError) as e:
        run_stage(tmp_path, tmp_path / "in", sfm.Params(max_image_size=400, max_num_features=1024, num_threads=2))
    msg = str(e.value)
    print("\n" + msg)
    assert "\n" not in msg and "of 9 images registered" in msg


# -- slow: full SfM runs ------------------------------------------------------------------------
def _report(name: str, idx: dict, errs: tuple, wall: float) -> None:
    st = idx["stats"]
    print(f"\n[{name}] registered {st['registered']}/{st['images']}, mean reprojection error "
          f"{st['mean_reprojection_error_px']:.3f} px, median rot {errs[0]:.3f} deg, median centre "
          f"{errs[1]:.4g} ({errs[1] / errs[2]:.3%} of spread), radius {idx['bounds']['radius']:.4g}, "
          f"{idx['bounds']['points_inside_share']:.0%} points inside, wall {wall:.0f} s")


@pytest.mark.slow
def test_synthetic_demo_poses_and_resume(tmp_path):
    from stages.ingest.synthetic import render_synthetic
    sc = render_synthetic("vase", views=40, resolution=256, seed=0)
    idx = write_image_set(tmp_path / "in", sc.ids, list(sc.images))
    idx["images"] = [dict(e, K=sc.K.tolist()) for e in idx["images"]]
    (tmp_path / "in" / "index.json").write_text(json.dumps(idx))
    cams, W, cidx, wall = run_stage(tmp_path, tmp_path / "in", sfm.Params(num_threads=2))
    gt = {i: Camera(i, 256, 256, sc.K, M) for i, M in zip(sc.ids, sc.cam_from_world)}
    errs = pose_errors(cams, gt)
    _report("demo", cidx, errs, wall)
    assert len(cams) >= 38 and errs[0] <= 0.2
    for c in cams:  # known K is kept exactly (fixed PINHOLE, no undistortion)
        np.testing.assert_allclose(c.K, sc.K, atol=1e-9)
    # the GT object lies inside the bounding (unit) sphere, which is not much larger than it
    s = float(np.cbrt(np.linalg.det(W[:3, :3])))
    ce = np.array([c.center for c in cams])
    sa, Ra, ta, _ = robust_umeyama(ce, np.array([gt[c.id].center for c in cams]))
    centre, radius = sa * Ra @ W[:3, 3] + ta, sa * s
    print(f"demo: {100 * np.mean(np.linalg.norm(sc.vertices - centre, axis=1) <= radius):.2f}% of the GT mesh "
          f"vertices inside the bounds, radius {radius / sc.radius:.2f} x the object's")
    assert np.mean(np.linalg.norm(sc.vertices - centre, axis=1) <= radius) > 0.98 and radius < 2 * sc.radius
    # resume: the database and model in the checkpoint folder are reused, nothing is re-extracted
    ck = tmp_path / "checkpoints" / "colmap"
    assert (ck / "database.db").exists() and (ck / "extract.done").exists()
    shutil.rmtree(tmp_path / "out")
    cams2, _, cidx2, wall2 = run_stage(tmp_path, tmp_path / "in", sfm.Params(num_threads=2))
    timings = json.loads((tmp_path / "out" / "timings.json").read_text())
    assert "extract_s" not in timings and "match_s" not in timings and "cascade_s" in timings and wall2 < wall
    assert not [k for k in cidx2["stats"] if k.endswith("_s")], "timings belong in timings.json, not the camera_set"
    assert cidx2 == cidx, "a resumed sfm writes the same camera_set index"
    np.testing.assert_allclose(cams2[0].cam_from_world, cams[0].cam_from_world, atol=1e-12)


@pytest.mark.slow
def test_fox_sfm_against_instant_ngp_poses(tmp_path, shared_data):
    root = shared_data("fox_instant_ngp")
    make_image_set(tmp_path / "in", sorted((root / "images").glob("*.jpg")))
    cams, W, idx, wall = run_stage(tmp_path, tmp_path / "in", sfm.Params(max_image_size=800, max_num_features=2048,
                                                                         num_threads=2))
    errs = pose_errors(cams, {c.id: c for c in cf.load_cameras(root / "transforms.json")})
    _report("fox", idx, errs, wall)
    assert len(cams) >= 64 and errs[0] <= 1.0 and errs[1] <= 0.01 * errs[2]
    assert len(idx["unregistered"]) == 67 - len(cams)


@pytest.mark.slow
def test_fountain_sfm_against_strecha_gt(tmp_path, shared_data):
    root = shared_data("strecha_fountain_p11")
    make_image_set(tmp_path / "in", sorted((root / "images").glob("*.jpg")))
    cams, W, idx, wall = run_stage(tmp_path, tmp_path / "in", sfm.Params(refine_principal_point=True, num_threads=2))
    errs = pose_errors(cams, {c.id: c for c in cf.load_cameras(root / "cameras.json")})
    _report("fountain", idx, errs, wall)
    assert len(cams) == 11 and errs[0] <= 0.3


@pytest.mark.slow
def test_sequential_matching_and_global_mapper_fox_frames(tmp_path, shared_data):
    root = shared_data("fox_instant_ngp")
    make_image_set(tmp_path / "in", sorted((root / "images").glob("*.jpg"))[:12], max_side=480)
    cams, W, idx, wall = run_stage(tmp_path, tmp_path / "in", sfm.Params(matching="sequential", mapper="global",
                                                                         max_num_features=2048, num_threads=2))
    errs = pose_errors(cams, {c.id: c for c in cf.load_cameras(root / "transforms.json")})
    _report("fox-12 sequential+global", idx, errs, wall)
    assert idx["stats"]["options"]["matching"] == "sequential" and idx["stats"]["options"]["mapper"] == "global"
    # 12 frames of a short, nearly straight path: centre alignment leaves the roll about the path loose,
    # so check alignment-free relative rotations between all pairs instead
    gt = {c.id: c for c in cf.load_cameras(root / "transforms.json")}
    rel = [rotation_error_deg(a.cam_from_world[:3, :3] @ b.cam_from_world[:3, :3].T,
                              gt[a.id].cam_from_world[:3, :3] @ gt[b.id].cam_from_world[:3, :3].T)
           for k, a in enumerate(cams) for b in cams[k + 1:]]
    print(f"median relative rotation error {np.median(rel):.3f} deg")
    assert len(cams) >= 10 and np.median(rel) <= 0.5 and errs[1] <= 0.01 * errs[2]


def _orbit(n: int = 12, dist: float = 2.8, res: int = 256) -> list[Camera]:
    K = np.array([[1.15 * res, 0, res / 2], [0, 1.15 * res, res / 2], [0, 0, 1.0]])
    out = []
    for i in range(n):
        a, el = 2 * np.pi * i / n, np.deg2rad(10 + 30 * (i % 3) / 2)
        c = dist * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        out.append(Camera(f"v{i}", res, res, K, look_at(c, np.zeros(3))))
    return out


def test_framed_radius_and_outline_of_a_centred_sphere():
    from stages.sfm.figures import sphere_outline
    from stages.sfm.normalize import framed_radius
    cams = _orbit(4, dist=3.0)
    f, cx = cams[0].K[0, 0], cams[0].K[0, 2]
    assert framed_radius(cams, np.zeros(3)) == pytest.approx(3.0 * np.sin(np.arctan2(cx, f)), rel=1e-6)
    uv = sphere_outline(cams[0], np.zeros(3), 0.5)
    rad = np.linalg.norm(uv - [cx, cams[0].K[1, 2]], axis=1)          # a circle about the principal point
    np.testing.assert_allclose(rad, f * np.tan(np.arcsin(0.5 / 3.0)), rtol=1e-6)
    assert sphere_outline(cams[0], cams[0].center, 0.5) is None         # the camera inside the sphere


def test_framed_radius_of_portrait_photos_reaches_their_long_side():
    """Portrait photos (144 x 256) of a centred object: ``long`` frames the sphere that reaches the top and
    bottom margins (the tall object a photographer fills the frame with), ``mean`` one between that and
    the side margins' (the fox's ears and snout stuck out of it); square photos give both the same."""
    from stages.sfm.normalize import framed_radius
    sq = _orbit(4, dist=3.0)
    tall = [Camera(c.id, 144, 256, np.array([[c.K[0, 0], 0, 72.0], [0, c.K[1, 1], 128.0], [0, 0, 1]]),
                   c.cam_from_world) for c in sq]
    f = tall[0].K[0, 0]
    assert framed_radius(tall, np.zeros(3), "long") == pytest.approx(3.0 * np.sin(np.arctan2(128.0, f)), rel=1e-6)
    assert framed_radius(tall, np.zeros(3), "mean") == pytest.approx(3.0 * np.sin(np.arctan2(100.0, f)), rel=1e-6)
    assert framed_radius(sq, np.zeros(3), "long") == pytest.approx(framed_radius(sq, np.zeros(3), "mean"))


def test_auto_bounds_find_the_object_when_the_points_hold_the_room():
    """An object (ball r = 1) on a table in a room (walls at 6): the points' sphere holds the room; auto
    bounds centre on the object where the views converge, with the radius the photos frame."""
    rng = np.random.default_rng(3)
    d = rng.normal(size=(3000, 3))
    obj = d / np.linalg.norm(d, axis=1, keepdims=True)
    walls = rng.uniform(-6, 6, (4000, 3))
    k = rng.integers(0, 3, len(walls))
    walls[np.arange(len(walls)), k] = np.where(rng.random(len(walls)) < 0.5, -6.0, 6.0)
    table = np.c_[rng.uniform(-2, 2, (2000, 2)), np.full(2000, -1.0)]
    cams = _orbit()
    room = np.concatenate([obj, walls, table])
    b = compute_bounds(cams, room, None)
    assert b.method == "object" and np.linalg.norm(b.center) < 0.05 and 1.0 < b.radius < 1.3, b.report()
    assert compute_bounds(cams, room, None, method="points").radius > 5        # what the points alone give
    alone = compute_bounds(cams, obj, None)                                    # masked-like: only the object
    assert alone.method == "points" and alone.radius == compute_bounds(cams, obj, None, method="points").radius


def test_bounds_figure_draws_the_outline(tmp_path):
    import cv2
    from stages.sfm.figures import bounds_figure
    cams = _orbit(6)
    rgbs = [np.full((256, 256, 3), 90, np.uint8) for _ in cams]
    assert bounds_figure(tmp_path / "b.png", rgbs, cams, np.zeros(3), 1.0) == 4
    im = cv2.imread(str(tmp_path / "b.png"))[..., ::-1]
    blue = (im[..., 2] > 200) & (im[..., 0] < 100)
    assert blue.sum() > 200 and im.shape[1] == 4 * 324


def _digests(out: Path) -> dict[str, str]:
    from runner.files import folder_digest
    return {n: folder_digest(out / n)[0] for n in OUTS}


def test_the_same_bytes_after_a_half_done_match_and_the_same_poses_with_two_threads(tmp_path):
    """Image ids in name order (not as the extractor's threads finish), each pair's verification seeded
    on its own, and a matching that a kill left half done redone from scratch: a run that finds the
    matching half done (every other pair's matches deleted from a 2-thread run's database, the match
    markers gone) publishes the same bytes as a fresh one (1 thread, as the soak runs; the resume used to
    give 0.85 deg on the soak demo). 2 threads register the same views at the same poses; their bytes
    can differ under load (the threaded mapper: 532 against 534 points in one of six loaded runs)."""
    from bench.sfm import synthetic_image_set
    from stages.evaluate.poses import camera_alignment, match_cameras, pose_errors
    synthetic_image_set(tmp_path / "in", "vase", 24, 256, 0)  # the soak's scene: the first try registers all
    runs = {}
    for k, threads in enumerate((1, 2, 1)):
        run = tmp_path / f"r{k}"
        if k == 2:  # the 2-thread run's database with every other pair's matches gone, as a kill leaves it
            shutil.copytree(tmp_path / "r1" / "checkpoints", run / "checkpoints")
            ck = run / "checkpoints" / "colmap"
            shutil.rmtree(ck / "tries"); shutil.rmtree(ck / "model"); (ck / "cascade.json").unlink()
            for f in ck.glob("match*.done"):
                f.unlink()
            import pycolmap
            d = pycolmap.Database.open(ck / "database.db")
            ids, _ = d.read_two_view_geometries()
            for p in list(ids)[::2]:
                a, b = pycolmap.pair_id_to_image_pair(p)
                d.delete_matches(a, b); d.delete_inlier_matches(a, b)
            d.close()
        cams, _, _, _ = run_stage(run, tmp_path / "in", sfm.Params(num_threads=threads))
        assert len(cams) >= 23
        runs[k] = (cams, _digests(run / "out"))
    assert runs[2][1] == runs[0][1], "the run resumed mid-matching differs from the fresh one"
    (c0, _), (c1, _) = runs[0], runs[1]
    assert [c.id for c in c0] == [c.id for c in c1]
    pairs = match_cameras(c1, c0)
    assert pose_errors(pairs, camera_alignment(pairs, keep=1.0)[0], radius=1.0)["rot_deg_max"] < 0.01, \
        "2 threads gave other poses"
