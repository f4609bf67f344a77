"""What tools (the bench) ask of a scene's runs instead of rebuilding the DAG or the layout: ``Pipeline``'s
orders, ``SceneRun.input_dir`` and ``RunsFolder.adopt``."""
from __future__ import annotations

import os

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
    assert sr.pipe.order == ["a", "b", "c", "d"]                   # DAG order, not file order
    assert sr.pipe.upstream("d") == ["a", "b", "c"] and sr.pipe.upstream("a") == []
    assert sr.pipe.downstream("b") == ["c", "d"] and sr.pipe.downstream("a") == ["b", "c", "d"]
    assert sr.pipe.unaffected({"c": {}}) == ["a", "b"]
    assert sr.pipe.unaffected(["b"]) == ["a"] and sr.pipe.unaffected(["d"]) == ["a", "b", "c"]
    assert sr.pipe.unaffected(["not_a_stage"]) == ["a", "b", "c", "d"]


def test_input_dir_follows_the_wiring(tmp_path):
    make_repo(tmp_path, pipeline=DIAMOND)
    sr = scene_run(tmp_path)
    assert sr.input_dir("a", "scene") == tmp_path / "scenes" / "s1"
    assert sr.input_dir("d", "src") is None                       # c has not published yet
    run_all(tmp_path)
    sr = scene_run(tmp_path)
    runs = sr.folder.root
    assert sr.input_dir("d", "src") == runs / "c" / "out" and sr.input_dir("d", "other") == runs / "a" / "out"
    assert (sr.input_dir("d", "src") / "x.txt").read_text().endswith("v")


def test_adopt_stage_is_seen_as_cached(tmp_path):
    """A copy of another run's published stage keeps its mtimes, so a run with the same key sees it
    as done; an identical copy is left alone, a different one replaced."""
    make_repo(tmp_path)
    run_all(tmp_path)
    src = scene_run(tmp_path)
    (tmp_path / "scenes" / "s2" / "images").mkdir(parents=True)
    (tmp_path / "scenes" / "s2" / "images" / "note.txt").write_text("a scene file")
    dst = scene_run(tmp_path, "s2")
    assert dst.folder.adopt(src.folder, "a") and dst.folder.adopt(src.folder, "b")
    mt = os.stat(dst.folder.stage_dir("a") / "out" / "x.txt").st_mtime_ns
    assert mt == os.stat(src.folder.stage_dir("a") / "out" / "x.txt").st_mtime_ns
    states = {r.stage: r.state for r in dst.states()}
    assert states == {"a": "done", "b": "done", "c": "missing"}
    assert dst.folder.adopt(src.folder, "a") and os.stat(dst.folder.stage_dir("a") / "out" / "x.txt").st_mtime_ns == mt
    (tmp_path / "scenes" / "s3" / "images").mkdir(parents=True)
    assert not dst.folder.adopt(scene_run(tmp_path, "s3").folder, "a")   # nothing published there
