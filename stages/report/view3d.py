"""The interactive 3D view's data as one typed record: the mesh decimated to a face budget with
its per-vertex distance to GT, the GT mesh, the camera frusta (training and held-out views) and
the SfM points, all in one display frame.

Display frame: the GT frame when the evaluator aligned the reconstruction to GT (``gt_from_rec``
in metrics.json, the similarity it measured the metrics with); the mesh, cameras and points are
mapped by it. Without that alignment the view stays in the reconstruction's world frame and leaves
the GT out (the two frames are not known to agree), like the static renders.
``plot3d`` turns the record into the page's plotly figure, which is also what ``compare`` reads back.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from runner.context import StageInputError
from stages.common.cameras import Camera, read_camera_set, similarity_scale
from stages.common.io import read_index, read_ply
from stages.common.render import up_from_cameras

FRUSTUM_DEPTH_REL = 0.2
"""Drawn depth of a camera frustum, in object radii."""
ERROR_CAP_REL = 0.1
"""Distances to GT are searched up to this many GT radii (evaluate's default max_dist_rel); farther
vertices are stored at the cap."""
BOX_MARGIN = 1.05
"""The view box holds the meshes and frusta with this margin; SfM points outside it are dropped."""


@dataclass(frozen=True)
class MeshLayer:
    vertices: np.ndarray   # [V, 3] float32, display frame
    faces: np.ndarray      # [F, 3] int32
    source_faces: int      # faces before decimation


@dataclass(frozen=True)
class Frusta:
    ids: tuple[str, ...]
    apex: np.ndarray       # [N, 3] float32 camera centres, display frame
    corners: np.ndarray    # [N, 4, 3] float32 image corners (top-left, top-right, bottom-right, bottom-left)
    heldout: np.ndarray    # [N] bool: view held out of the SDF fit


@dataclass(frozen=True)
class PointLayer:
    xyz: np.ndarray        # [P, 3] float32, display frame
    rgb: np.ndarray        # [P, 3] uint8
    source_count: int      # points in the point cloud before the subset


@dataclass(frozen=True)
class ViewData:
    frame: Literal["gt", "reconstruction"]
    center: np.ndarray     # [3] float64 object centre
    radius: float          # object radius: the GT radius of the metrics when there is GT
    box: float             # half side of the view cube around ``center``
    up: np.ndarray         # [3] world 'up' in the display frame
    mesh: MeshLayer | None
    error_rel: np.ndarray | None   # [V] float32 distance of the shown mesh's vertices to GT / radius
    gt: MeshLayer | None
    cameras: Frusta | None
    points: PointLayer | None
    error_scale_rel: float         # top of the colour scale the report used, GT radii


@dataclass(frozen=True)
class ViewInputs:
    """Artifact folders the view reads (each optional) and the checked alignment."""
    mesh: Path | None = None
    gt: Path | None = None
    cameras: Path | None = None
    points: Path | None = None
    sdf: Path | None = None
    gt_from_rec: np.ndarray | None = None   # [4, 4] from metrics.json, see ``alignment``
    gt_radius: float | None = None          # metrics.json radius


def alignment(metrics: dict | None, where: str) -> np.ndarray | None:
    """The evaluator's ``gt_from_rec`` [4, 4] similarity, checked, or None when it wrote none."""
    raw = (metrics or {}).get("gt_from_rec")
    if raw is None:
        return None
    M = np.asarray(raw, dtype=np.float64) if isinstance(raw, list) else np.zeros(0)
    ok = M.shape == (4, 4) and np.isfinite(M).all() and np.allclose(M[3], [0, 0, 0, 1])
    s = similarity_scale(M) if ok else 0.0
    if not ok or s <= 0 or not np.allclose(M[:3, :3] @ M[:3, :3].T / s ** 2, np.eye(3), atol=1e-6):
        raise StageInputError(f"{where}: gt_from_rec must be a finite 4x4 similarity with bottom row "
                              "[0, 0, 0, 1]; rerun evaluate")
    return M


def read_mesh(folder: Path, name: str | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices, faces) of a mesh artifact (or of file ``name`` in ``folder``); None when the file is
    missing or has no triangles."""
    p = Path(folder) / (name or read_index(folder).get("file", "mesh.ply"))
    if not p.is_file():
        return None
    v, f, _ = read_ply(p)
    return (v, f) if f is not None and len(f) else None


def _transform(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    return points @ M[:3, :3].T + M[:3, 3]


def _meshset(*meshes: tuple[np.ndarray, np.ndarray | None]):
    import pymeshlab
    ms = pymeshlab.MeshSet()
    for v, f in meshes:
        kw = {} if f is None else {"face_matrix": np.asarray(f, dtype=np.int32)}
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(v, dtype=np.float64), **kw))
    return ms, pymeshlab


def decimate(v: np.ndarray, f: np.ndarray, max_faces: int) -> MeshLayer:
    """Quadric edge-collapse decimation (fast-simplification) to at most ``max_faces`` faces.
    Aggressiveness 3 (of 0-10): on a 630k-face bumpy sphere -> 100k it kept the mean vertex
    error of pymeshlab's quadric collapse (0.0039 % vs 0.0041 % of the diagonal) in 1.3 s
    instead of 21 s, where the library's default 7 doubled it. Where 3 stops short of the budget (a
    small mesh: 1,520 -> 580 of 400 faces) the result is collapsed again, more aggressively."""
    import fast_simplification
    v = np.asarray(v, dtype=np.float32)
    f = np.asarray(f, dtype=np.int32)
    n_source = len(f)
    for agg in (3, 5, 7, 10):
        if len(f) <= max_faces:
            break
        v, f = fast_simplification.simplify(v, f, target_count=int(max_faces), agg=agg)
    return MeshLayer(np.asarray(v, dtype=np.float32), np.asarray(f, dtype=np.int32), n_source)


def distance_to_mesh(points: np.ndarray, v: np.ndarray, f: np.ndarray, cap: float) -> np.ndarray:
    """Unsigned distance [N] of points to the triangles (v, f), vcglib's grid search through
    pymeshlab; capped at ``cap`` (also its search radius)."""
    ms, pml = _meshset((v, f), (points, None))
    ms.apply_filter("compute_scalar_by_distance_from_another_mesh_per_vertex", measuremesh=1, refmesh=0,
                    signeddist=False, maxdist=pml.PureValue(float(cap)))
    return np.minimum(ms.mesh(1).vertex_scalar_array(), cap).astype(np.float32)


def frusta(cams: list[Camera], M: np.ndarray, heldout: set[str], depth: float) -> Frusta:
    """Camera pyramids in the display frame (``M`` maps the cameras' world into it), ``depth`` deep."""
    s = similarity_scale(M)
    apex, corners = [], []
    for c in cams:
        world_from_cam = np.linalg.inv(c.cam_from_world)
        px = np.array([[0, 0, 1], [c.width, 0, 1], [c.width, c.height, 1], [0, c.height, 1]], dtype=np.float64)
        rays = px @ np.linalg.inv(c.K).T * (depth / s)          # camera frame, z = depth / s
        apex.append(_transform(world_from_cam[:3, 3][None], M)[0])
        corners.append(_transform(_transform(rays, world_from_cam), M))
    return Frusta(tuple(c.id for c in cams), np.array(apex, np.float32).reshape(-1, 3),
                  np.array(corners, np.float32).reshape(-1, 4, 3), np.array([c.id in heldout for c in cams]))


def sparse_points(folder: Path, M: np.ndarray, center: np.ndarray, box: float, max_points: int,
                  seed: int = 0) -> PointLayer | None:
    """The point cloud's points inside the view cube, at most ``max_points`` (an even random subset)."""
    idx = read_index(folder)
    p = Path(folder) / idx.get("file", "points.ply")
    if not p.is_file():
        raise StageInputError(f"{p}: point cloud file listed in index.json is missing; rerun sfm")
    v, _, attrs = read_ply(p)
    xyz = _transform(v, M)
    rgb = np.stack([attrs.get(k, np.full(len(v), 128)) for k in ("red", "green", "blue")], 1).astype(np.uint8)
    keep = np.nonzero((np.abs(xyz - center) <= box).all(1))[0]
    if len(keep) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(keep, max_points, replace=False))
    return PointLayer(xyz[keep].astype(np.float32), rgb[keep], len(v)) if len(keep) else None


def _gt_layer(gt_dir: Path | None) -> tuple[tuple[np.ndarray, np.ndarray] | None, list[Camera], dict]:
    """(GT mesh or None, GT cameras, gt index) of a gt artifact."""
    if gt_dir is None:
        return None, [], {}
    gi = read_index(gt_dir)
    if not gi.get("available"):
        return None, [], gi
    mesh = None
    if gi.get("mesh"):
        mesh = read_mesh(gt_dir, gi["mesh"])
        if mesh is None:
            raise StageInputError(f"{Path(gt_dir) / gi['mesh']}: GT mesh listed in the gt index is missing or "
                                  "has no triangles; rerun ingest")
    cams = read_camera_set(gt_dir, gi["cameras"])[0] if gi.get("cameras") else []
    return mesh, cams, gi


def build_view(inp: ViewInputs, face_budget: int, max_points: int, error_scale_rel: float) -> ViewData | None:
    """The 3D view's record, or None when there is neither a mesh nor a GT mesh to show."""
    rec = read_mesh(inp.mesh) if inp.mesh is not None else None
    gt, gt_cams, gi = _gt_layer(inp.gt)
    if rec is None and gt is None:
        return None
    in_gt = gt is not None and (inp.gt_from_rec is not None or rec is None)
    M = inp.gt_from_rec if in_gt and inp.gt_from_rec is not None else np.eye(4)
    placed = not in_gt or inp.gt_from_rec is not None       # SfM cameras / points have a known place
    gt = gt if in_gt else None
    cams = read_camera_set(inp.cameras)[0] if inp.cameras is not None and placed else []
    ref = gt[0] if gt is not None else _transform(rec[0], M)
    lo, hi = ref.min(0), ref.max(0)
    center = np.array(gi["center"], float) if in_gt and gi.get("center") is not None else (lo + hi) / 2
    radius = float(inp.gt_radius or gi.get("radius") or np.linalg.norm(hi - lo) / 2) if in_gt else \
        float(np.linalg.norm(ref - center, axis=1).max())
    if in_gt and gt_cams:
        up = up_from_cameras([c.cam_from_world for c in gt_cams])
    elif cams:
        up = M[:3, :3] @ up_from_cameras([c.cam_from_world for c in cams])
    else:
        up = np.array([0.0, 0.0, 1.0])
    up = up / np.linalg.norm(up)
    heldout = set(((read_index(inp.sdf).get("heldout") or {}).get("ids") or [])) if inp.sdf is not None else set()
    fr = frusta(cams, M, heldout, FRUSTUM_DEPTH_REL * radius) if cams else None
    mesh = decimate(_transform(rec[0], M), rec[1], face_budget) if rec is not None else None
    err = None
    if mesh is not None and gt is not None:
        err = distance_to_mesh(mesh.vertices, *gt, ERROR_CAP_REL * radius) / np.float32(radius)
    extent = [np.abs(ref - center).max()]
    if fr is not None:
        extent += [np.abs(fr.apex - center).max(), np.abs(fr.corners - center).max()]
    box = BOX_MARGIN * float(max(extent))
    pts = sparse_points(inp.points, M, center, box, max_points) if inp.points is not None and placed else None
    return ViewData("gt" if in_gt else "reconstruction", center, radius, box, up, mesh, err,
                    decimate(*gt, face_budget) if gt is not None else None, fr, pts, error_scale_rel)
