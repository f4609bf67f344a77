"""bench harness logic on the fake pipeline: variant scenes, upstream copy seen as cached, tables, fits."""
from __future__ import annotations

import os
import time

import pytest

from bench.run import Ctx, _merge, _row_params, ablation_ordering, ablation_summary, fit_exponent, make_variant, md_table, run_pipeline
from tests.runner.fake_repo import make_repo

BUILTINS = """
base:
  source: synthetic
  object: vase
  views: 4
"""


def _ctx(tmp_path):
    repo = make_repo(tmp_path)
    (repo / "runner").mkdir()
    (repo / "runner" / "builtin_scenes.yaml").write_text(BUILTINS)
    return Ctx(repo, runs_root=tmp_path / "runs", scenes_root=tmp_path / "scenes", echo=lambda *a: None)


def _patch_upstream(monkeypatch):
    import bench.run as br
    monkeypatch.setattr(br, "UPSTREAM", ("a", "b"))


def test_variant_of_builtin_reuses_upstream(tmp_path, monkeypatch):
    _patch_upstream(monkeypatch)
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
    _patch_upstream(monkeypatch)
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
    ctx = _ctx(tmp_path)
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
