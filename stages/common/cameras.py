"""Camera maths shared by stages. OpenCV axes (x right, y down, z forward), pixel centres at +0.5.

A camera_set stores rigid ``cam_from_world`` in the input's world frame and one similarity
``world_from_unit`` (x_world = s * x_unit + c). Stages that work in the normalised unit sphere use
``cam_from_unit``, which is rigid again: depth in the unit frame = depth in the world / s.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import read_index, write_json


@dataclass(frozen=True)
class Camera:
    id: str
    width: int
    height: int
    K: np.ndarray               # [3, 3] pixels
    cam_from_world: np.ndarray  # [4, 4] rigid, world units

    @property
    def center(self) -> np.ndarray:  # [3] world units
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t


def rigid_problem(M: np.ndarray, tol: float = 1e-6) -> str | None:
    """What keeps ``M`` from being a rigid cam_from_world [4, 4] (finite, rotation orthonormal with
    det +1, bottom row [0, 0, 0, 1]), or None when it is one."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (4, 4):
        return f"must be a 4x4 matrix, got shape {'x'.join(map(str, M.shape)) or 'scalar'}"
    if not np.all(np.isfinite(M)):
        return f"has {int((~np.isfinite(M)).sum())} non-finite value(s) (NaN or inf)"
    if np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
        return f"bottom row must be [0, 0, 0, 1], got {np.round(M[3], 6).tolist()}"
    R = M[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or np.linalg.det(R) < 0:
        return f"rotation is not orthonormal (max |R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.3f})"
    return None


def similarity_scale(world_from_unit: np.ndarray) -> float:
    """The uniform scale s of a similarity [4, 4]."""
    return float(np.cbrt(abs(np.linalg.det(world_from_unit[:3, :3]))))


def cam_from_unit(cam_from_world: np.ndarray, world_from_unit: np.ndarray) -> np.ndarray:
    """Rigid [4, 4] camera pose in the unit frame (translation divided by the scale)."""
    s = similarity_scale(world_from_unit)
    M = cam_from_world @ world_from_unit  # [sR, R c + t]
    out = np.eye(4)
    out[:3, :3] = M[:3, :3] / s
    out[:3, 3] = M[:3, 3] / s
    return out


def read_camera_set(folder: Path, name: str = "index.json") -> tuple[list[Camera], np.ndarray, dict]:
    """(cameras, world_from_unit [4, 4], raw index) of a camera_set artifact, or of a file ``name`` in
    camera_set layout inside ``folder`` (the gt artifact's cameras.json)."""
    idx = read_index(folder, name)
    cams = [Camera(c["id"], int(c["width"]), int(c["height"]), np.array(c["K"], dtype=np.float64),
                   np.array(c["cam_from_world"], dtype=np.float64)) for c in idx["cameras"]]
    return cams, np.array(idx["world_from_unit"], dtype=np.float64), idx


def write_camera_set(folder: Path, cams: list[Camera], world_from_unit: np.ndarray, extra: dict | None = None) -> dict:
    """Write a camera_set index; returns it."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    idx = {"schema": "camera_set", "convention": "opencv",
           "world_from_unit": np.asarray(world_from_unit, dtype=float).tolist(),
           "cameras": [{"id": c.id, "width": int(c.width), "height": int(c.height),
                        "K": np.asarray(c.K, dtype=float).tolist(),
                        "cam_from_world": np.asarray(c.cam_from_world, dtype=float).tolist()} for c in cams],
           **(extra or {})}
    write_json(Path(folder) / "index.json", idx)
    return idx


def pixel_centers(width: int, height: int) -> np.ndarray:
    """(u, v) of every pixel centre [H*W, 2], row by row: pixel (x, y) has its centre at (x + .5, y + .5)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([u.ravel(), v.ravel()], 1)


def camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame rays [H*W, 3] through every pixel centre, scaled to z = 1 (z-depth d gives d * ray)."""
    uv = pixel_centers(width, height)
    return np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T


def pixel_rays(K: np.ndarray, cam_from_x: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins [H*W, 3] and unit directions [H*W, 3] in frame x through every pixel centre."""
    R, t = cam_from_x[:3, :3], cam_from_x[:3, 3]
    d = camera_rays(K, width, height) @ R  # R^T d_cam per row
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(-R.T @ t, d.shape).copy()
    return o, d


def backproject(depth: np.ndarray, K: np.ndarray, cam_from_x: np.ndarray) -> np.ndarray:
    """World (frame x) points [H, W, 3] from z-depth [H, W] (camera z axis)."""
    h, w = depth.shape
    p_cam = camera_rays(K, w, h).reshape(h, w, 3) * depth[..., None]
    R, t = cam_from_x[:3, :3], cam_from_x[:3, 3]
    return (p_cam - t) @ R


def project(points: np.ndarray, K: np.ndarray, cam_from_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] and z-depth [N] of points [N, 3] in frame x."""
    pc = points @ cam_from_x[:3, :3].T + cam_from_x[:3, 3]
    z = pc[:, 2]
    uv = (pc @ K.T)[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
    return uv, z


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """OpenCV cam_from_world [4, 4] for a camera at ``center`` looking at ``target``."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 0)
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = -R @ center
    return M
