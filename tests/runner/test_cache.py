"""Cache semantics: what reruns when params, code or upstream bytes change."""
from __future__ import annotations

import json

import pytest

from tests.runner.fake_repo import make_repo, run_all, scene_run


def test_first_run_then_nothing_reruns(tmp_path):
    make_repo(tmp_path)
    states, _ = run_all(tmp_path)
    assert states == {"a": "ran", "b": "ran", "c": "ran"}
    assert (tmp_path / "runs/s1/c/out/x.txt").read_text() == "ABC"
    states, _ = run_all(tmp_path)
    assert states == {"a": "cached", "b": "cached", "c": "cached"}
    rows = {r.stage: r.state for r in scene_run(tmp_path).states()}
    assert rows == {"a": "done", "b": "done", "c": "done"}


def test_param_change_reruns_stage_and_downstream(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    (tmp_path / "scenes/s1/scene.yaml").write_text("params:\n  b: {value: Z}\n")
    rows = {r.stage: r for r in scene_run(tmp_path).states()}
    assert rows["a"].state == "done" and rows["b"].state == "stale"
    assert 'param value: "B" -> "Z"' in rows["b"].reason
    states, _ = run_all(tmp_path)
    assert states == {"a": "cached", "b": "ran", "c": "ran"}
    assert (tmp_path / "runs/s1/c/out/x.txt").read_text() == "AZC"


def test_upstream_rerun_with_identical_bytes_leaves_downstream_cached(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    d0 = json.loads((tmp_path / "runs/s1/a/_stage.json").read_text())["outputs"]["out"]["digest"]
    states, _ = run_all(tmp_path, force=["a"])
    assert states == {"a": "ran", "b": "cached", "c": "cached"}
    d1 = json.loads((tmp_path / "runs/s1/a/_stage.json").read_text())["outputs"]["out"]["digest"]
    assert d0 == d1


def test_timings_lie_beside_the_receipt_and_leave_the_digests_alone(tmp_path):
    """ctx.write_timings goes to <stage>/timings.json, published with the stage but no artifact: a rerun
    whose timings differ (they always do) still has the same output digest, so downstream stays cached."""
    make_repo(tmp_path)
    run_all(tmp_path)
    t0 = json.loads((tmp_path / "runs/s1/a/timings.json").read_text())["finished_at_s"]
    states, _ = run_all(tmp_path, force=["a"])
    assert states == {"a": "ran", "b": "cached", "c": "cached"}
    t1 = json.loads((tmp_path / "runs/s1/a/timings.json").read_text())["finished_at_s"]
    assert t1 > t0 and not list((tmp_path / "runs/s1/a/out").glob("timings.json"))


def test_a_stage_iterating_a_set_publishes_the_same_bytes_on_a_rerun(tmp_path):
    """String hashing is salted per process unless PYTHONHASHSEED is set: a stage that writes a set in its
    iteration order (as torch.jit.save writes a module's constants) would publish other bytes on every
    rerun, and rerun everything downstream. The runner starts stages with a fixed seed."""
    import os
    if "PYTHONHASHSEED" in os.environ:
        pytest.skip("PYTHONHASHSEED is set in this environment: the stages inherit it")
    repo = make_repo(tmp_path)
    src = (repo / "fake/a.py").read_text().replace(
        '"files": ["x.txt"]}', '"files": ["x.txt"], "order": list({f"name{i}" for i in range(32)})}')
    (repo / "fake/a.py").write_text(src)
    run_all(tmp_path)
    d0 = json.loads((tmp_path / "runs/s1/a/_stage.json").read_text())["outputs"]["out"]["digest"]
    for _ in range(2):
        states, _ = run_all(tmp_path, force=["a"])
        assert states == {"a": "ran", "b": "cached", "c": "cached"}
        assert json.loads((tmp_path / "runs/s1/a/_stage.json").read_text())["outputs"]["out"]["digest"] == d0


def test_code_change_reruns_that_stage(tmp_path):
    repo = make_repo(tmp_path)
    run_all(tmp_path)
    src = repo / "fake/b.py"
    src.write_text(src.read_text() + "\n# a comment changes the code digest\n")
    sr = scene_run(tmp_path)
    rows = {r.stage: r for r in sr.states()}
    assert rows["b"].state == "stale" and "code changed: fake/b.py" in rows["b"].reason
    states, _ = run_all(tmp_path)
    # b's output bytes are identical, so c stays cached
    assert states == {"a": "cached", "b": "ran", "c": "cached"}


def test_scene_file_change_reruns_ingest_like_stage(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    (tmp_path / "scenes/s1/images/note.txt").write_text("changed")
    states, _ = run_all(tmp_path)
    assert states["a"] == "ran" and states["b"] == "cached"


def test_profile_overrides_params(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    states, _ = run_all(tmp_path, profile="paper")
    assert states == {"a": "cached", "b": "cached", "c": "ran"}
    assert (tmp_path / "runs/s1/c/out/x.txt").read_text() == "ABP"


def test_tampered_output_is_detected_and_rebuilt(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    (tmp_path / "runs/s1/b/out/x.txt").write_text("tampered")
    rows = {r.stage: r for r in scene_run(tmp_path).states()}
    assert rows["b"].state == "stale" and "modified" in rows["b"].reason
    states, _ = run_all(tmp_path)
    assert states["b"] == "ran"
    assert (tmp_path / "runs/s1/c/out/x.txt").read_text() == "ABC"


def test_receipt_contents(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    r = json.loads((tmp_path / "runs/s1/b/_stage.json").read_text())
    for k in ("key", "code_digest", "params", "inputs", "outputs", "versions", "start", "duration_s", "peak_mem_mb"):
        assert k in r, k
    assert r["params"] == {"value": "B", "sleep": 0.0, "fail": False, "count": 1}
    assert r["peak_mem_mb"] > 1
    assert (tmp_path / "runs/s1/b/log.txt").is_file()


def test_file_named_by_a_param_is_part_of_the_key(tmp_path):
    repo = make_repo(tmp_path, scene_yaml="params:\n  b: {value: fake/model.onnx}\n")
    (repo / "fake/model.onnx").write_bytes(b"weights v1")
    run_all(tmp_path)
    (repo / "fake/model.onnx").write_bytes(b"weights v2")
    rows = {r.stage: r for r in scene_run(tmp_path).states()}
    assert rows["b"].state == "stale" and "param:value" in rows["b"].reason
