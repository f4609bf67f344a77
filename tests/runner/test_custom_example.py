"""The README's worked example: examples/clahe.py inserted before a consumer by scene.yaml only."""
from __future__ import annotations

import json

import numpy as np

from tests.runner.fake_repo import REPO, make_repo, run_all

PIPE = '''
version: 1
stages:
  a:
    run: ./fake/make_images.py
    inputs: {scene: scene.dir}
    outputs: {images: image_set}
  b:
    run: ./fake/mean.py
    inputs: {images: a.images}
    outputs: {out: files}
profiles: {quick: {}}
'''


def test_clahe_example_rewires_consumer(tmp_path):
    repo = make_repo(tmp_path, PIPE, scene_yaml=f'''
stages:
  clahe:
    run: ./clahe.py
    inputs: {{images: a.images}}
    outputs: {{images: image_set}}
    params: {{clip_limit: 3.0}}
  b:
    inputs: {{images: clahe.images}}
''')
    (tmp_path / "scenes/s1/clahe.py").write_text((REPO / "examples/clahe.py").read_text())
    (repo / "fake/make_images.py").write_text('''
import numpy as np
from stages.common.io import write_image_set
def run(ctx, params):
    rng = np.random.default_rng(0)
    ims = [(rng.random((32, 40, 3)) * 60 + 80).astype(np.uint8) for _ in range(3)]
    write_image_set(ctx.output("images"), ["v0", "v1", "v2"], ims)
''')
    (repo / "fake/mean.py").write_text('''
import json
from stages.common.io import read_image_set
def run(ctx, params):
    idx, ims = read_image_set(ctx.input("images"))
    out = ctx.output("out")
    (out / "index.json").write_text(json.dumps({"schema": "files", "std": [float(i.std()) for i in ims]}))
''')
    states, _ = run_all(tmp_path)
    assert states == {"a": "ran", "clahe": "ran", "b": "ran"}
    std = json.loads((tmp_path / "runs/s1/b/out/index.json").read_text())["std"]
    raw = np.array(__import__("PIL.Image", fromlist=["Image"]).open(tmp_path / "runs/s1/a/images/v0.png")).std()
    assert std[0] > raw * 1.2, "CLAHE must raise the contrast of the low-contrast input"
    rec = json.loads((tmp_path / "runs/s1/clahe/_stage.json").read_text())
    assert rec["params"] == {"clip_limit": 3.0, "tile": 8}
