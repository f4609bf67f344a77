"""runner.api: what tools (the bench) ask of a scene's runs instead of rebuilding the DAG or the layout."""
from __future__ import annotations

import os

from runner.api import adopt_stage, input_dir, stage_order, unaffected_stages, upstream_stages

from .fake_repo import make_repo, run_all, scene_run

DIAMOND = """
version: 1
default_profile: quick
stages:
  d:
    run: ./fake/c.py
    description: reads a and c
    inputs: {src: c.out, other: "a.out?"}
    outputs: {out: files}
  c:
    run: ./fake/c.py
    description: third
    inputs: {src: b.out}
    outputs: {out: files}
  a:
    run: ./fake/a.py
    description: first
    inputs: {scene: scene.dir}
    outputs: {out: files}
  b:
    run: ./fake/b.py
    description: second
    inputs: {src: a.out}
    outputs: {out: files}
profiles:
  quick: {}
"""


def test_order_upstream_and_unaffected(tmp_path):
    make_repo(tmp_path, pipeline=DIAMOND)
    sr = scene_run(tmp_path)
    assert stage_order(sr) == ["a", "b", "c", "d"]                 # DAG order, not file order
    assert upstream_stages(sr, "d") == ["a", "b", "c"] and upstream_stages(sr, "a") == []
    assert unaffected_stages(sr, {"c": {}}) == ["a", "b"]
    assert unaffected_stages(sr, ["b"]) == ["a"] and unaffected_stages(sr, ["d"]) == ["a", "b", "c"]
    assert unaffected_stages(sr, ["not_a_stage"]) == ["a", "b", "c", "d"]


def test_input_dir_follows_the_wiring(tmp_path):
    make_repo(tmp_path, pipeline=DIAMOND)
    sr = scene_run(tmp_path)
    assert input_dir(sr, "a", "scene") == tmp_path / "scenes" / "s1"
    assert input_dir(sr, "d", "src") is None                       # c has not published yet
    run_all(tmp_path)
    sr = scene_run(tmp_path)
    assert input_dir(sr, "d", "src") == sr.runs / "c" / "out" and input_dir(sr, "d", "other") == sr.runs / "a" / "out"
    assert (input_dir(sr, "d", "src") / "x.txt").read_text().endswith("v")


def test_adopt_stage_is_seen_as_cached(tmp_path):
    """A copy of another run's published stage keeps its mtimes, so a run with the same key sees it
    as done; an identical copy is left alone, a different one replaced."""
    make_repo(tmp_path)
    run_all(tmp_path)
    src = scene_run(tmp_path)
    (tmp_path / "scenes" / "s2" / "images").mkdir(parents=True)
    (tmp_path / "scenes" / "s2" / "images" / "note.txt").write_text("a scene file")
    dst = scene_run(tmp_path, "s2")
    assert adopt_stage(src, dst, "a") and adopt_stage(src, dst, "b")
    mt = os.stat(dst.stage_dir("a") / "out" / "x.txt").st_mtime_ns
    assert mt == os.stat(src.stage_dir("a") / "out" / "x.txt").st_mtime_ns
    states = {r.stage: r.state for r in dst.states()}
    assert states == {"a": "done", "b": "done", "c": "missing"}
    assert adopt_stage(src, dst, "a") and os.stat(dst.stage_dir("a") / "out" / "x.txt").st_mtime_ns == mt
    (tmp_path / "scenes" / "s3" / "images").mkdir(parents=True)
    assert not adopt_stage(scene_run(tmp_path, "s3"), dst, "a")   # nothing published there
