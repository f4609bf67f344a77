"""Read and write camera files of other tools, as OpenCV ``Camera`` objects (stages.common.cameras).

Readers (``load_cameras`` / ``read_camera_file`` pick one from the path):
- instant-ngp / nerfstudio ``transforms.json``: camera-to-world ``transform_matrix``, OpenGL camera axes,
  ``fl_x``/``fl_y`` or ``camera_angle_x``, ``cx``/``cy``, OPENCV ``k1 k2 p1 p2 [k3]``, global or per frame.
- COLMAP models (``cameras/images.bin`` or ``.txt``), read with pycolmap.
- IDR/NeuS ``cameras.npz`` / ``cameras_sphere.npz``: ``world_mat_i`` = K [R|t] decomposed by RQ,
  ``scale_mat_i`` (unit sphere -> world) returned as ``world_from_unit``. ``crop`` fixes the
  MonoSDF DTU preprocessing (``monosdf_dtu``: cx -= 200, K[:2] *= 384/1200; ``auto`` applies it when
  the images are 384x384 and the stored principal point lies outside them).
- Strecha ``cameras.json`` (the Strecha fountain dataset's format: P = K [R^T | -R^T C], R camera-to-world, made
  exactly orthonormal by SVD since the files print 6 digits; the centre C is kept exactly).
Writers: ``write_transforms_json`` (nerfstudio), ``write_colmap_text`` (PINHOLE), ``write_cameras_npz``.
Image ids are file stems with characters outside ``[A-Za-z0-9_.-]`` replaced by ``_`` (``id_from_name``).

Every reader validates what it reads: matrices of the right shape with finite values, rigid poses
(orthonormal rotation to 1e-3, as files print ~6 digits; bottom row [0, 0, 0, 1]), positive focal
lengths and image sizes. A file that fails is refused with one ``CameraFileError`` line naming the
file, the frame and the field.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from runner.context import StageInputError

from .cameras import Camera, rigid_problem

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z camera axes (its own inverse)
CROPS = {"monosdf_dtu": (200.0, 0.0, 384.0 / 1200.0)}  # (dx, dy, scale) applied as K[0,2]-=dx ... K[:2]*=s
FILE_TOL = 1e-3  # rotations in camera files are printed with ~6 digits: orthonormal to this, then made exact


class CameraFileError(StageInputError):
    """A camera file that cannot be used: one line naming the file, the frame and the field."""


def read_matrix(value, path: Path, frame: str, field_name: str, shapes: tuple = ((4, 4),)) -> np.ndarray:
    """``value`` as a float64 matrix of one of ``shapes`` with finite values, else CameraFileError."""
    where = f"{path}: {frame}: {field_name}"
    try:
        M = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraFileError(f"{where} is not a numeric matrix; write it as rows of numbers") from None
    if M.shape not in shapes:
        want = " or ".join(f"{a}x{b}" for a, b in shapes)
        raise CameraFileError(f"{where} must be {want}, got {'x'.join(map(str, M.shape)) or 'a scalar'}; "
                              "write the full matrix")
    if not np.all(np.isfinite(M)):
        raise CameraFileError(f"{where} has {int((~np.isfinite(M)).sum())} non-finite value(s) (NaN or inf); "
                              "fix that frame or remove it")
    return M


def check_cameras(cams: Sequence[Camera], path: Path, fmt: str) -> None:
    """Refuse a camera that is not usable: K with finite, positive focal lengths, a positive image size,
    and a rigid cam_from_world (``rigid_problem``)."""
    for c in cams:
        where = f"{path}: camera {c.id} ({fmt})"
        K = np.asarray(c.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraFileError(f"{where}: intrinsics must be finite with positive focal lengths, got "
                                  f"{np.round(K, 3).tolist()}")
        if c.width <= 0 or c.height <= 0:
            raise CameraFileError(f"{where}: image size {c.width}x{c.height} must be positive")
        problem = rigid_problem(c.cam_from_world, FILE_TOL)
        if problem:
            raise CameraFileError(f"{where}: cam_from_world {problem}")


@dataclass(frozen=True)
class CameraFile:
    """What a camera file holds: cameras, OpenCV distortion per id, and an optional unit frame."""
    cameras: list[Camera]
    dist: dict[str, np.ndarray] = field(default_factory=dict)  # id -> [k1, k2, p1, p2, k3]
    world_from_unit: np.ndarray | None = None                  # [4, 4] (cameras.npz scale_mat)
    format: str = ""
    names: dict[str, str] = field(default_factory=dict)        # id -> file name in the source


def id_from_name(name: str) -> str:
    """Stable image id from a file name or path: the stem, odd characters replaced by ``_``."""
    stem = Path(str(name)).name
    stem = stem.rsplit(".", 1)[0] if "." in stem else stem
    return re.sub(r"[^A-Za-z0-9_.-]", "_", stem) or "image"


def detect_format(path: Path) -> str:
    """``transforms`` | ``colmap`` | ``npz`` | ``strecha`` for a camera file or COLMAP model folder."""
    p = Path(path)
    if p.is_dir():
        if _colmap_dir(p) is None:
            raise ValueError(f"{p}: no COLMAP model (images.bin / images.txt) in this folder")
        return "colmap"
    if p.suffix == ".npz":
        return "npz"
    if p.suffix == ".json":
        with open(p) as f:
            d = json.load(f)
        if "frames" in d:
            return "transforms"
        if isinstance(d.get("cameras"), dict) and all("R" in c and "C" in c for c in d["cameras"].values()):
            return "strecha"
    raise ValueError(f"{p}: unknown camera format; use transforms.json, cameras.npz, a COLMAP model folder "
                     "or a Strecha cameras.json")


def load_cameras(path: Path, *, image_ids: Sequence[str] | None = None,
                 image_sizes: Mapping[str, tuple[int, int]] | None = None, crop: str = "auto") -> list[Camera]:
    """Cameras (OpenCV, cam_from_world in the file's world frame) of any supported camera file.

    image_ids: ids in index order for formats without names (cameras.npz camera i -> image_ids[i]).
    image_sizes: id -> (width, height) where the file does not store sizes (cameras.npz, some transforms.json).
    crop: cameras.npz intrinsics fix, ``auto`` | ``none`` | ``monosdf_dtu``.
    """
    return read_camera_file(path, image_ids=image_ids, image_sizes=image_sizes, crop=crop).cameras


def read_camera_file(path: Path, *, image_ids: Sequence[str] | None = None,
                     image_sizes: Mapping[str, tuple[int, int]] | None = None, crop: str = "auto") -> CameraFile:
    """Like ``load_cameras`` but also returns distortion, source names and the npz unit frame."""
    fmt = detect_format(path)
    out = {"npz": lambda: read_cameras_npz(path, image_ids, image_sizes, crop), "colmap": lambda: read_colmap(path),
           "transforms": lambda: read_transforms_json(path, image_sizes), "strecha": lambda: read_strecha_json(path)}[fmt]()
    check_cameras(out.cameras, path, fmt)
    return out


# -- transforms.json ----------------------------------------------------------------------------
def _intrinsics(d: Mapping, base: Mapping, size: tuple[int, int] | None,
                where: str) -> tuple[np.ndarray, int, int, np.ndarray]:
    def g(k: str, default=None):
        v = d.get(k, base.get(k, default))
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v)):
            raise CameraFileError(f"{where}: {k} must be a finite number, got {v!r}")
        return v
    w, h = g("w"), g("h")
    if (w is None or h is None) and size is not None:
        w, h = size
    if w is None or h is None:
        raise CameraFileError(f"{where}: no image size (w, h); add w and h")
    w, h = int(round(float(w))), int(round(float(h)))
    fx = g("fl_x")
    if fx is None:
        if g("camera_angle_x") is None:
            raise CameraFileError(f"{where}: neither fl_x nor camera_angle_x given; add one of them")
        fx = 0.5 * w / np.tan(0.5 * float(g("camera_angle_x")))
    fy = g("fl_y")
    if fy is None:
        fy = 0.5 * h / np.tan(0.5 * float(g("camera_angle_y"))) if g("camera_angle_y") is not None and g("fl_x") is None else fx
    K = np.array([[float(fx), 0.0, float(g("cx", w / 2.0))], [0.0, float(fy), float(g("cy", h / 2.0))], [0, 0, 1.0]])
    model = d.get("camera_model", base.get("camera_model", "OPENCV"))
    if str(model).upper() not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        raise CameraFileError(f"{where}: camera_model {model} not supported; undistort to OPENCV first")
    dist = np.array([float(g(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")])
    return K, w, h, dist


def read_transforms_json(path: Path, image_sizes: Mapping[str, tuple[int, int]] | None = None) -> CameraFile:
    with open(path) as f:
        d = json.load(f)
    if not isinstance(d.get("frames"), list):
        raise CameraFileError(f"{path}: 'frames' must be a list of frames with file_path and transform_matrix")
    cams, dist, names = [], {}, {}
    for i, fr in enumerate(d["frames"]):
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str) or "transform_matrix" not in fr:
            raise CameraFileError(f"{path}: frames[{i}]: needs a file_path and a transform_matrix")
        cid = id_from_name(fr["file_path"])
        frame = f"frames[{i}] ({fr['file_path']})"
        K, w, h, dk = _intrinsics(fr, d, (image_sizes or {}).get(cid), f"{path}: {frame}")
        c2w = read_matrix(fr["transform_matrix"], path, frame, "transform_matrix")
        problem = rigid_problem(c2w, FILE_TOL)
        if problem:
            raise CameraFileError(f"{path}: {frame}: transform_matrix {problem}; give a camera-to-world pose")
        cams.append(Camera(cid, w, h, K, np.linalg.inv(c2w @ GL_FROM_CV)))
        dist[cid], names[cid] = dk, fr["file_path"]
    wfu = read_matrix(d["world_from_unit"], path, "top level", "world_from_unit") if "world_from_unit" in d else None
    return CameraFile(cams, dist, wfu, "transforms", names)


def write_transforms_json(path: Path, cams: Sequence[Camera], files: Mapping[str, str] | None = None,
                          world_from_unit: np.ndarray | None = None) -> dict:
    """nerfstudio-compatible transforms.json of pinhole cameras (per-frame fl_x, fl_y, cx, cy, w, h)."""
    frames = []
    for c in cams:
        c2w = np.linalg.inv(np.asarray(c.cam_from_world, dtype=np.float64)) @ GL_FROM_CV
        K = np.asarray(c.K, dtype=np.float64)
        frames.append({"file_path": (files or {}).get(c.id, c.id), "transform_matrix": c2w.tolist(),
                       "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": int(c.width), "h": int(c.height),
                       "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0})
    d = {"camera_model": "OPENCV", "frames": frames}
    if world_from_unit is not None:
        d["world_from_unit"] = np.asarray(world_from_unit, dtype=np.float64).tolist()
    with open(path, "w") as f:
        json.dump(d, f, indent=1)
    return d


# -- COLMAP -------------------------------------------------------------------------------------
def _colmap_dist(model: str, params: np.ndarray) -> np.ndarray:
    """OpenCV [k1, k2, p1, p2, k3] of a COLMAP camera model's params."""
    z = np.zeros(5)
    if model in ("SIMPLE_RADIAL", "RADIAL"):
        z[:len(params) - 3] = params[3:]
    elif model in ("OPENCV", "FULL_OPENCV"):
        z[:4] = params[4:8]
        z[4] = params[8] if model == "FULL_OPENCV" else 0.0
    elif model not in ("SIMPLE_PINHOLE", "PINHOLE"):
        raise ValueError(f"COLMAP camera model {model} not supported; undistort the model with COLMAP first")
    return z


def _colmap_dir(p: Path) -> Path | None:
    """The folder holding the model: p itself, p/sparse/0, p/sparse or p/0."""
    return next((q for q in (p, p / "sparse" / "0", p / "sparse", p / "0")
                 if (q / "images.bin").exists() or (q / "images.txt").exists()), None)


def read_colmap(path: Path) -> CameraFile:
    import pycolmap
    rec = pycolmap.Reconstruction(str(_colmap_dir(Path(path)) or path))
    cams, dist, names = [], {}, {}
    for img in sorted(rec.images.values(), key=lambda i: i.name):
        if not img.has_pose:
            continue
        cam = img.camera
        cid = id_from_name(img.name)
        M = np.eye(4)
        M[:3] = img.cam_from_world().matrix()
        cams.append(Camera(cid, int(cam.width), int(cam.height), np.asarray(cam.calibration_matrix(), dtype=np.float64), M))
        dist[cid], names[cid] = _colmap_dist(cam.model.name, np.asarray(cam.params)), img.name
    return CameraFile(cams, dist, None, "colmap", names)


def _fl(*v: float) -> str:  # full-precision text (numpy 2 scalars repr as np.float64(...))
    return " ".join(repr(float(x)) for x in v)


def write_colmap_text(folder: Path, cams: Sequence[Camera], files: Mapping[str, str] | None = None,
                      points: np.ndarray | None = None, colors: np.ndarray | None = None) -> None:
    """COLMAP text model (PINHOLE camera per image; points without tracks) in ``folder``."""
    from scipy.spatial.transform import Rotation
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cl = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    il = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME / POINTS2D[] as (X, Y, POINT3D_ID)"]
    for i, c in enumerate(cams, start=1):
        K = np.asarray(c.K, dtype=np.float64)
        cl.append(f"{i} PINHOLE {c.width} {c.height} " + _fl(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        M = np.asarray(c.cam_from_world, dtype=np.float64)
        x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
        il += [f"{i} " + _fl(w, x, y, z, *M[:3, 3]) + f" {i} {(files or {}).get(c.id, c.id)}", ""]
    pl = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    if points is not None:
        col = np.full((len(points), 3), 200, np.uint8) if colors is None else np.asarray(colors, np.uint8)
        pl += [f"{j} " + _fl(*p) + f" {c[0]} {c[1]} {c[2]} 0"
               for j, (p, c) in enumerate(zip(np.asarray(points, np.float64), col), start=1)]
    for name, lines in (("cameras.txt", cl), ("images.txt", il), ("points3D.txt", pl)):
        (folder / name).write_text("\n".join(lines) + "\n")


# -- IDR / NeuS cameras.npz ---------------------------------------------------------------------
def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P [3, 4] = lambda K [R | t] -> (K [3, 3] with K[2, 2] = 1, cam_from_world [4, 4]) by RQ."""
    from scipy.linalg import rq
    P = np.asarray(P, dtype=np.float64)[:3, :4]
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R = rq(P[:, :3])
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    t = np.linalg.solve(K, P[:, 3])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return K / K[2, 2], M


def _crop_k(K: np.ndarray, crop: tuple[float, float, float], inverse: bool = False) -> np.ndarray:
    dx, dy, s = crop
    K = K.copy()
    if inverse:
        K[:2] /= s
        K[:2, 2] += (dx, dy)
    else:
        K[:2, 2] -= (dx, dy)
        K[:2] *= s
    return K


def read_cameras_npz(path: Path, image_ids: Sequence[str] | None = None,
                     image_sizes: Mapping[str, tuple[int, int]] | None = None, crop: str = "auto") -> CameraFile:
    d = np.load(path)
    idx = sorted(int(k[len("world_mat_"):]) for k in d.files if re.fullmatch(r"world_mat_\d+", k))
    if not idx:
        raise ValueError(f"{path}: no world_mat_<i> arrays; is this an IDR/NeuS cameras.npz?")
    if image_ids is not None and len(image_ids) != len(idx):
        raise ValueError(f"{path}: {len(idx)} cameras but {len(image_ids)} images; the counts must match")
    if crop not in ("auto", "none", *CROPS):
        raise ValueError(f"crop: {crop!r} unknown; use auto, none or {', '.join(CROPS)}")
    cams, scales = [], []
    for n, i in enumerate(idx):
        cid = image_ids[n] if image_ids is not None else f"{i:06d}"
        P = read_matrix(d[f"world_mat_{i}"], path, f"camera {i} ({cid})", f"world_mat_{i}", ((4, 4), (3, 4)))
        if abs(np.linalg.det(P[:3, :3])) < 1e-12 * max(1.0, np.abs(P[:3, :3]).max()) ** 3:
            raise CameraFileError(f"{path}: camera {i} ({cid}): world_mat_{i} is singular (K [R | t] needs an "
                                  "invertible left 3x3); fix that camera")
        K, M = decompose_projection(P)
        w, h = (image_sizes or {}).get(cid, (int(round(2 * K[0, 2])), int(round(2 * K[1, 2]))))
        c = crop
        if c == "auto":
            dx, dy, s = CROPS["monosdf_dtu"]
            inside = 0 <= K[0, 2] < w and 0 <= K[1, 2] < h
            fits = 0 <= (K[0, 2] - dx) * s < w and 0 <= (K[1, 2] - dy) * s < h
            c = "monosdf_dtu" if (w, h) == (384, 384) and not inside and fits else "none"
        if c != "none":
            K = _crop_k(K, CROPS[c])
        cams.append(Camera(cid, int(w), int(h), K, M))
        if f"scale_mat_{i}" in d.files:
            S = read_matrix(d[f"scale_mat_{i}"], path, f"camera {i} ({cid})", f"scale_mat_{i}")
            if np.abs(S[3] - [0, 0, 0, 1]).max() > 1e-9:
                raise CameraFileError(f"{path}: camera {i} ({cid}): scale_mat_{i} bottom row must be [0, 0, 0, 1]")
            scales.append(S)
    wfu = scales[0] if scales and all(np.allclose(s, scales[0], rtol=0, atol=1e-12) for s in scales) else None
    return CameraFile(cams, {c.id: np.zeros(5) for c in cams}, wfu, "npz", {c.id: c.id for c in cams})


def compose_world_mat(cam: Camera, crop: str = "none") -> np.ndarray:
    """[4, 4] IDR world_mat = K [R | t] (K un-cropped back to the original images when crop is given)."""
    K = np.asarray(cam.K, dtype=np.float64)
    if crop != "none":
        K = _crop_k(K, CROPS[crop], inverse=True)
    W = np.eye(4)
    W[:3, :4] = K @ np.asarray(cam.cam_from_world, dtype=np.float64)[:3, :4]
    return W


def write_cameras_npz(path: Path, cams: Sequence[Camera], world_from_unit: np.ndarray) -> None:
    """IDR/NeuS cameras_sphere.npz: world_mat_i and scale_mat_i (= world_from_unit) for each camera."""
    arrs = {}
    for i, c in enumerate(cams):
        arrs[f"world_mat_{i}"] = compose_world_mat(c)
        arrs[f"scale_mat_{i}"] = np.asarray(world_from_unit, dtype=np.float64)
    np.savez(path, **arrs)


# -- Strecha cameras.json -----------------------------------------------------------------------
def read_strecha_json(path: Path) -> CameraFile:
    with open(path) as f:
        d = json.load(f)
    cams, dist, names = [], {}, {}
    for name in sorted(d["cameras"]):
        e, frame = d["cameras"][name], f"camera {name}"
        R0 = read_matrix(e["R"], path, frame, "R", ((3, 3),))
        if abs(np.linalg.det(R0) - 1) > 0.01:
            raise CameraFileError(f"{path}: {frame}: R is not a rotation (det {np.linalg.det(R0):.3f}); fix that camera")
        U, _, Vt = np.linalg.svd(R0)
        R = U @ Vt  # camera-to-world rotation, printed with 6 digits: the nearest exact rotation
        C = read_matrix(e["C"], path, frame, "C", ((3,),))
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R.T, -R.T @ C
        cid = id_from_name(name)
        cams.append(Camera(cid, int(e["width"]), int(e["height"]), read_matrix(e["K"], path, frame, "K", ((3, 3),)), M))
        rd = list(e.get("radial_distortion", [0.0, 0.0, 0.0])) + [0.0] * 3
        dist[cid], names[cid] = np.array([rd[0], rd[1], 0.0, 0.0, rd[2]]), name
    return CameraFile(cams, dist, None, "strecha", names)
