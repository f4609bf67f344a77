"""A throwaway repository with tiny fake stages, for runner tests (real stages have their own tests)."""
from __future__ import annotations

import shutil
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

STAGE_SRC = '''
"""Fake stage: write a text file derived from its input and params."""
import json, os, time
from dataclasses import dataclass
from pathlib import Path

@dataclass(frozen=True)
class Params:
    value: str = "v"
    """Text appended to the input."""
    sleep: float = 0.0
    """Seconds to sleep half-way (kill tests)."""
    fail: bool = False
    """Raise instead of finishing."""
    count: int = 1
    """An integer param (type checks)."""

def run(ctx, params):
    text = ""
    if ctx.has_input("src"):
        text = (ctx.input("src") / "x.txt").read_text()
    out = ctx.output("out")
    (out / "x.txt").write_text(text + params.value)
    if params.sleep:
        for i in ctx.progress(range(int(params.sleep * 10)), "sleeping"):
            time.sleep(0.1)
    if params.fail:
        raise ValueError("fake failure requested")
    (out / "index.json").write_text(json.dumps({"schema": "files", "files": ["x.txt"]}))
    ctx.write_timings({"finished_at_s": time.time()})  # differs every run; no artifact holds it
'''

PIPELINE = '''
version: 1
default_profile: quick
stages:
  a:
    run: ./fake/a.py
    description: first
    inputs: {scene: scene.dir}
    outputs: {out: files}
    params: {value: A}
  b:
    run: ./fake/b.py
    description: second
    inputs: {src: a.out}
    outputs: {out: files}
    params: {value: B}
  c:
    run: ./fake/c.py
    description: third
    inputs: {src: b.out}
    outputs: {out: files}
    params: {value: C}
profiles:
  quick: {}
  paper: {c: {value: P}}
'''


def make_repo(tmp: Path, pipeline: str = PIPELINE, scene_yaml: str = "") -> Path:
    repo = tmp / "repo"
    (repo / "fake").mkdir(parents=True)
    shutil.copytree(REPO / "data_schemas", repo / "data_schemas")
    for n in "abc":
        (repo / "fake" / f"{n}.py").write_text(STAGE_SRC)
    (repo / "pipeline.yaml").write_text(textwrap.dedent(pipeline))
    scene = tmp / "scenes" / "s1"
    (scene / "images").mkdir(parents=True)
    (scene / "images" / "note.txt").write_text("a scene file")
    (scene / "scene.yaml").write_text(scene_yaml)
    return repo


def scene_run(tmp: Path, name: str = "s1", profile: str | None = None):
    from runner.engine import SceneRun
    return SceneRun(tmp / "repo", name, profile=profile, runs_root=tmp / "runs", scenes_root=tmp / "scenes")


def run_all(tmp: Path, force=(), name: str = "s1", profile: str | None = None):
    from runner.cli import run_scene_local
    sr = scene_run(tmp, name, profile)
    sr.validate()
    results = run_scene_local(sr, sr.select(), set(force))
    return {r.stage: r.state for r in results}, results


def cli_env(tmp: Path) -> dict:
    import os
    env = dict(os.environ)
    env["RUNNER_REPO"] = str(tmp / "repo")
    env["RUNNER_RUNS_DIR"] = str(tmp / "runs")
    env["RUNNER_SCENES_DIR"] = str(tmp / "scenes")
    env["PYTHONPATH"] = str(REPO)
    return env


def cli(tmp: Path, *args: str, timeout: float = 120):
    import subprocess
    return subprocess.run([sys.executable, "-m", "runner", *args], cwd=str(REPO), env=cli_env(tmp),
                          capture_output=True, text=True, timeout=timeout)
