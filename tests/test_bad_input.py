"""Bad-input suite (issue 10): every case is refused with exactly one ``error:`` line that names the
file or field (and the fix), a non-zero exit, nothing newly published (no new ``_stage.json``, no
stage folder with outputs) and the upstream cache intact (published stages byte-identical).

Runner/spec cases use the fake repository of tests/runner (one cached upstream stage ``a``, copied
per case); stage cases use the real stages on tiny images (64-160 px PNGs made here), with one
cached upstream run per group (module-scoped fixtures).

Also checked here: 16-bit, grayscale, CMYK and mixed-size photos are VALID input. They are not
refused but converted to 8-bit sRGB RGB PNGs of their own sizes by ingest
(``test_valid_16bit_gray_cmyk_mixed_sizes_are_ingested``).

The CLI runs in-process (``runner.cli.main``) to keep the file fast; stages still run in their
worker subprocess, whose output is captured at the file-descriptor level.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.runner.fake_repo import PIPELINE, make_repo

REPO = Path(__file__).resolve().parents[1]


# -- helpers ------------------------------------------------------------------------------------
@contextlib.contextmanager
def _env(repo: Path, scenes: Path, runs: Path):
    import runner.cli as cli
    old = (cli.REPO, cli.SCENES, os.environ.get("RUNNER_RUNS_DIR"), os.environ.get("RUNNER_NO_TQDM"))
    cli.REPO, cli.SCENES = Path(repo), Path(scenes)
    os.environ["RUNNER_RUNS_DIR"] = str(runs)
    os.environ["RUNNER_NO_TQDM"] = "1"
    try:
        yield
    finally:
        cli.REPO, cli.SCENES = old[0], old[1]
        for k, v in (("RUNNER_RUNS_DIR", old[2]), ("RUNNER_NO_TQDM", old[3])):
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _main(repo: Path, root: Path, *args: str) -> int:
    import runner.cli as cli
    with _env(repo, root / "scenes", root / "runs"):
        return cli.main(list(args))


def _snap(runs: Path) -> dict:
    """sha256 of every file of every published stage (a folder with a receipt), and the other stage folders."""
    out: dict = {}
    if not runs.is_dir():
        return out
    for scene in sorted(p for p in runs.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for d in sorted(p for p in scene.iterdir() if p.is_dir() and not p.name.startswith(".")):
            key = f"{scene.name}/{d.name}"
            if (d / "_stage.json").is_file():
                out[key] = {str(f.relative_to(d)): hashlib.sha256(f.read_bytes()).hexdigest()
                            for f in sorted(d.rglob("*")) if f.is_file()}
            else:
                out[key] = None
    return out


def _check(rc: int, err: str, runs: Path, before: dict, *needles: str) -> str:
    """The refusal contract; returns the error line."""
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert rc != 0, err
    assert len(lines) == 1, f"expected exactly one error line, got {len(lines)}:\n{err}"
    assert "Traceback" not in err, err
    line = lines[0]
    for n in needles:
        assert n in line, f"{n!r} not in {line!r}"
    after = _snap(runs)
    for k, v in before.items():
        if v is not None:
            assert after.get(k) == v, f"published stage {k} changed"
    for k, v in after.items():
        if k not in before or before[k] is None:
            assert v is None, f"stage {k} was newly published"
            d = runs / k
            extra = {p.name for p in d.iterdir()} - {"log.txt", "_failed.json"}
            assert not extra, f"stage folder {k} holds outputs {sorted(extra)} after a refusal"
    print(line)  # shown with pytest -rP
    return line


def _refused(capfd, repo: Path, root: Path, *args: str, needles=(), before: dict | None = None) -> str:
    before = _snap(root / "runs") if before is None else before
    capfd.readouterr()
    rc = _main(repo, root, *args)
    err = capfd.readouterr().err
    return _check(rc, err, root / "runs", before, *needles)


def _photo(seed: int, h: int = 96, w: int = 128) -> np.ndarray:
    """A smooth random BGR photo [h, w, 3] uint8."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8 + 2, w // 8 + 2, 3)).astype(np.float32)
    return np.clip(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


def _views(seed: int, n: int, h: int = 120, w: int = 160) -> list[np.ndarray]:
    """n overlapping views of one textured plane (random homographies of a big texture)."""
    rng = np.random.default_rng(seed)
    tex = _photo(seed, 480, 640)
    cv2.putText(tex, "AB12", (50, 200), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 8)
    out = []
    for k in range(n):
        src = np.float32([[120, 80], [520, 80], [520, 400], [120, 400]])
        dst = np.float32([[0, 0], [w, 0], [w, h], [0, h]]) + rng.normal(0, 8, (4, 2)).astype(np.float32)
        src = src + np.float32([k * 25, k * 8])
        H = cv2.getPerspectiveTransform(src, dst)
        out.append(cv2.warpPerspective(tex, H, (w, h)))
    return out


def _scene(root: Path, name: str, images: dict[str, np.ndarray | bytes] | None, scene_yaml: str = "") -> Path:
    d = root / "scenes" / name
    (d / "images").mkdir(parents=True, exist_ok=True)
    for fn, im in (images or {}).items():
        if isinstance(im, bytes):
            (d / "images" / fn).write_bytes(im)
        else:
            assert cv2.imwrite(str(d / "images" / fn), im)
    if scene_yaml:
        (d / "scene.yaml").write_text(textwrap.dedent(scene_yaml))
    return d


def _copy(base: Path, dst: Path) -> Path:
    shutil.copytree(base, dst, symlinks=True)
    return dst


# -- the fake repository with stage a published ----------------------------------------------------
@pytest.fixture(scope="module")
def fake_base(tmp_path_factory):
    root = tmp_path_factory.mktemp("fake_base")
    repo = make_repo(root)
    assert _main(repo, root, "run", "s1", "--until", "a") == 0
    assert (root / "runs/s1/a/_stage.json").is_file()
    return root


@pytest.fixture
def fake(fake_base, tmp_path):
    """(repo, root) of a private copy of the fake repository with stage a cached."""
    root = _copy(fake_base, tmp_path / "w")
    return root / "repo", root


def _pipeline(repo: Path, text: str) -> None:
    (repo / "pipeline.yaml").write_text(textwrap.dedent(text))


def _custom(root: Path, src: str, outputs: str = "{out: files}", extra: str = "") -> None:
    """Add stage ``bad`` (a file outside the scene folder) reading a.out, via scene.yaml ``stages:``."""
    path = root / "custom" / "bad.py"
    path.parent.mkdir(exist_ok=True)
    path.write_text(textwrap.dedent(src))
    (root / "scenes/s1/scene.yaml").write_text(
        f"{extra}stages:\n  bad:\n    run: {path}\n    inputs: {{src: a.out}}\n    outputs: {outputs}\n")


# -- pipeline.yaml ------------------------------------------------------------------------------
PIPELINE_CASES = {  # name: (text replaced in PIPELINE, replacement, what the one error line must name)
    "cycle": ("inputs: {scene: scene.dir}", "inputs: {src: c.out}", ("pipeline.yaml:", "cycle", "rewire")),
    "misspelt_input": ("inputs: {src: a.out}", "inputs: {src: a.otu}", ("pipeline.yaml:14:", "did you mean 'a.out'")),
    "unknown_param": ("params: {value: B}", "params: {valeu: B}",
                      ("pipeline.yaml:16:", "no param 'valeu'", "did you mean 'value'")),
    "wrong_type": ("params: {value: B}", "params: {count: lots}", ("pipeline.yaml:16:", "b.count", "expected an integer")),
    "python_object_tag": ("params: {value: B}", "params: !!python/object/apply:os.system [touch pwned]",
                          ("pipeline.yaml:16:", "not allowed")),
    "python_name_tag_scalar": ("description: second", "description: !!python/name:os.system",
                               ("pipeline.yaml:13:", "not allowed")),
    "invalid_yaml_syntax": ("params: {value: B}", "params: {value: B", ("pipeline.yaml:", "invalid YAML")),
    "unknown_top_level_key": ("default_profile: quick", "default_profil: quick",
                              ("pipeline.yaml:3:", "did you mean 'default_profile'")),
    "command_as_shell_string": ("run: ./fake/c.py", "command: python x.py {in.src}",
                                ("pipeline.yaml:18:", "command must be a list")),
}


@pytest.mark.parametrize("case", list(PIPELINE_CASES))
def test_pipeline_refused(fake, capfd, case):
    repo, root = fake
    old, new, needles = PIPELINE_CASES[case]
    assert old in PIPELINE
    _pipeline(repo, PIPELINE.replace(old, new))
    _refused(capfd, repo, root, "run", "s1", needles=needles)
    assert not (REPO / "pwned").exists() and not (root / "pwned").exists()


# -- scene.yaml / NAME / CLI --------------------------------------------------------------------
SCENE_YAML_CASES = {  # name: (scenes/s1/scene.yaml, what the one error line must name)
    "path_outside_scene": ("description: x\ngt_mesh: ../../etc/passwd\n",
                           ("scenes/s1/scene.yaml:2:", "gt_mesh", "outside the scene folder")),
    "absolute_path": ("masks: /etc\n", ("scenes/s1/scene.yaml:1:", "masks", "outside the scene folder")),
    "unknown_key_did_you_mean": ("profle: quick\n", ("scenes/s1/scene.yaml:1:", "'profle'", "did you mean 'profile'")),
    "python_tag": ("params: !!python/object/apply:os.system [touch pwned]\n", ("scenes/s1/scene.yaml:1:", "not allowed")),
    "param_misspelt": ("params:\n  b:\n    cuont: 2\n", ("scenes/s1/scene.yaml:3:", "did you mean 'count'")),
    "command_as_shell_string": ("stages:\n  bad:\n    command: python x.py {in.src}\n    inputs: {src: a.out}\n"
                                "    outputs: {out: files}\n", ("scenes/s1/scene.yaml:3:", "command must be a list")),
}


@pytest.mark.parametrize("case", list(SCENE_YAML_CASES))
def test_scene_yaml_refused(fake, capfd, case):
    repo, root = fake
    text, needles = SCENE_YAML_CASES[case]
    (root / "scenes/s1/scene.yaml").write_text(text)
    _refused(capfd, repo, root, "run", "s1", needles=needles)
    assert not (REPO / "pwned").exists() and not (root / "pwned").exists()


@pytest.mark.parametrize("name", ["../s1", "a/b", ".."])
def test_bad_scene_name(fake, capfd, name):
    repo, root = fake
    _refused(capfd, repo, root, "run", name, needles=(repr(name), "letters, digits"))


def test_unknown_profile(fake, capfd):
    repo, root = fake
    _refused(capfd, repo, root, "run", "s1", "--profile", "papr", needles=("profile 'papr'", "known: paper, quick"))


def test_only_unknown_stage(fake, capfd):
    repo, root = fake
    _refused(capfd, repo, root, "run", "s1", "--only", "bb", needles=("--only bb", "unknown stage", "did you mean 'b'"))


# -- custom stages ------------------------------------------------------------------------------
def test_custom_stage_raises_at_import(fake, capfd):
    repo, root = fake
    _custom(root, "raise RuntimeError('broken at import')\n")
    _refused(capfd, repo, root, "run", "s1", needles=("scenes/s1/scene.yaml:3:", "'bad'", "RuntimeError: broken at import"))


def test_custom_module_stage_with_syntax_error(fake, capfd, monkeypatch):
    repo, root = fake
    (repo / "badpkg").mkdir()
    (repo / "badpkg/__init__.py").write_text("")
    (repo / "badpkg/stage.py").write_text("def run(ctx, params)\n    pass\n")
    monkeypatch.syspath_prepend(str(repo))
    _pipeline(repo, PIPELINE.replace("run: ./fake/b.py", "run: badpkg.stage"))
    _refused(capfd, repo, root, "run", "s1", needles=("pipeline.yaml:", "badpkg.stage", "SyntaxError"))


CUSTOM_CASES = {  # name: (source of stage "bad" reading a.out, its outputs, what the one error line must name)
    "unknown_schema": ("def run(ctx, params):\n    pass\n", "{out: image_sett}",
                       ("scene.yaml:", "unknown schema 'image_sett'", "did you mean 'image_set'")),
    "writes_outside_its_output": ("""
        import json
        def run(ctx, params):
            out = ctx.output("out")
            (out / "index.json").write_text(json.dumps({"schema": "files"}))
            (ctx.input("src").parent / "stray.txt").write_text("not mine")
        """, "{out: files}", ("stage bad failed", "wrote outside its output folders: runs/s1/a/stray.txt")),
    "exits_0_without_outputs": ("def run(ctx, params):\n    pass\n", "{out: files}",
                                ("stage bad failed", "exited 0 without writing its output 'out'")),
    "index_not_json": ("""
        def run(ctx, params):
            (ctx.output("out") / "index.json").write_text("{not json")
        """, "{out: files}", ("artifact bad.out (files)", "index.json: not valid JSON")),
    "disk_full": ("""
        import errno, os
        def run(ctx, params):
            p = ctx.output("out") / "big.bin"
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(p))
        """, "{out: files}", ("stage bad failed", "disk full", "big.bin")),
    "depth_exr_with_nan_where_confident": ("""
        import json
        import numpy as np
        from stages.common.io import write_exr
        def run(ctx, params):
            out = ctx.output("out")
            d = np.ones((8, 8), np.float32); d[2, 3] = np.nan
            write_exr(out / "v0.exr", d)
            write_exr(out / "v0_conf.exr", np.ones((8, 8), np.float32))
            (out / "index.json").write_text(json.dumps({"schema": "depth_set", "frame": "unit",
                "units": "unit sphere", "depths": [{"id": "v0", "depth": "v0.exr", "confidence": "v0_conf.exr",
                "width": 8, "height": 8}]}))
        """, "{out: depth_set}", ("artifact bad.out (depth_set)", "depths[0].depth", "v0.exr", "NaN")),
    "camera_set_non_orthonormal_rotation": ("""
        import json
        import numpy as np
        def run(ctx, params):
            M = np.eye(4); M[0, 0] = 1.3
            cam = {"id": "v0", "width": 8, "height": 8, "K": [[10, 0, 4], [0, 10, 4], [0, 0, 1]],
                   "cam_from_world": M.tolist()}
            (ctx.output("out") / "index.json").write_text(json.dumps({"schema": "camera_set",
                "convention": "opencv", "world_from_unit": np.eye(4).tolist(), "cameras": [cam]}))
        """, "{out: camera_set}", ("artifact bad.out (camera_set)", "cameras[0] (v0).cam_from_world", "not orthonormal")),
    "mask_set_with_rgb_mask": ("""
        import json
        import numpy as np
        from PIL import Image
        def run(ctx, params):
            out = ctx.output("out")
            Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(out / "v0.png")
            (out / "index.json").write_text(json.dumps({"schema": "mask_set", "foreground_value": 255,
                "masks": [{"id": "v0", "file": "v0.png", "width": 8, "height": 8}]}))
        """, "{out: mask_set}", ("artifact bad.out (mask_set)", "masks[0].file", "single-channel")),
    "image_set_listing_a_missing_file": ("""
        import json
        def run(ctx, params):
            (ctx.output("out") / "index.json").write_text(json.dumps({"schema": "image_set", "color": "srgb8",
                "images": [{"id": "v0", "file": "v0.png", "width": 8, "height": 8}]}))
        """, "{out: image_set}", ("artifact bad.out (image_set)", "images[0].file", "v0.png does not exist")),
}


@pytest.mark.parametrize("case", list(CUSTOM_CASES))
def test_custom_stage_refused(fake, capfd, case):
    repo, root = fake
    src, outputs, needles = CUSTOM_CASES[case]
    _custom(root, src, outputs=outputs)
    _refused(capfd, repo, root, "run", "s1", "--until", "bad", needles=needles)


def test_disk_full_while_publishing(fake, capfd, monkeypatch):
    repo, root = fake
    from runner import files
    real = files.write_json

    def full(path, data, **kw):
        if Path(path).name == files.RECEIPT:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, data, **kw)

    monkeypatch.setattr(files, "write_json", full)
    _refused(capfd, repo, root, "run", "s1", "--until", "b", needles=("stage b failed", "disk full while publishing"))


def test_two_concurrent_runs_of_one_scene(fake, capfd):
    repo, root = fake
    (root / "scenes/s1/scene.yaml").write_text("params:\n  b: {sleep: 20.0}\n")
    env = dict(os.environ, RUNNER_REPO=str(repo), RUNNER_RUNS_DIR=str(root / "runs"),
               RUNNER_SCENES_DIR=str(root / "scenes"), PYTHONPATH=str(REPO), RUNNER_NO_TQDM="1")
    first = subprocess.Popen([sys.executable, "-m", "runner", "run", "s1"], cwd=str(REPO), env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while not (root / "runs/s1/.scratch/b/out/x.txt").exists() and time.time() < deadline:
            time.sleep(0.05)
        assert (root / "runs/s1/.lock").exists()
        before = _snap(root / "runs")
        _refused(capfd, repo, root, "run", "s1", before=before,
                 needles=("scene 's1' is already being run by pid", str(first.pid), "wait for it to finish"))
    finally:
        first.kill()
        first.wait()


# -- real stages: photos -------------------------------------------------------------------------
GOOD = {"p0.png": _photo(1), "p1.png": _photo(2)}


def _ingest_refused(capfd, tmp_path, files: dict, *needles: str, scene_yaml: str = "") -> str:
    _scene(tmp_path, "ph", {**GOOD, **files}, scene_yaml)
    return _refused(capfd, REPO, tmp_path, "run", "ph", "--until", "ingest", needles=("stage ingest failed",) + needles)


_PNG = cv2.imencode(".png", _photo(3))[1].tobytes()
_JPG = cv2.imencode(".jpg", _photo(3))[1].tobytes()
INGEST_CASES = {  # name: (photos added to two good ones, what the one error line must name)
    "corrupt_image": ({"bad.jpg": b"\xff\xd8\xff\xe0 this is not a JPEG" * 20},
                      ("only 2 usable image(s), need >= 3", "bad.jpg (unreadable", "replace the broken files")),
    "truncated_png": ({"cut.png": _PNG[: len(_PNG) // 2]}, ("only 2 usable", "cut.png (truncated")),
    "truncated_jpeg": ({"cut.jpg": _JPG[: len(_JPG) // 2]}, ("only 2 usable", "cut.jpg (truncated")),
    "zero_byte_image": ({"empty.png": b""}, ("only 2 usable", "empty.png (empty file)")),
    "one_by_one_image": ({"dot.png": np.zeros((1, 1, 3), np.uint8)}, ("only 2 usable", "dot.png (too small (1x1 px")),
}


@pytest.mark.parametrize("case", list(INGEST_CASES))
def test_ingest_refused(tmp_path, capfd, case):
    files, needles = INGEST_CASES[case]
    _ingest_refused(capfd, tmp_path, files, *needles)


def test_one_image(tmp_path, capfd):
    _scene(tmp_path, "ph", {"only.png": _photo(4)})
    _refused(capfd, REPO, tmp_path, "run", "ph", "--until", "ingest",
             needles=("stage ingest failed", "only 1 usable image(s), need >= 3", "add photos"))


def test_gt_mesh_that_is_not_a_mesh(tmp_path, capfd):
    d = _scene(tmp_path, "ph", {**GOOD, "p2.png": _photo(5)}, "gt_mesh: gt.ply\n")
    (d / "gt.ply").write_text("this is not a mesh\n")
    _refused(capfd, REPO, tmp_path, "run", "ph", "--until", "ingest",
             needles=("stage ingest failed", "scene.yaml gt_mesh gt.ply: cannot be read"))


def test_unknown_source(tmp_path, capfd):
    _scene(tmp_path, "ph", {**GOOD, "p2.png": _photo(5)}, "source: photoz\n")
    _refused(capfd, REPO, tmp_path, "run", "ph", "--until", "ingest",
             needles=("stage ingest failed", "source: 'photoz'", "use photos or synthetic"))


def test_real_stage_param_wrong_type(tmp_path, capfd):
    _scene(tmp_path, "ph", {**GOOD}, "params:\n  depth:\n    num_planes: many\n")
    _refused(capfd, REPO, tmp_path, "run", "ph", needles=("scenes/ph/scene.yaml:3:", "depth.num_planes", "expected an integer"))


def test_valid_16bit_gray_cmyk_mixed_sizes_are_ingested(tmp_path, capfd):
    """16-bit, grayscale, CMYK and mixed-size photos are valid: converted to 8-bit sRGB RGB, sizes kept."""
    from PIL import Image
    d = _scene(tmp_path, "ok", {"a16.png": (_photo(6).astype(np.uint16) * 257),
                                "b_gray.png": cv2.cvtColor(_photo(7), cv2.COLOR_BGR2GRAY),
                                "d_small.png": _photo(9, 64, 80)})
    Image.fromarray(_photo(8)[..., ::-1]).convert("CMYK").save(d / "images/c_cmyk.jpg", quality=95)
    assert Image.open(d / "images/c_cmyk.jpg").mode == "CMYK"
    capfd.readouterr()
    rc = _main(REPO, tmp_path, "run", "ok", "--until", "ingest")
    err = capfd.readouterr().err
    assert rc == 0, err
    idx = json.loads((tmp_path / "runs/ok/ingest/images/index.json").read_text())
    got = {e["source_file"]: (e["width"], e["height"]) for e in idx["images"]}
    assert got == {"a16.png": (128, 96), "b_gray.png": (128, 96), "c_cmyk.jpg": (128, 96), "d_small.png": (80, 64)}
    assert idx["skipped"] == []
    for e in idx["images"]:
        im = Image.open(tmp_path / "runs/ok/ingest/images" / e["file"])
        assert im.mode == "RGB"
    a16 = cv2.imread(str(tmp_path / "runs/ok/ingest/images/a16.png"))
    assert np.abs(a16.astype(int) - _photo(6)).max() <= 1
    cmyk = cv2.imread(str(tmp_path / "runs/ok/ingest/images/c_cmyk.png"))
    assert np.abs(cmyk.astype(float) - _photo(8)).mean() < 12


# -- real stages: sfm ----------------------------------------------------------------------------
def _sfm_refused(capfd, root: Path, name: str, *needles: str) -> str:
    assert _main(REPO, root, "run", name, "--until", "ingest") == 0
    return _refused(capfd, REPO, root, "run", name, "--until", "sfm", needles=("stage sfm failed",) + needles)


def test_identical_images_sfm(tmp_path, capfd):
    im = _views(11, 1)[0]
    _scene(tmp_path, "same", {f"v{i}.png": im for i in range(4)})
    _sfm_refused(capfd, tmp_path, "same", "sfm: only", "images registered", "no camera movement (identical shots")


def test_two_unrelated_photo_sets_sfm(tmp_path, capfd):
    ims = {f"a{i}.png": im for i, im in enumerate(_views(21, 3))}
    ims.update({f"b{i}.png": im for i, im in enumerate(_views(22, 3))})
    _scene(tmp_path, "two", ims)
    _sfm_refused(capfd, tmp_path, "two", "3 of 6 images registered", "2 models of [3, 3]")


def test_cameras_npz_missing_keys(tmp_path, capfd):
    d = _scene(tmp_path, "npz", {f"v{i}.png": _photo(30 + i) for i in range(3)},
               "poses: import\ncameras: cameras.npz\n")
    np.savez(d / "cameras.npz", something_else=np.eye(4))
    _sfm_refused(capfd, tmp_path, "npz", "cameras.npz")


# -- real stages: camera files (poses: import, gt_cameras) ------------------------------------------
def _transforms(root: Path) -> dict:
    """A valid transforms.json (nerfstudio, OpenGL camera-to-world) for the photos v0..v2 (128x96)."""
    from stages.common.camera_formats import write_transforms_json
    from stages.common.cameras import Camera, look_at
    K = np.array([[150.0, 0, 64], [0, 150.0, 48], [0, 0, 1]])
    cams = [Camera(f"v{i}", 128, 96, K, look_at(np.array([3 * np.sin(i), 0.3, 3 * np.cos(i)]), np.zeros(3),
                                              np.array([0, 1.0, 0]))) for i in range(3)]
    return write_transforms_json(root / "t.json", cams, {c.id: f"images/{c.id}.png" for c in cams})


def _nan(M):
    M[0][3] = float("nan")


def _inf(M):
    M[2][1] = float("inf")


def _scaled(M):
    M[0][0] *= 1.5


def _bottom(M):
    M[3][2] = 1.0


TRANSFORMS_CASES = {  # name: (change to frames[1].transform_matrix, what the one error line must name)
    "nan": (_nan, ("non-finite value(s) (NaN or inf)",)),
    "3x4_matrix": (lambda M: M.pop(), ("must be 4x4, got 3x4",)),
    "infinite_value": (_inf, ("non-finite value(s) (NaN or inf)",)),
    "non_rigid_4x4": (_scaled, ("rotation is not orthonormal",)),
    "bottom_row": (_bottom, ("bottom row must be [0, 0, 0, 1]",)),
}


@pytest.fixture(scope="module")
def imported_base(tmp_path_factory):
    """3 photos with ingest published; scene.yaml imports the poses of transforms.json."""
    root = tmp_path_factory.mktemp("imported_base")
    d = _scene(root, "imp", {f"v{i}.png": _photo(50 + i) for i in range(3)}, "poses: import\ncameras: transforms.json\n")
    (d / "transforms.json").write_text(json.dumps(_transforms(root)))
    assert _main(REPO, root, "run", "imp", "--until", "ingest") == 0
    return root


@pytest.mark.parametrize("case", list(TRANSFORMS_CASES))
def test_transforms_json_refused(imported_base, tmp_path, capfd, case):
    root = _copy(imported_base, tmp_path / "w")
    change, needles = TRANSFORMS_CASES[case]
    data = _transforms(tmp_path)
    change(data["frames"][1]["transform_matrix"])
    (root / "scenes/imp/transforms.json").write_text(json.dumps(data))
    _refused(capfd, REPO, root, "run", "imp", "--only", "sfm",
             needles=("stage sfm failed", "transforms.json: frames[1] (images/v1.png): transform_matrix") + needles)


NPZ_CASES = {  # name: (change to the arrays of a valid cameras.npz, what the one error line must name)
    "nan_in_world_mat": (lambda a: a["world_mat_1"].__setitem__((0, 1), np.nan), ("world_mat_1 has 1 non-finite",)),
    "singular_world_mat": (lambda a: a["world_mat_2"].__setitem__((slice(0, 3), 0), 0.0), ("world_mat_2 is singular",)),
    "scale_mat_bottom_row": (lambda a: a["scale_mat_0"].__setitem__((3, 0), 0.5),
                             ("scale_mat_0 bottom row must be [0, 0, 0, 1]",)),
}


@pytest.mark.parametrize("case", list(NPZ_CASES))
def test_cameras_npz_refused(imported_base, tmp_path, capfd, case):
    from stages.common.camera_formats import read_camera_file, write_cameras_npz
    root = _copy(imported_base, tmp_path / "w")
    cams = read_camera_file(imported_base / "scenes/imp/transforms.json").cameras
    write_cameras_npz(tmp_path / "c.npz", cams, np.diag([2.0, 2.0, 2.0, 1.0]))
    arrays = dict(np.load(tmp_path / "c.npz"))
    change, needles = NPZ_CASES[case]
    change(arrays)
    np.savez(root / "scenes/imp/cameras.npz", **arrays)
    (root / "scenes/imp/scene.yaml").write_text("poses: import\ncameras: cameras.npz\n")
    _refused(capfd, REPO, root, "run", "imp", "--only", "sfm", needles=("stage sfm failed", "cameras.npz: camera") + needles)


def test_gt_cameras_with_nan_refused_by_ingest(tmp_path, capfd):
    data = _transforms(tmp_path)
    _nan(data["frames"][0]["transform_matrix"])
    d = _scene(tmp_path, "ph", {f"v{i}.png": _photo(60 + i) for i in range(3)}, "gt_cameras: gt.json\n")
    (d / "gt.json").write_text(json.dumps(data))
    _refused(capfd, REPO, tmp_path, "run", "ph", "--until", "ingest",
             needles=("stage ingest failed", "gt.json: frames[0] (images/v0.png): transform_matrix", "NaN"))


# -- real stages: depth (onnx) and masks over a stub sfm -----------------------------------------
FAKE_SFM = '''
"""Stub sfm for the bad-input suite: the ingest images, cameras on a circle looking at the origin."""
import json, shutil
import numpy as np
from stages.common.io import write_ply

def run(ctx, params):
    src = ctx.input("images")
    out = ctx.output("images")
    shutil.copytree(src, out, dirs_exist_ok=True)
    idx = json.loads((src / "index.json").read_text())
    cams = []
    for k, e in enumerate(idx["images"]):
        a = 2 * np.pi * k / len(idx["images"])
        c = np.array([3 * np.sin(a), 0.0, -3 * np.cos(a)])
        z = -c / np.linalg.norm(c); x = np.cross([0, 1, 0], z); x /= np.linalg.norm(x); y = np.cross(z, x)
        R = np.stack([x, y, z]); M = np.eye(4); M[:3, :3] = R; M[:3, 3] = -R @ c
        f = 1.2 * e["width"]
        cams.append({"id": e["id"], "width": e["width"], "height": e["height"],
                     "K": [[f, 0, e["width"] / 2], [0, f, e["height"] / 2], [0, 0, 1]], "cam_from_world": M.tolist()})
    (ctx.output("cameras") / "index.json").write_text(json.dumps({"schema": "camera_set", "convention": "opencv",
        "world_from_unit": np.eye(4).tolist(), "cameras": cams}))
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (200, 3))
    write_ply(ctx.output("points") / "points.ply", pts, vertex_attrs={
        "red": np.full(200, 128, np.uint8), "green": np.full(200, 128, np.uint8), "blue": np.full(200, 128, np.uint8),
        "track_length": np.full(200, 3, np.int32)})
    (ctx.output("points") / "index.json").write_text(json.dumps({"schema": "point_cloud", "file": "points.ply",
        "count": 200, "frame": "world"}))
    (ctx.output("figures") / "index.json").write_text(json.dumps({"schema": "figures", "figures": []}))
'''


@pytest.fixture(scope="module")
def posed_base(tmp_path_factory):
    """A 3-photo scene with ingest and a stub sfm published, user masks covering only 2 of 3 views."""
    root = tmp_path_factory.mktemp("posed_base")
    stub = root / "stub" / "fake_sfm.py"
    stub.parent.mkdir()
    stub.write_text(FAKE_SFM)
    d = _scene(root, "posed", {f"v{i}.png": _photo(40 + i) for i in range(3)},
               f"masks: user_masks\nstages:\n  sfm:\n    run: {stub}\n    inputs: {{images: ingest.images}}\n"
               "    outputs: {images: image_set, cameras: camera_set, points: point_cloud, figures: figures}\n")
    (d / "user_masks").mkdir()
    for i in range(2):
        cv2.imwrite(str(d / "user_masks" / f"v{i}.png"), np.full((96, 128), 255, np.uint8))
    assert _main(REPO, root, "run", "posed", "--until", "sfm") == 0
    assert (root / "runs/posed/sfm/_stage.json").is_file()
    return root


@pytest.fixture
def posed(posed_base, tmp_path):
    return _copy(posed_base, tmp_path / "w")


def _onnx_model(path: Path, in_shape, op: str = "Identity", **attrs) -> Path:
    import onnx
    from onnx import TensorProto, helper
    x = helper.make_tensor_value_info("X", TensorProto.FLOAT, list(in_shape))
    g = helper.make_graph([helper.make_node(op, ["X"], ["Y"], **attrs)], "m", [x],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), str(path))
    return path


def _depth_refused(capfd, root: Path, model: Path, *needles: str) -> str:
    y = (root / "scenes/posed/scene.yaml").read_text()
    (root / "scenes/posed/scene.yaml").write_text(y + f"params:\n  depth: {{backend: onnx, model: '{model}'}}\n")
    return _refused(capfd, REPO, root, "run", "posed", "--only", "depth", needles=("stage depth failed",) + needles)


def _junk_model(models: Path) -> Path:
    (models / "junk.onnx").write_bytes(b"definitely not protobuf" * 10)
    return models / "junk.onnx"


ONNX_CASES = {  # name: (model written into <scene root>/models, what the one error line must name)
    "file_that_is_not_onnx": (_junk_model, ("model junk.onnx: not a loadable ONNX model", "export the depth network")),
    "wrong_input_shape": (lambda d: _onnx_model(d / "rank3.onnx", [3, 32, 32]),
                          ("model rank3.onnx: expected one image input [1, 3, H, W]",)),
    "wrong_output_shape": (lambda d: _onnx_model(d / "cls.onnx", [1, 3, 28, 28], "ReduceMean", axes=[2, 3], keepdims=0),
                           ("model cls.onnx: output shape [1, 3] is not a depth map",)),
    "path_that_does_not_exist": (lambda d: d / "missing.onnx", ("depth.model:", "missing.onnx' not found")),
}


@pytest.mark.parametrize("case", list(ONNX_CASES))
def test_onnx_depth_model_refused(posed, capfd, case):
    make, needles = ONNX_CASES[case]
    (posed / "models").mkdir()
    _depth_refused(capfd, posed, make(posed / "models"), *needles)


def test_user_masks_missing_a_view(posed, capfd):
    _refused(capfd, REPO, posed, "run", "posed", "--only", "masks",
             needles=("stage masks failed", "user_masks", "no user mask for 1 view(s) (v2)"))
