"""The ``gt`` artifact (synthetic GT or a photo scene's GT mesh/cameras) and the ``figures`` artifact.

Layout (schema ``gt``): ``index.json`` + ``mesh.ply`` + ``cameras.json`` (camera_set layout,
world_from_unit = identity) + ``depth/<id>.exr`` (z-depth, world units, 0 = background) +
``masks/<id>.png`` (object foreground 255) + ``distractor_masks/<id>.png`` (synthetic clutter, 255).
Everything lives in the GT world frame; ``radius``/``center`` are the GT object's bounding sphere
about its bounding-box centre. ``eval_sphere`` ({center, radius} or null): when the GT mesh holds more
than the object (a synthetic ``room`` scene: the object plus the table top it stands on), the sphere
the evaluator crops both meshes to before scoring (the object's sphere). Figures: ``contact_sheet.png`` (inputs) and, for synthetic scenes,
``gt_sheet.png`` (image | GT depth | object mask | distractor mask for a few views).
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from stages.common.cameras import Camera
from stages.common.io import write_exr, write_json, write_mask, write_ply, write_rgb

from .meshfile import load_mesh


def _cameras_json(path: Path, cams: list[Camera]) -> None:
    write_json(path, {"schema": "camera_set", "convention": "opencv", "world_from_unit": np.eye(4).tolist(),
                      "cameras": [{"id": c.id, "width": int(c.width), "height": int(c.height),
                                   "K": np.asarray(c.K, float).tolist(),
                                   "cam_from_world": np.asarray(c.cam_from_world, float).tolist()} for c in cams]})


def bounding(vertices: np.ndarray) -> tuple[list, float]:
    c = (vertices.min(0) + vertices.max(0)) / 2
    return c.tolist(), float(np.linalg.norm(vertices - c, axis=1).max())


def write_no_gt(out: Path) -> dict:
    idx = {"schema": "gt", "available": False, "mesh": None, "cameras": None, "depths": None,
           "masks": None, "radius": None, "center": None, "eval_sphere": None}
    Path(out).mkdir(parents=True, exist_ok=True)
    write_json(Path(out) / "index.json", idx)
    return idx


def _sphere(s) -> dict | None:
    return None if s is None else {"center": np.asarray(s[0], float).tolist(), "radius": float(s[1])}


def write_synthetic_gt(out: Path, sc) -> dict:
    """GT of a rendered ``SyntheticScene`` (see synthetic.py)."""
    out = Path(out)
    for sub in ("depth", "masks", "distractor_masks"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    V, F = sc.gt_mesh()
    write_ply(out / "mesh.ply", V, F)
    h, w = sc.depth.shape[1:]
    _cameras_json(out / "cameras.json", [Camera(i, w, h, sc.K, M) for i, M in zip(sc.ids, sc.cam_from_world)])
    depths, masks, dmasks = [], [], []
    for k, i in enumerate(sc.ids):
        write_exr(out / "depth" / f"{i}.exr", sc.depth[k])
        write_mask(out / "masks" / f"{i}.png", sc.masks[k])
        write_mask(out / "distractor_masks" / f"{i}.png", sc.distractor_masks[k])
        depths.append({"id": i, "file": f"depth/{i}.exr"})
        masks.append({"id": i, "file": f"masks/{i}.png"})
        dmasks.append({"id": i, "file": f"distractor_masks/{i}.png"})
    idx = {"schema": "gt", "available": True, "source": "synthetic", "object": sc.object, "units": "world",
           "mesh": "mesh.ply", "cameras": "cameras.json", "depths": depths, "masks": masks,
           "distractor_masks": dmasks, "background": sc.background,
           "radius": float(sc.radius), "center": np.asarray(sc.center, float).tolist(),
           "eval_sphere": _sphere(sc.eval_sphere)}
    write_json(out / "index.json", idx)
    return idx


def write_photo_gt(out: Path, mesh: Path | None, cameras: list[Camera] | None, log: logging.Logger) -> dict:
    """GT from scene.yaml ``gt_mesh`` / ``gt_cameras`` (already resolved and loaded by the caller)."""
    if mesh is None and not cameras:
        return write_no_gt(out)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    idx = {"schema": "gt", "available": True, "source": "scene.yaml", "mesh": None, "cameras": None,
           "depths": None, "masks": None, "radius": None, "center": None}
    if mesh is not None:
        m = load_mesh(mesh, "gt_mesh")
        V, F = m.vertices, m.faces
        write_ply(out / "mesh.ply", V, F)
        idx.update(mesh="mesh.ply", mesh_faces=int(0 if F is None else len(F)), mesh_vertices=len(V))
        idx["center"], idx["radius"] = bounding(V)
        log.info("GT mesh %s: %d vertices, %d faces", mesh.name, len(V), idx["mesh_faces"])
    if cameras:
        _cameras_json(out / "cameras.json", cameras)
        idx["cameras"] = "cameras.json"
        # the camera centres' spread (not the object's radius, which needs a mesh)
        idx["cameras_center"], idx["cameras_radius"] = bounding(np.array([c.center for c in cameras]))
        log.info("GT cameras: %d", len(cameras))
    write_json(out / "index.json", idx)
    return idx


# -- figures ------------------------------------------------------------------------------------
CELL = 128  # thumbnail cell, pixels


def thumbnail(rgb: np.ndarray, cell: int = CELL) -> np.ndarray:
    """[h, w, 3] uint8 fitting a cell x cell box (aspect kept)."""
    h, w = rgb.shape[:2]
    s = cell / max(h, w)
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _grid(tiles: list[np.ndarray], labels: list[str], cols: int, cell: int = CELL) -> np.ndarray:
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * (cell + 14), cols * cell, 3), 32, np.uint8)
    for k, (t, lab) in enumerate(zip(tiles, labels)):
        r, c = divmod(k, cols)
        y, x = r * (cell + 14), c * cell
        t = thumbnail(t, cell) if max(t.shape[:2]) != cell else t
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
        cv2.putText(sheet, lab[:18], (x + 2, y + cell + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1,
                    cv2.LINE_AA)
    return sheet


def contact_sheet(out: Path, ids: list[str], images: list[np.ndarray], most: int) -> dict:
    """Write ``contact_sheet.png`` with up to ``most`` evenly picked inputs; returns its figure entry."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pick = np.unique(np.linspace(0, len(ids) - 1, min(most, len(ids))).round().astype(int)) if ids else []
    sheet = _grid([images[k] for k in pick], [ids[k] for k in pick], cols=min(8, max(1, len(pick))))
    write_rgb(out / "contact_sheet.png", sheet)
    return {"file": "contact_sheet.png", "title": "Input images",
            "caption": f"{len(pick)} of {len(ids)} images after orientation, colour conversion and downscaling"}


def gt_sheet(out: Path, ids: list[str], images: np.ndarray, depth: np.ndarray, masks: np.ndarray,
             distractors: np.ndarray, views: int = 4) -> dict:
    """Write ``gt_sheet.png``: per view image | GT depth (turbo) | object mask | distractor mask."""
    pick = np.unique(np.linspace(0, len(ids) - 1, min(views, len(ids))).round().astype(int))
    tiles, labels = [], []
    for k in pick:
        d = depth[k]
        lo, hi = (d[d > 0].min(), d[d > 0].max()) if (d > 0).any() else (0.0, 1.0)
        dn = np.where(d > 0, 255 * (1 - (d - lo) / max(hi - lo, 1e-9)), 0).astype(np.uint8)
        dc = cv2.cvtColor(cv2.applyColorMap(dn, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB) * (d > 0)[..., None]
        tiles += [images[k], dc.astype(np.uint8), np.repeat(masks[k][..., None] * 255, 3, -1).astype(np.uint8),
                  np.repeat(distractors[k][..., None] * 255, 3, -1).astype(np.uint8)]
        labels += [ids[k], "GT depth", "object mask", "distractors"]
    write_rgb(Path(out) / "gt_sheet.png", _grid(tiles, labels, cols=4))
    return {"file": "gt_sheet.png", "title": "Synthetic ground truth",
            "caption": "image, z-depth (near = red), object mask and distractor mask for a few views"}
