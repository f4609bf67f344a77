"""Validate an artifact folder: its index against the JSON Schema, then the payload it lists
(files exist, image sizes match, masks single-channel, EXR float32 without NaN where confident,
camera matrices finite with orthonormal rotations). Errors name the artifact, the file and the field.
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

SCHEMA_DIR = Path(__file__).resolve().parent


class ArtifactError(Exception):
    """One line: artifact, file, field, what is wrong."""


@lru_cache(maxsize=None)
def load_schema(kind: str) -> dict:
    p = SCHEMA_DIR / f"{kind}.schema.json"
    return json.loads(p.read_text())


def index_name(kind: str) -> str:
    return load_schema(kind).get("x-index", "index.json")


def check_artifact(folder: Path, kind: str, label: str, deep: bool = True) -> dict:
    """Raise ArtifactError on the first problem; return the parsed index."""
    import jsonschema
    folder = Path(folder)
    idx_path = folder / index_name(kind)
    if not folder.is_dir():
        raise ArtifactError(f"artifact {label} ({kind}): folder {folder} was not written")
    if not idx_path.is_file():
        raise ArtifactError(f"artifact {label} ({kind}): index file {idx_path} is missing")
    try:
        idx = json.loads(idx_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtifactError(f"artifact {label} ({kind}): {idx_path}: not valid JSON ({e})") from None
    v = jsonschema.Draft202012Validator(load_schema(kind))
    errs = sorted(v.iter_errors(idx), key=lambda e: list(e.absolute_path))
    if errs:
        e = errs[0]
        field = "/".join(str(p) for p in e.absolute_path) or "(root)"
        raise ArtifactError(f"artifact {label} ({kind}): {idx_path.name}: field {field}: {e.message}")
    if deep:
        fn = _CHECKS.get(kind)
        if fn:
            fn(folder, idx, f"artifact {label} ({kind})")
    return idx


def _file(folder: Path, rel: str, where: str, field: str) -> Path:
    p = (folder / rel).resolve()
    if folder.resolve() not in p.parents:
        raise ArtifactError(f"{where}: {field}: {rel!r} points outside the artifact folder")
    if not p.is_file():
        raise ArtifactError(f"{where}: {field}: file {rel} does not exist")
    if p.stat().st_size == 0:
        raise ArtifactError(f"{where}: {field}: file {rel} is empty")
    return p


def _image_size(p: Path) -> tuple[int, int, str]:
    from PIL import Image
    with Image.open(p) as im:
        return im.size[0], im.size[1], im.mode


def _images(folder: Path, idx: dict, where: str, key: str = "images", single: bool = False) -> None:
    for i, e in enumerate(idx.get(key) or []):
        f = f"{key}[{i}].file"
        p = _file(folder, e["file"], where, f)
        try:
            w, h, mode = _image_size(p)
        except Exception as ex:  # noqa: BLE001 - any decoder error is a bad payload
            raise ArtifactError(f"{where}: {f}: {e['file']} is not a readable image ({ex})") from None
        if (w, h) != (e["width"], e["height"]):
            raise ArtifactError(f"{where}: {key}[{i}]: {e['file']} is {w}x{h} but the index says {e['width']}x{e['height']}")
        if single and mode not in ("L", "1", "P"):
            raise ArtifactError(f"{where}: {f}: mask {e['file']} must be single-channel 8-bit (got mode {mode})")
        if not single and mode != "RGB":
            raise ArtifactError(f"{where}: {f}: {e['file']} must be 8-bit RGB (got mode {mode})")
        if "K" in e:
            _matrix(e["K"], (3, 3), where, f"{key}[{i}].K")


def _matrix(m, shape, where: str, field: str) -> np.ndarray:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ArtifactError(f"{where}: {field}: must be a finite {shape[0]}x{shape[1]} matrix")
    return a


def _cameras(folder: Path, idx: dict, where: str) -> None:
    W = _matrix(idx["world_from_unit"], (4, 4), where, "world_from_unit")
    A = W[:3, :3]
    s = np.cbrt(abs(np.linalg.det(A)))
    if s <= 0 or np.abs(A.T @ A / s**2 - np.eye(3)).max() > 1e-5 or np.abs(W[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ArtifactError(f"{where}: world_from_unit must be a similarity (uniform scale, rotation, translation)")
    for i, c in enumerate(idx["cameras"]):
        K = _matrix(c["K"], (3, 3), where, f"cameras[{i}].K")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ArtifactError(f"{where}: cameras[{i}].K: focal lengths must be positive")
        M = _matrix(c["cam_from_world"], (4, 4), where, f"cameras[{i}].cam_from_world")
        R = M[:3, :3]
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise ArtifactError(f"{where}: cameras[{i}] ({c['id']}).cam_from_world: rotation is not orthonormal "
                                f"(max |R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.3f})")
        if np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise ArtifactError(f"{where}: cameras[{i}].cam_from_world: last row must be [0, 0, 0, 1]")


def _read_exr_checked(p: Path, where: str, field: str) -> np.ndarray:
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(p))
    if inp is None:
        raise ArtifactError(f"{where}: {field}: {p.name} is not a readable EXR")
    try:
        spec = inp.spec()
        if spec.format != oiio.FLOAT and str(spec.format) not in ("float",):
            raise ArtifactError(f"{where}: {field}: {p.name} must be float32 (got {spec.format})")
        a = inp.read_image(0, 0, 0, 1, oiio.FLOAT)
    finally:
        inp.close()
    return np.asarray(a, dtype=np.float32).reshape(spec.height, spec.width)


def _depths(folder: Path, idx: dict, where: str) -> None:
    for i, e in enumerate(idx["depths"]):
        d = _read_exr_checked(_file(folder, e["depth"], where, f"depths[{i}].depth"), where, f"depths[{i}].depth")
        c = _read_exr_checked(_file(folder, e["confidence"], where, f"depths[{i}].confidence"), where, f"depths[{i}].confidence")
        if d.shape != (e["height"], e["width"]) or c.shape != d.shape:
            raise ArtifactError(f"{where}: depths[{i}]: depth {d.shape} / confidence {c.shape} do not match the index "
                                f"{e['height']}x{e['width']}")
        if np.isnan(c).any() or c.min() < 0 or c.max() > 1:
            raise ArtifactError(f"{where}: depths[{i}].confidence: {e['confidence']} must lie in [0, 1] without NaN")
        bad = ~np.isfinite(d) & (c > 0)
        if bad.any():
            raise ArtifactError(f"{where}: depths[{i}].depth: {e['depth']} has {int(bad.sum())} NaN/inf pixels where confidence > 0")


def _listed(key: str, field: str = "file"):
    def check(folder: Path, idx: dict, where: str) -> None:
        for i, e in enumerate(idx.get(key) or []):
            _file(folder, e[field], where, f"{key}[{i}].{field}")
    return check


def _single(field: str):
    def check(folder: Path, idx: dict, where: str) -> None:
        if idx.get(field):
            _file(folder, idx[field], where, field)
    return check


def _ply(field: str):
    def check(folder: Path, idx: dict, where: str) -> None:
        p = _file(folder, idx[field], where, field)
        with open(p, "rb") as f:
            if f.read(3) != b"ply":
                raise ArtifactError(f"{where}: {field}: {idx[field]} is not a PLY file")
    return check


def _gt(folder: Path, idx: dict, where: str) -> None:
    for k in ("mesh", "cameras"):
        if idx.get(k):
            _file(folder, idx[k], where, k)
    for k in ("depths", "masks"):
        for i, e in enumerate(idx.get(k) or []):
            _file(folder, e["file"], where, f"{k}[{i}].file")


def _all(*fns):
    def check(folder: Path, idx: dict, where: str) -> None:
        for f in fns:
            f(folder, idx, where)
    return check


_CHECKS = {
    "image_set": lambda f, i, w: _images(f, i, w),
    "mask_set": lambda f, i, w: _images(f, i, w, "masks", single=True),
    "camera_set": _cameras,
    "depth_set": _depths,
    "point_cloud": _ply("file"),
    "mesh": _ply("file"),
    "gt": _gt,
    "wavelet_model": _single("weights"),
    "wavelet_features": _listed("features"),
    "sdf_model": _single("weights"),
    "report": _single("html"),
    "figures": _listed("figures"),
}
