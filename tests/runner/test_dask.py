"""The Dask executor on a LocalCluster (127.0.0.1): two scenes in parallel, same outputs as local."""
from __future__ import annotations

import json

from tests.runner.fake_repo import cli, make_repo


def test_dask_localcluster_two_scenes(tmp_path):
    make_repo(tmp_path)
    s2 = tmp_path / "scenes/s2"
    (s2 / "images").mkdir(parents=True)
    (s2 / "scene.yaml").write_text("params:\n  b: {value: X}\n")
    r = cli(tmp_path, "run", "s1", "s2", "--executor", "dask", timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (tmp_path / "runs/s1/c/out/x.txt").read_text() == "ABC"
    assert (tmp_path / "runs/s2/c/out/x.txt").read_text() == "AXC"
    assert not (tmp_path / "runs/s1/.lock").exists() and not (tmp_path / "runs/s2/.lock").exists()
    rec = json.loads((tmp_path / "runs/s2/b/_stage.json").read_text())
    assert rec["params"]["value"] == "X"
    r = cli(tmp_path, "run", "s1", "s2", "--executor", "dask", timeout=240)
    assert r.returncode == 0 and r.stdout.count(": cached") == 6, r.stdout
