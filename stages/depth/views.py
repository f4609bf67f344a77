"""Input loading and checks for the depth stage, visible sparse points per view, depth_set writing.

Everything is moved into the normalised unit frame of the camera_set on the way in: poses by
``cam_from_unit``, points by the inverse of ``world_from_unit``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runner.context import StageInputError
from stages.common.cameras import cam_from_unit, project, read_camera_set
from stages.common.io import FileIndex, ImageSet, MaskSet, read_mask, read_ply, read_rgb, write_exr, write_json


@dataclass(frozen=True)
class View:
    id: str
    image: np.ndarray        # [H, W, 3] uint8 RGB
    K: np.ndarray            # [3, 3] pixels
    pose: np.ndarray         # [4, 4] cam_from_unit, rigid
    mask: np.ndarray | None  # [H, W] bool foreground, None when no mask_set

    @property
    def hw(self) -> tuple[int, int]:
        return self.image.shape[0], self.image.shape[1]

    @property
    def center(self) -> np.ndarray:  # [3] unit frame
        return -self.pose[:3, :3].T @ self.pose[:3, 3]


def load_views(images: Path, cameras: Path, masks: Path | None) -> tuple[list[View], np.ndarray]:
    """Views (posed, unit frame) for the images that have a camera, and world_from_unit [4, 4]. A view's
    mask is the object's where the masks outline it, else every pixel but the distractors."""
    try:
        cams, world_from_unit, _ = read_camera_set(cameras)
    except (OSError, KeyError, ValueError) as e:
        raise StageInputError(f"{cameras}/index.json: not a readable camera_set ({e}); rerun sfm") from e
    image_set = ImageSet.read(images)
    entries = image_set.by_id()
    mset = MaskSet.read(masks) if masks is not None else None
    mask_files = mset.files() if mset is not None else {}
    # masks that do not outline the object (sky, a backdrop): depth everywhere but on the distractors
    avoid = mset.files(distractors=True) if mset is not None and not mset.outlines_object else None
    views = []
    for c in cams:
        if c.id not in entries:
            continue
        path = image_set.path(entries[c.id])
        im = read_rgb(path)
        if im.shape[:2] != (c.height, c.width):
            raise StageInputError(f"{path}: image is {im.shape[1]}x{im.shape[0]} but camera "
                                  f"{c.id} is {c.width}x{c.height}; use the undistorted images of the same sfm run")
        m = None
        if masks is not None:
            if c.id not in mask_files:
                raise StageInputError(f"{masks}/index.json: no mask for view {c.id}; the mask_set must cover every image")
            m = read_mask(mask_files[c.id])
            if m.shape != im.shape[:2]:
                raise StageInputError(f"{mask_files[c.id]}: mask is {m.shape[1]}x{m.shape[0]}, image "
                                      f"{c.id} is {im.shape[1]}x{im.shape[0]}; masks must match the sfm images")
            m = m > 127
            if avoid is not None:
                m = ~(read_mask(avoid[c.id]) > 127) if c.id in avoid else np.ones_like(m)
        views.append(View(c.id, im, c.K, cam_from_unit(c.cam_from_world, world_from_unit), m))
    if not views:
        raise StageInputError(f"{cameras}/index.json: no camera id matches an image id in {images}/index.json; "
                              "wire depth to the images and cameras of the same sfm run")
    return views, world_from_unit


def load_points(points: Path, world_from_unit: np.ndarray, min_track: int) -> np.ndarray:
    """Sparse points [N, 3] in the unit frame with track_length >= min_track (all when no track)."""
    cloud = FileIndex.read(points, "point_cloud")
    try:
        xyz, _, attrs = read_ply(cloud.path)
    except (OSError, ValueError, KeyError) as e:
        raise StageInputError(f"{points}/index.json: point cloud unreadable ({e}); rerun sfm") from e
    if "track_length" in attrs:
        xyz = xyz[np.asarray(attrs["track_length"]) >= min_track]
    if cloud.frame == "unit":
        return xyz
    inv = np.linalg.inv(world_from_unit)
    return xyz @ inv[:3, :3].T + inv[:3, 3]


def visible_points(view: View, pts: np.ndarray, cell: int = 8, tol: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Points seen by the view: in front, inside the image (and mask), and within ``tol`` (relative) of the
    nearest point in their ``cell``-pixel z-buffer cell (drops the far side of the object).
    Returns (pixel coordinates [M, 2], z-depth [M])."""
    h, w = view.hw
    if len(pts) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    uv, z = project(pts, view.K, view.pose)
    ok = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    uv, z = uv[ok], z[ok]
    if view.mask is not None and len(z):
        keep = view.mask[uv[:, 1].astype(int), uv[:, 0].astype(int)]
        uv, z = uv[keep], z[keep]
    if len(z) == 0:
        return uv, z
    cid = (uv[:, 1] // cell).astype(np.int64) * (w // cell + 1) + (uv[:, 0] // cell).astype(np.int64)
    zmin = np.full(cid.max() + 1, np.inf)
    np.minimum.at(zmin, cid, z)
    keep = z <= zmin[cid] * (1 + tol)
    return uv[keep], z[keep]


def write_depth_set(folder: Path, views: list[View], depths: list[np.ndarray], confs: list[np.ndarray],
                    stats: list[dict], extra: dict) -> dict:
    """Write ``<id>.depth.exr`` / ``<id>.conf.exr`` (float32, [H, W]) and the depth_set index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for v, d, c, st in zip(views, depths, confs, stats):
        d = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
        c = np.clip(np.where(d > 0, c, 0), 0, 1).astype(np.float32)
        write_exr(folder / f"{v.id}.depth.exr", d)
        write_exr(folder / f"{v.id}.conf.exr", c)
        entries.append({"id": v.id, "depth": f"{v.id}.depth.exr", "confidence": f"{v.id}.conf.exr",
                        "width": int(d.shape[1]), "height": int(d.shape[0]), **st})
    idx = {"schema": "depth_set", "frame": "unit", "units": "unit sphere",
           "depth_kind": "z-depth along the camera axis, 0 where unknown", "depths": entries, **extra}
    write_json(folder / "index.json", idx)
    return idx
