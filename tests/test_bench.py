"""bench harness logic on the fake pipeline: variant scenes, upstream copy seen as cached, tables, fits."""
from __future__ import annotations

import os
import time

import numpy as np

import pytest

from bench.run import Ctx, _merge, _row_params, ablation_ordering, ablation_summary, fit_exponent, make_variant, md_table, run_pipeline
from tests.runner.fake_repo import PIPELINE, make_repo

BUILTINS = """
base:
  source: synthetic
  object: vase
  views: 4
"""


def _ctx(tmp_path, pipeline: str = PIPELINE):
    repo = make_repo(tmp_path, pipeline)
    (repo / "runner").mkdir()
    (repo / "runner" / "builtin_scenes.yaml").write_text(BUILTINS)
    return Ctx(repo, runs_root=tmp_path / "runs", scenes_root=tmp_path / "scenes", echo=lambda *a: None)


def test_variant_of_builtin_reuses_upstream(tmp_path, monkeypatch):
    ctx = _ctx(tmp_path)
    r = run_pipeline(ctx, "base")
    assert r["states"] == {"a": "ran", "b": "ran", "c": "ran"}
    mt = os.stat(tmp_path / "runs/base/a/out/x.txt").st_mtime_ns
    time.sleep(0.01)
    v = make_variant(ctx, "base", "base__z", {"c": {"value": "Z"}})
    assert v["copied"] == ["a", "b"] and v["upstream_cached"] and v["keys_match_base"], v
    assert os.stat(tmp_path / "runs/_bench/runs/base__z/a/out/x.txt").st_mtime_ns == mt   # mtimes kept
    text = (tmp_path / "runs/_bench/scenes/base__z/scene.yaml").read_text()
    assert "object: vase" in text and "value: Z" in text
    r = run_pipeline(ctx, "base__z", bench=True)
    assert r["states"] == {"a": "cached", "b": "cached", "c": "ran"}
    assert (tmp_path / "runs/_bench/runs/base__z/c/out/x.txt").read_text() == "ABZ"
    # a mid-pipeline param: only what is upstream of it is copied
    v = make_variant(ctx, "base", "base__b", {"b": {"value": "Q"}})
    assert v["copied"] == ["a"] and v["upstream_cached"]
    # a changed scene config copies nothing
    v = make_variant(ctx, "base", "base__v8", {}, cfg_over={"views": 8})
    assert v["copied"] == [] and v["states_before"]["a"] == "missing"


def test_variant_of_scene_folder_copies_files(tmp_path, monkeypatch):
    ctx = _ctx(tmp_path)
    run_pipeline(ctx, "s1")
    v = make_variant(ctx, "s1", "s1__z", {"c": {"value": "Z"}})
    assert (tmp_path / "runs/_bench/scenes/s1__z/images/note.txt").is_file()
    assert v["upstream_cached"] and v["copied"] == ["a", "b"]


def test_merge_and_ordering_and_table():
    assert _merge({"sdf": {"iterations": 3}}, {"sdf": {"no_ce": True}}) == {"sdf": {"iterations": 3, "no_ce": True}}
    rows = [{"base": "s", "row": "full", "f1_0.5pct": 0.8, "chamfer_rel": 0.01},
            {"base": "s", "row": "no_ce", "f1_0.5pct": 0.7, "chamfer_rel": 0.02},
            {"base": "s", "row": "no_unet", "f1_0.5pct": 0.9, "chamfer_rel": 0.005},
            {"base": "s", "row": "no_depth", "f1_0.5pct": 0.7, "chamfer_rel": 0.005},
            {"base": "s", "row": "no_eikonal"}]
    v = {o["row"]: o["verdict"] for o in ablation_ordering(ablation_summary(rows))}
    assert v["no_ce"].startswith("matches") and v["no_unet"].startswith("does NOT")
    assert v["no_depth"].startswith("partly") and v["no_eikonal"] == "not measured"
    assert "seed" not in v["no_ce"]                       # one seed: no noise statement
    # two seeds: means, spreads, and the gap set against the spread
    rows = [{"base": "s", "row": "full", "seed": 0, "f1_0.5pct": 0.8, "chamfer_rel": 0.010},
            {"base": "s", "row": "full", "seed": 1, "f1_0.5pct": 0.7, "chamfer_rel": 0.012},
            {"base": "s", "row": "no_wavelet", "seed": 0, "f1_0.5pct": 0.7, "chamfer_rel": 0.0115},
            {"base": "s", "row": "no_wavelet", "seed": 1, "f1_0.5pct": 0.7, "chamfer_rel": 0.0115},
            {"base": "s", "row": "no_ce", "seed": 0, "f1_0.5pct": 0.5, "chamfer_rel": 0.02}]
    summ = {r["row"]: r for r in ablation_summary(rows)}
    assert summ["full"]["chamfer_rel"] == pytest.approx(0.011) and summ["full"]["chamfer_rel_spread"] == pytest.approx(0.002)
    assert summ["no_ce"]["chamfer_rel_spread"] is None and summ["full"]["n_seeds"] == 2
    v = {o["row"]: o["verdict"] for o in ablation_ordering(list(summ.values()))}
    assert v["no_wavelet"].endswith("within seed noise") and v["no_ce"].endswith("beyond seed noise")
    assert _row_params("full") == {} and _row_params("no_depth+no_wavelet") == {"sdf": {"no_depth": True, "no_wavelet": True}}
    assert _row_params("wavelet_lookup=pixel+no_unet+wavelet_fine_res=256") == {
        "sdf": {"wavelet_lookup": "pixel", "no_unet": True, "wavelet_fine_res": 256}}
    assert _row_params("depth.backend=gt+no_wavelet") == {"depth": {"backend": "gt"}, "sdf": {"no_wavelet": True}}
    t = md_table([{"a": 1.23456, "b": {"c": None}}, {"a": 2e-5, "b": {"c": True}}], [("A", "a"), ("C", "b.c")])
    assert t.splitlines() == ["| A | C |", "|---|---|", "| 1.235 | - |", "| 2e-05 | yes |"]


def test_fit_exponent():
    assert fit_exponent([10, 20, 40], [3.0, 12.0, 48.0]) == pytest.approx(2.0)
    assert fit_exponent([128 ** 2, 256 ** 2], [1.0, 4.0]) == pytest.approx(1.0)
    assert fit_exponent([10], [1.0]) is None and fit_exponent([10, 10], [1.0, 2.0]) is None


def test_masks_section_variants(tmp_path, monkeypatch):
    """clean / masks / no_distractor_masks variants: GT cameras imported, distractors and mask params
    set as documented, and each chamfer set against the clean one."""
    import json

    import numpy as np
    import yaml

    import bench.run as br
    # the section sets params of a stage named masks (the runner refuses params for a stage it lacks)
    masks = "  masks:\n    run: ./fake/c.py\n    inputs: {src: c.out}\n    outputs: {out: files}\n    params: {value: M}\n"
    ctx = _ctx(tmp_path, PIPELINE.replace("profiles:", masks + "profiles:"))
    gt = tmp_path / "runs/base/ingest/gt"
    gt.mkdir(parents=True)
    cams = [{"id": f"v{i}", "width": 8, "height": 6, "K": [[5, 0, 4], [0, 5, 3], [0, 0, 1]],
             "cam_from_world": np.eye(4).tolist()} for i in range(3)]
    (gt / "cameras.json").write_text(json.dumps({"schema": "camera_set", "world_from_unit": np.eye(4).tolist(),
                                                 "cameras": cams}))
    ran = []
    monkeypatch.setattr(br, "run_pipeline", lambda c, name, bench=False, until=None: ran.append((name, until)) or {})
    chamfer = {"base__clean__gtposes": 0.01, "base__masks__gtposes": 0.011, "base__no_distractor_masks__gtposes": 0.03}
    monkeypatch.setattr(br, "collect", lambda c, name, bench=False: {"chamfer_rel": chamfer[name]})
    res = br.section_masks(ctx, {"scenes": ["base"]}, None)
    by = {r["variant"]: r for r in res["rows"]}
    assert set(by) == {"clean", "masks", "no_distractor_masks"} and not any("error" in r for r in res["rows"])
    assert by["masks"]["chamfer_vs_clean"] == pytest.approx(1.1) and by["no_distractor_masks"]["chamfer_vs_clean"] == pytest.approx(3.0)
    for tag in by:
        d = tmp_path / f"runs/_bench/scenes/base__{tag}__gtposes"
        cfg = yaml.safe_load((d / "scene.yaml").read_text())
        assert cfg["poses"] == "import" and cfg["cameras"] == "transforms.json" and cfg["object"] == "vase"
        assert len(json.loads((d / "transforms.json").read_text())["frames"]) == 3
    assert yaml.safe_load((tmp_path / "runs/_bench/scenes/base__clean__gtposes/scene.yaml").read_text())["distractors"] is False
    nm = yaml.safe_load((tmp_path / "runs/_bench/scenes/base__no_distractor_masks__gtposes/scene.yaml").read_text())
    assert nm["params"]["masks"] == {"detect": "off", "multiview": "off"}
    assert ("base", "ingest") in ran


def test_scale_point_whose_sfm_fails_keeps_its_error(tmp_path, monkeypatch):
    """The scale section runs every point on SfM poses (no GT-camera fallback): a point whose sfm (or
    any stage) fails keeps its error and stays out of the exponent fit."""
    import bench.run as br
    ctx = _ctx(tmp_path)

    def fake_run(c, name, bench=False, until=None):
        if name == "base__v10_r64":
            return {"states": {"sfm": "failed"}, "failed": {"sfm": "only 0 of 10 images registered"}}
        if name == "base__v40_r128":
            return {"states": {"c": "failed"}, "failed": {"c": "boom"}}
        return {"states": {"c": "ran"}, "failed": {}}
    monkeypatch.setattr(br, "run_pipeline", fake_run)
    monkeypatch.setattr(br, "collect", lambda c, name, bench=False: {
        "stages": {"c": {"duration_s": {"base__v20_r64": 2.0}.get(name, 4.0), "peak_mem_mb": 1}}})
    cfg = {"views": [10, 20, 40], "resolution": [128], "fixed_views": 40, "fixed_resolution": 64, "cached_rerun": True}
    res = br.section_scale(ctx, {**cfg, "object_scene": "base"}, None)
    p10, p20, p40, p128 = res["points"]
    assert p10["variant"] == "base__v10_r64" and p10["poses"] == "sfm" and p10["error"].startswith("sfm: only 0 of 10")
    assert not (tmp_path / "runs/_bench/scenes/base__v10_r64__gtposes").exists()
    assert "error" not in p20 and p128["error"] == "c: boom"
    assert res["exponents"]["c"]["time_vs_views"] == pytest.approx(1.0)      # 2 s at 20, 4 s at 40 views
    assert res["exponents"]["c"].get("time_vs_pixels") is None                  # the only pixel point failed
    assert res["cached_rerun"]["scene"] == "base__v40_r64"
    table = br.render({"scale": res, "machine": {"cores": 2, "cpu_model": "x"}})
    assert "sfm: only 0 of 10" in table and "c: boom" in table


# -- the quality table: ours beside the TSDF peer ---------------------------------------------------
def test_versus_tsdf_targets():
    from bench.run import VersusTSDF
    ok = VersusTSDF.of({"chamfer_rel": 0.0030, "f1_0.5pct": 0.80}, {"chamfer_rel": 0.0050, "f1_0.5pct": 0.65})
    assert ok.chamfer_ratio == pytest.approx(0.6) and ok.f1_gain == pytest.approx(0.15) and ok.verdict == "pass"
    bad = VersusTSDF.of({"chamfer_rel": 0.0126, "f1_0.5pct": 0.28}, {"chamfer_rel": 0.0049, "f1_0.5pct": 0.67})
    assert bad.chamfer_ratio == pytest.approx(0.0126 / 0.0049) and bad.f1_gain == pytest.approx(-0.39)
    assert bad.verdict == "FAIL (chamfer, F1)"
    edge = VersusTSDF.of({"chamfer_rel": 0.0035, "f1_0.5pct": 0.70}, {"chamfer_rel": 0.005, "f1_0.5pct": 0.65})
    assert edge.verdict == "FAIL (F1)"                       # ratio 0.7 passes, a +0.05 gain does not
    assert VersusTSDF.of({}, {"chamfer_rel": 0.005, "f1_0.5pct": 0.6}).verdict == "no SDF mesh"
    assert VersusTSDF.of({"chamfer_rel": 0.005, "f1_0.5pct": 0.6}, {"error": "x"}).verdict == "no TSDF"


def test_quality_rows_carry_the_peer_and_the_verdict(tmp_path, monkeypatch):
    """Each quality row holds our metrics and the TSDF peer's on the same run folder, the ratios and
    the verdict; a scene that fails keeps its error and the other rows; the table shows it all."""
    import bench.run as br
    ctx = _ctx(tmp_path)
    ours = {"base": {"chamfer_rel": 0.003, "f1_0.5pct": 0.85, "f1_1pct": 0.95},
            "other": {"chamfer_rel": 0.012, "f1_0.5pct": 0.30, "f1_1pct": 0.50}}
    fused = []
    monkeypatch.setattr(br, "run_pipeline", lambda c, name, bench=False, until=None, before=None: {"states": {}})
    monkeypatch.setattr(br, "collect", lambda c, name, bench=False: {"scene": name, **ours[name]})

    def fake_tsdf(c, name, bench, gt_depth, out_dir):
        fused.append((name, gt_depth, out_dir.name))
        return {"chamfer_rel": 0.005, "f1_0.5pct": 0.70, "f1_1pct": 0.90, "fuse_mesh_s": 1.5}
    monkeypatch.setattr(br, "tsdf_eval", fake_tsdf)

    def prepare(c, name):
        if name == "missing":
            raise FileNotFoundError("data/mesh_x: bench data folder not found")
        return False
    monkeypatch.setattr(br, "prepare_scene", prepare)
    res = br.section_quality(ctx, ["base", "missing", "other"], None)
    rows = {r["scene"]: r for r in res["rows"]}
    assert fused == [("base", False, "tsdf"), ("other", False, "tsdf")]
    assert rows["base"]["vs_tsdf"]["verdict"] == "pass" and rows["base"]["vs_tsdf"]["chamfer_ratio"] == pytest.approx(0.6)
    assert rows["other"]["vs_tsdf"]["verdict"] == "FAIL (chamfer, F1)"
    assert rows["other"]["vs_tsdf"]["f1_gain"] == pytest.approx(-0.40)
    assert "bench data folder not found" in rows["missing"]["error"]
    assert res["targets"] == {"chamfer_ratio_max": 0.7, "f1_gain_min": 0.1}
    table = br.render({"quality": res, "machine": {"cores": 2, "cpu_model": "x"}})
    lines = [ln for ln in table.splitlines() if ln.startswith("| ")]
    head = lines[0]
    assert "TSDF chamfer_rel" in head and "chamfer / TSDF (<= 0.7)" in head and "F1@0.5% - TSDF (>= +0.1)" in head
    base = next(ln for ln in lines if ln.startswith("| base "))
    assert "| 0.6 |" in base and "| 0.15 |" in base and "| pass |" in base and "| 0.005 |" in base
    assert "FAIL (chamfer, F1)" in next(ln for ln in lines if ln.startswith("| other "))


def test_rendered_scene_is_built_with_its_data_and_exact_cameras(tmp_path):
    """A suites.yaml ``rendered`` scene: the mesh copied from the data folder, scene.yaml keys the
    runner accepts, and the renderer's own cameras as an imported transforms.json."""
    import json

    import numpy as np

    from bench.run import Ctx, prepare_scene
    from runner.spec import load_scene
    from stages.common.camera_formats import read_transforms_json
    from stages.common.io import write_ply
    from stages.ingest import synthetic_cameras
    data = tmp_path / "data" / "mesh_box"
    data.mkdir(parents=True)
    write_ply(data / "box.ply", np.eye(3), np.array([[0, 1, 2]]))
    spec = {"data": "mesh_box", "copy": {"box.ply": "my_box.ply"}, "import_cameras": True,
            "scene": {"mesh": "my_box.ply", "views": 5, "resolution": 64, "elevation": [-90, 90], "seed": 3}}
    repo = make_repo(tmp_path)
    ctx = Ctx(repo, runs_root=tmp_path / "runs", echo=lambda *a: None, rendered={"box_scene": spec},
              data=tmp_path / "data")
    assert prepare_scene(ctx, "box_scene") is True and prepare_scene(ctx, "base") is False
    folder = tmp_path / "runs/_bench/scenes/box_scene"
    assert (folder / "my_box.ply").read_bytes() == (data / "box.ply").read_bytes()
    sc = load_scene(repo, "box_scene", tmp_path / "runs/_bench/scenes")
    assert sc.config["poses"] == "import" and sc.config["source"] == "synthetic" and sc.config["elevation"] == [-90, 90]
    cams = read_transforms_json(folder / sc.config["cameras"]).cameras
    want = synthetic_cameras(sc.config)
    assert [c.id for c in cams] == [c.id for c in want] == [f"view_{i:03d}" for i in range(5)]
    assert np.allclose(cams[4].cam_from_world, want[4].cam_from_world, atol=1e-9)
    assert np.allclose(cams[4].K, want[4].K)
    ctx.data = tmp_path / "nowhere"
    import shutil
    shutil.rmtree(folder)
    with pytest.raises(FileNotFoundError, match="BENCH_DATA"):
        prepare_scene(ctx, "box_scene")
    assert json.loads(json.dumps(spec)) == spec                # the spec itself is left alone


def test_peer_runs_only_what_the_fitted_stage_reads(tmp_path):
    """The TSDF peer needs the sdf stage's images, cameras, depth and masks: it runs their producers
    as pipeline.yaml wires them (not the wavelet autoencoder, not a hard-coded stage list)."""
    from bench.run import Ctx, peer_stages
    ctx = Ctx(runs_root=tmp_path / "runs", echo=lambda *a: None)
    assert peer_stages(ctx, "demo") == ["depth", "masks", "sfm"]


def test_md_table_reads_nested_keys_that_hold_dots():
    from bench.run import md_table
    rows = [{"scene": "a", "tsdf": {"f1_0.5pct": 0.58, "x": {"y": 2}}}]
    out = md_table(rows, [("scene", "scene"), ("TSDF F1@0.5%", "tsdf.f1_0.5pct"), ("deep", "tsdf.x.y"), ("none", "tsdf.q")])
    assert out.splitlines()[2] == "| a | 0.58 | 2 | - |"


def test_tsdf_peer_fuses_an_exact_sphere_at_its_radius(tmp_path):
    """bench/tsdf.py reads the depth_set, image_set and mask_set through the typed readers and puts
    the fused surface of exact depth on the sphere, in the world frame (within a voxel)."""
    from bench.tsdf import fuse
    from stages.common.io import read_ply
    from tests.stages.test_sdf import WORLD_FROM_UNIT, make_sphere_scene
    sc = make_sphere_scene(tmp_path, views=8, res=64)
    stats = fuse(sc["images"], sc["cameras"], sc["depth"], sc["masks"], tmp_path / "mesh", voxel=2.0 / 128)
    v, f, _ = read_ply(tmp_path / "mesh" / "mesh.ply")
    assert stats["views_fused"] == 8 and len(f) > 1000
    r = np.linalg.norm(v - WORLD_FROM_UNIT[:3, 3], axis=1) / 2.0          # back to unit-frame radius
    assert abs(float(np.median(r)) - sc["radius_unit"]) < 0.5 * 2.0 / 128, float(np.median(r))


def test_sfm_pairs_confirms_true_matches_and_rejects_a_wrong_one():
    from bench.sfm_pairs import confirmed, essential_from_cameras
    from stages.common.cameras import look_at
    K = np.array([[200.0, 0, 128], [0, 200.0, 128], [0, 0, 1]])
    M1, M2 = look_at(np.array([2.5, 0.3, 0.4]), np.zeros(3)), look_at(np.array([1.2, 2.2, -0.5]), np.zeros(3))
    X = np.random.default_rng(0).uniform(-0.5, 0.5, (30, 3))

    def px(M):
        c = X @ M[:3, :3].T + M[:3, 3]
        return (c[:, :2] / c[:, 2:]) * 200.0 + 128.0
    x1, x2 = px(M1), px(M2)
    x2[0] += 6.0                                           # one match 6 px off (in general off its epipolar line)
    ok = confirmed(x1, x2, K, essential_from_cameras(M1, M2))
    assert ok[1:].all() and not ok[0]


def test_bottom_bulge_splits_the_samples_at_the_gts_lowest_point_along_its_tallest_axis():
    from bench.bottom_bulge import split_below
    gt = np.array([[0, 0, -1.0], [0.3, 0.3, 1.0], [-0.3, -0.3, 0.5]])          # tallest along z, bottom at -1
    pts = np.array([[0, 0, -1.2], [0, 0, -1.05], [0, 0, 0.0], [0.1, 0, 0.9]])
    out = split_below(pts, np.array([4.0, 2.0, 0.5, 0.3]), gt)
    assert out["axis"] == 2 and out["share_below"] == 0.5 and out["mean_below"] == 3.0
    assert out["mean_other"] == pytest.approx(0.4) and out["depth_below"] == pytest.approx(0.2)


def test_error_heights_splits_the_samples_and_the_chamfer_sum_by_height_over_the_gts_lowest_point():
    from bench.error_heights import height_bands
    gt = np.array([[0, 0, -1.0], [0.3, 0.3, 1.0], [-0.3, -0.3, 0.5]])          # tallest along z, lowest at -1
    pts = np.array([[0, 0, -1.2], [0, 0, -0.995], [0, 0, 0.0], [0.1, 0, 0.9], [0, 0, 0.2]])
    dist = np.array([0.06, 0.02, 0.01, 0.01, 0.5])                              # the last one an outlier
    rows = height_bands(pts, dist, gt, radius=2.0, max_dist=0.2, edges=(-np.inf, 0.01, 0.55, np.inf))
    # heights over z = -1 in radii: -0.1, 0.0025 | 0.5 | 0.95, 0.6 (the outlier)
    assert [r["share"] for r in rows] == [pytest.approx(0.4), pytest.approx(0.2), pytest.approx(0.4)]
    assert rows[0]["mean_rel"] == pytest.approx(2.0) and rows[0]["sum_share"] == pytest.approx(0.8)
    assert rows[1]["sum_share"] == pytest.approx(0.1) and rows[1]["outliers"] == 0
    assert rows[2]["mean_rel"] == pytest.approx(0.5) and rows[2]["outliers"] == 1 and rows[2]["sum_share"] == pytest.approx(0.1)
