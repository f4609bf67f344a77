"""pipeline.yaml / scene.yaml validation: refused before anything runs, one line with file:LINE and the fix."""
from __future__ import annotations

import pytest

from runner.context import SpecError
from tests.runner.fake_repo import PIPELINE, cli, make_repo, run_all, scene_run


def _err(tmp_path, pipeline=PIPELINE, scene_yaml="") -> str:
    make_repo(tmp_path, pipeline, scene_yaml)
    with pytest.raises(SpecError) as e:
        sr = scene_run(tmp_path)
        sr.validate()
    assert not (tmp_path / "runs/s1/a").exists(), "nothing may run before validation passes"
    return str(e.value)


def test_cycle(tmp_path):
    msg = _err(tmp_path, PIPELINE.replace("inputs: {scene: scene.dir}", "inputs: {src: c.out}"))
    assert "cycle" in msg and "pipeline.yaml:" in msg and "a" in msg


def test_misspelt_input_suggests(tmp_path):
    msg = _err(tmp_path, PIPELINE.replace("inputs: {src: a.out}", "inputs: {src: a.otu}"))
    assert msg.startswith("pipeline.yaml:14:") and "did you mean 'a.out'" in msg


def test_unknown_stage_in_input(tmp_path):
    msg = _err(tmp_path, PIPELINE.replace("inputs: {src: b.out}", "inputs: {src: bb.out}"))
    assert "pipeline.yaml:20:" in msg and "did you mean 'b'" in msg


def test_unknown_schema(tmp_path):
    msg = _err(tmp_path, PIPELINE.replace("outputs: {out: files}\n    params: {value: B}", "outputs: {out: image_sett}\n    params: {value: B}"))
    assert "unknown schema 'image_sett'" in msg and "did you mean 'image_set'" in msg


def test_unknown_param_and_wrong_type(tmp_path):
    msg = _err(tmp_path, PIPELINE.replace("params: {value: B}", "params: {valeu: B}"))
    assert msg.startswith("pipeline.yaml:16:") and "did you mean 'value'" in msg
    msg = _err(tmp_path / "t2", PIPELINE.replace("params: {value: B}", "params: {count: lots}"))
    assert "expected an integer" in msg and "pipeline.yaml:16:" in msg


def test_scene_yaml_param_errors_name_scene_yaml(tmp_path):
    msg = _err(tmp_path, scene_yaml="profile: quick\nparams:\n  c:\n    count: 1.5\n")
    assert msg.startswith("scenes/s1/scene.yaml:4:") and "expected an integer" in msg


def test_yaml_python_tag_refused(tmp_path):
    msg = _err(tmp_path, scene_yaml="params: !!python/object/apply:os.system [echo pwned]\n")
    assert "scene.yaml:1:" in msg and "not allowed" in msg


def test_duplicate_stage_is_refused(tmp_path):
    msg = _err(tmp_path, PIPELINE.replace("profiles:", "  a:\n    run: ./fake/a.py\n    outputs: {out: files}\nprofiles:"))
    assert "duplicate key 'a'" in msg


def test_scene_path_outside_scene_refused(tmp_path):
    msg = _err(tmp_path, scene_yaml="gt_mesh: ../../etc/passwd\n")
    assert "outside the scene folder" in msg and "scene.yaml:1:" in msg


def test_bad_scene_names(tmp_path):
    make_repo(tmp_path)
    for bad in ("../x", "a/b", "..", "x y"):
        r = cli(tmp_path, "run", bad)
        assert r.returncode == 2 and "letters, digits" in r.stderr, (bad, r.stderr)


def test_unknown_profile(tmp_path):
    make_repo(tmp_path)
    r = cli(tmp_path, "run", "s1", "--profile", "papr")
    assert r.returncode == 2 and "profile 'papr'" in r.stderr


def test_cli_prints_one_line_for_cycle(tmp_path):
    make_repo(tmp_path, PIPELINE.replace("inputs: {scene: scene.dir}", "inputs: {src: c.out}"))
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "cycle" in r.stderr


def test_missing_module_is_skipped_with_clear_line(tmp_path):
    make_repo(tmp_path, PIPELINE.replace("run: ./fake/c.py", "run: stages_not_there.c"))
    states, summ = run_all(tmp_path)
    assert states == {"a": "ran", "b": "ran", "c": "not_implemented"}
    r = cli(tmp_path, "run", "s1", "--only", "c")
    assert r.returncode == 2 and "not implemented yet" in r.stderr


def test_scene_yaml_params_for_unknown_stage_refused(tmp_path):
    # a misspelt stage name under params would otherwise be ignored and every stage run with its defaults
    msg = _err(tmp_path, scene_yaml="profile: quick\nparams:\n  cc:\n    count: 1\n")
    assert msg.startswith("scenes/s1/scene.yaml:3:") and "unknown stage 'cc'" in msg and "did you mean 'c'" in msg
