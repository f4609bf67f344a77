"""Execution: failures, SIGKILL + resume, the scene lock, schema violations, custom stages."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict

from tests.runner.fake_repo import PIPELINE, REPO, cli, cli_env, make_repo, run_all, scene_run


def _digests(runs, scene="s1"):
    return {s: json.loads((runs / scene / s / "_stage.json").read_text())["outputs"]["out"]["digest"] for s in "abc"}


def test_failing_stage_one_line_log_kept_upstream_cached(tmp_path):
    make_repo(tmp_path, scene_yaml="params:\n  b: {fail: true}\n")
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 1
    err = [l for l in r.stderr.splitlines() if l.startswith("error:")]
    assert err == [f"error: stage b failed: ValueError: fake failure requested (log: {os.path.relpath(tmp_path / 'runs/s1/b/log.txt', REPO)})"]
    assert "resume with: python -m runner run s1" in r.stderr
    log = (tmp_path / "runs/s1/b/log.txt").read_text()
    assert "Traceback" in log and "fake failure requested" in log
    assert not (tmp_path / "runs/s1/c").exists(), "downstream must not run"
    assert not (tmp_path / "runs/s1/b/_stage.json").exists(), "nothing half-written published"
    rows = {x.stage: x.state for x in scene_run(tmp_path).states()}
    assert rows == {"a": "done", "b": "failed", "c": "missing"}
    (tmp_path / "scenes/s1/scene.yaml").write_text("")
    states, _ = run_all(tmp_path)
    assert states == {"a": "cached", "b": "ran", "c": "ran"}


def test_sigkill_mid_stage_then_resume_gives_same_digests(tmp_path):
    make_repo(tmp_path, scene_yaml="params:\n  b: {sleep: 3.0}\n")
    ref = tmp_path / "ref"
    ref.mkdir()
    make_repo(ref, scene_yaml="params:\n  b: {sleep: 3.0}\n")
    assert cli(ref, "run", "s1").returncode == 0
    p = subprocess.Popen([sys.executable, "-m", "runner", "run", "s1"], cwd=str(REPO), env=cli_env(tmp_path),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not (tmp_path / "runs/s1/.scratch/b/out/x.txt").exists() and time.time() < deadline:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (tmp_path / "runs/s1/b/_stage.json").exists()
    assert (tmp_path / "runs/s1/.lock").exists(), "the killed run leaves its lock behind"
    time.sleep(0.3)  # the child dies with its parent (PDEATHSIG)
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 0, r.stderr
    assert "taking over the stale lock" in r.stderr
    assert "s1/a: cached" in r.stdout and "s1/b: ran" in r.stdout
    assert _digests(tmp_path / "runs") == _digests(ref / "runs")


def test_lock_refuses_a_second_run(tmp_path):
    make_repo(tmp_path)
    (tmp_path / "runs/s1").mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (tmp_path / "runs/s1/.lock").write_text(json.dumps({"pid": holder.pid, "host": os.uname().nodename}))
        r = cli(tmp_path, "run", "s1")
        assert r.returncode == 2 and f"already being run by pid {holder.pid}" in r.stderr
        assert not (tmp_path / "runs/s1/a").exists()
    finally:
        holder.kill()
        holder.wait()


def test_schema_violation_names_artifact_file_and_field(tmp_path):
    repo = make_repo(tmp_path)
    (repo / "fake/b.py").write_text('''
import json
def run(ctx, params):
    out = ctx.output("out")
    (out / "index.json").write_text(json.dumps({"schema": "files", "files": "not-a-list"}))
''')
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 1
    assert "artifact b.out (files): index.json: field files: 'not-a-list' is not of type 'array'" in r.stderr


def test_payload_check_image_size_mismatch(tmp_path):
    repo = make_repo(tmp_path, PIPELINE.replace("outputs: {out: files}\n    params: {value: B}",
                                                "outputs: {out: image_set}\n    params: {}")
                     .replace("inputs: {src: b.out}", "inputs: {src: a.out}"))
    (repo / "fake/b.py").write_text('''
import json
import numpy as np
from PIL import Image
def run(ctx, params):
    out = ctx.output("out")
    Image.fromarray(np.zeros((4, 5, 3), np.uint8)).save(out / "v0.png")
    (out / "index.json").write_text(json.dumps({"schema": "image_set", "images": [
        {"id": "v0", "file": "v0.png", "width": 6, "height": 4}]}))
''')
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 1
    assert "artifact b.out (image_set): images[0]: v0.png is 5x4 but the index says 6x4" in r.stderr


def test_stage_exiting_without_outputs_or_writing_outside(tmp_path):
    repo = make_repo(tmp_path)
    (repo / "fake/b.py").write_text("def run(ctx, params):\n    pass\n")
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 1 and "exited 0 without writing its output 'out'" in r.stderr
    (repo / "fake/b.py").write_text('''
import json
def run(ctx, params):
    out = ctx.output("out")
    (out / "index.json").write_text(json.dumps({"schema": "files"}))
    (ctx.input("src") / "x.txt").write_text("overwritten upstream!")
''')
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 1 and "wrote outside its output folders: runs/s1/a/out/x.txt" in r.stderr
    rows = {x.stage: x for x in scene_run(tmp_path).states()}
    assert rows["a"].state == "stale" and "modified" in rows["a"].reason


def test_custom_stages_by_module_file_and_command(tmp_path):
    pipeline = PIPELINE.replace("run: ./fake/b.py", "run: fakepkg.bmod").replace(
        "    run: ./fake/c.py\n", f"    command: [{sys.executable}, fake/cmd.py, '{{in.src}}', '{{out.out}}', '{{params.value}}']\n")
    repo = make_repo(tmp_path, pipeline)
    (repo / "fakepkg").mkdir()
    (repo / "fakepkg/__init__.py").write_text("")
    (repo / "fakepkg/bmod.py").write_text((repo / "fake/b.py").read_text())
    (repo / "fake/cmd.py").write_text('''
import json, sys
from pathlib import Path
src, out, value = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
(out / "x.txt").write_text((src / "x.txt").read_text().upper() + value)
(out / "index.json").write_text(json.dumps({"schema": "files", "files": ["x.txt"]}))
''')
    sys.path.insert(0, str(repo))
    try:
        states, _ = run_all(tmp_path)
    finally:
        sys.path.remove(str(repo))
    assert states == {"a": "ran", "b": "ran", "c": "ran"}
    assert (tmp_path / "runs/s1/c/out/x.txt").read_text() == "ABC"


def test_custom_stage_in_scene_yaml_rewires_consumer(tmp_path):
    make_repo(tmp_path, scene_yaml='''
stages:
  shout:
    run: ./shout.py
    inputs: {src: a.out}
    outputs: {out: files}
  b:
    inputs: {src: shout.out}
''')
    (tmp_path / "scenes/s1/shout.py").write_text('''
import json
def run(ctx, params):
    out = ctx.output("out")
    (out / "x.txt").write_text((ctx.input("src") / "x.txt").read_text() + "!")
    (out / "index.json").write_text(json.dumps({"schema": "files"}))
''')
    states, _ = run_all(tmp_path)
    assert states == {"a": "ran", "shout": "ran", "b": "ran", "c": "ran"}
    assert (tmp_path / "runs/s1/c/out/x.txt").read_text() == "A!BC"


def test_status_json_and_explain(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    (tmp_path / "scenes/s1/scene.yaml").write_text("params:\n  c: {value: Q}\n")
    r = cli(tmp_path, "status", "s1", "--json")
    data = json.loads(r.stdout)
    assert [s["state"] for s in data["stages"]] == ["done", "done", "stale"]
    r = cli(tmp_path, "explain", "s1", "c")
    assert 'param value: "C" -> "Q"' in r.stdout
    r = cli(tmp_path, "explain", "s1", "a")
    assert "up to date" in r.stdout


def test_library_output_goes_to_the_log_not_the_console(tmp_path):
    """What a stage's process writes to fds 1 and 2 (C/C++ libraries such as pycolmap's glog, print,
    Python warnings, other loggers) lands in its log.txt; the console gets the stage lines and the
    stage's own warnings."""
    repo = make_repo(tmp_path)
    (repo / "fake/b.py").write_text('''
import json, logging, os, sys, warnings
def run(ctx, params):
    os.write(2, b"I20261215 12:00:00.000 timer.cc:1] a glog line from C++\\n")
    os.write(1, b"Ceres report on fd 1\\n")
    print("a print")
    print("a print to stderr", file=sys.stderr)
    warnings.warn("a Python warning")
    logging.getLogger("somelib").warning("another library's logger")
    ctx.log.info("an info line of the stage")
    ctx.log.warning("a warning of the stage")
    out = ctx.output("out")
    (out / "x.txt").write_text("B")
    (out / "index.json").write_text(json.dumps({"schema": "files", "files": ["x.txt"]}))
''')
    r = cli(tmp_path, "run", "s1")
    assert r.returncode == 0, r.stderr
    console = r.stdout + r.stderr
    log = (tmp_path / "runs/s1/b/log.txt").read_text()
    for line in ("a glog line from C++", "Ceres report on fd 1", "a print", "a print to stderr", "a Python warning",
                 "another library's logger", "an info line of the stage"):
        assert line in log and line not in console, line
    assert "  [b] warning: a warning of the stage" in r.stderr
    assert [ln.split(":")[0] for ln in r.stdout.splitlines()] == [
        "[1/3] s1/a", "[1/3] s1/a", "[2/3] s1/b", "[2/3] s1/b", "[3/3] s1/c", "[3/3] s1/c", "s1"]


def test_status_rows_are_typed_and_read_by_key(tmp_path):
    make_repo(tmp_path)
    run_all(tmp_path)
    row = scene_run(tmp_path).states()[0]
    assert (row.stage, row.state) == ("a", "done") and asdict(row)["key"] == row.key
