"""Classical peer: TSDF fusion (Open3D ScalableTSDFVolume) of a depth_set, meshed by marching cubes,
cleaned with the mesh stage's cleanup, moved to the world frame and scored by our evaluator.

Depth maps are z-depth in the unit frame (depth_set ``frame: unit``); cameras are the sfm camera_set
(cam_from_unit). Our K has pixel centres at +0.5, Open3D's at integers, so cx, cy shift by -0.5.
Pixels with confidence below ``conf_min`` or outside the foreground mask are not fused.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from stages.common.cameras import cam_from_unit, read_camera_set
from stages.common.io import DepthSet, GtIndex, ImageSet, read_exr, read_mask_set, read_rgb, write_json, write_ply


def _depth_maps(depth_dir: Path, gt_depth: bool = False) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], str]:
    """id -> depth [H, W] and id -> confidence, and the depth's frame; gt_depth reads ingest's GT depth
    (GT world frame) through the gt index, else a depth_set (unit frame)."""
    if gt_depth:
        gt = GtIndex.read(depth_dir)
        return {i: np.asarray(read_exr(gt.path(f)), np.float32).squeeze() for i, f in gt.depths.items()}, {}, "world"
    ds = DepthSet.read(depth_dir)
    d, c = {}, {}
    for e in ds.depths:
        d[e.id] = np.asarray(read_exr(ds.depth_path(e)), np.float32).squeeze()
        conf = ds.confidence_path(e)
        if conf is not None:
            c[e.id] = np.asarray(read_exr(conf), np.float32).squeeze()
    return d, c, ds.frame


def fuse(images: Path, cameras: Path, depth: Path, masks: Path | None, out_mesh: Path, voxel: float = 2.0 / 256,
         trunc_voxels: float = 4.0, conf_min: float = 0.5, gt_depth: bool = False,
         min_component_diameter: float = 0.05) -> dict:
    """Fuse, mesh and write ``out_mesh/mesh.ply`` + index.json (world frame). Returns stats."""
    import open3d as o3d
    t0 = time.perf_counter()
    cams, wfu, _ = read_camera_set(cameras)
    if gt_depth:   # GT depth is in the GT world frame: fuse with the GT cameras in that frame
        gt = GtIndex.read(depth)
        cams = read_camera_set(depth, gt.cameras)[0]
        r = gt.radius or 1.0
        wfu = np.diag([r, r, r, 1.0])
        if gt.center is not None:
            wfu[:3, 3] = gt.center
    s = float(np.cbrt(abs(np.linalg.det(wfu[:3, :3]))))
    iset = ImageSet.read(images)
    rgb = {e.id: read_rgb(iset.path(e)) for e in iset.images}
    dmaps, confs, frame = _depth_maps(depth, gt_depth)
    mk = read_mask_set(masks)[1] if masks is not None else {}
    if gt_depth:
        mk = {}                    # GT depth is 0 on the background already
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=trunc_voxels * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    used = 0
    for c in cams:
        if c.id not in dmaps or c.id not in rgb:
            continue
        dm = dmaps[c.id].copy()
        if frame == "world":
            dm = dm / s            # z-depth in the unit frame
        dm[~np.isfinite(dm)] = 0
        if c.id in confs and confs[c.id].shape == dm.shape:
            dm[confs[c.id] < conf_min] = 0
        if c.id in mk and mk[c.id].shape == dm.shape:
            dm[np.asarray(mk[c.id]) <= 127] = 0
        col = np.ascontiguousarray(rgb[c.id][..., :3], dtype=np.uint8)
        if col.shape[:2] != dm.shape:
            continue
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(col), o3d.geometry.Image(np.ascontiguousarray(dm, np.float32)),
            depth_scale=1.0, depth_trunc=1e6, convert_rgb_to_intensity=False)
        K = c.K
        intr = o3d.camera.PinholeCameraIntrinsic(int(c.width), int(c.height), float(K[0, 0]), float(K[1, 1]),
                                                 float(K[0, 2] - 0.5), float(K[1, 2] - 0.5))
        vol.integrate(rgbd, intr, cam_from_unit(c.cam_from_world, wfu))
        used += 1
    t_fuse = time.perf_counter() - t0
    m = vol.extract_triangle_mesh()
    v = np.asarray(m.vertices, np.float64)
    f = np.asarray(m.triangles, np.int64)
    raw = {"vertices": int(len(v)), "faces": int(len(f))}
    n_v, n_f = write_unit_mesh(v, f, wfu, Path(out_mesh), min_component_diameter)
    stats = {"views_fused": used, "voxel_unit": voxel, "trunc_unit": trunc_voxels * voxel, "conf_min": conf_min,
             "raw": raw, "vertices": n_v, "faces": n_f, "fuse_s": round(t_fuse, 2),
             "total_s": round(time.perf_counter() - t0, 2), "depth": "gt" if gt_depth else "depth_set"}
    write_json(Path(out_mesh) / "index.json", {"schema": "mesh", "file": "mesh.ply", "frame": "world", "tsdf": stats})
    return stats


def write_unit_mesh(v: np.ndarray, f: np.ndarray, world_from_unit: np.ndarray, out_mesh: Path,
                    min_component_diameter: float = 0.05) -> tuple[int, int]:
    """A unit-frame mesh, cleaned as the mesh stage cleans (small components dropped), written to
    ``out_mesh`` as a world-frame mesh artifact (mesh.ply + index.json) -> (vertices, faces)."""
    from stages.mesh import to_world
    from stages.mesh.cleanup import cleanup      # the mesh stage's own cleanup (read-only use)
    if len(f):
        v, f = cleanup(np.asarray(v, np.float64), np.asarray(f, np.int64), False, min_component_diameter, 0, 0, 0)
    vw, fw = to_world(v, f, world_from_unit)
    out_mesh.mkdir(parents=True, exist_ok=True)
    write_ply(out_mesh / "mesh.ply", vw, fw)
    write_json(out_mesh / "index.json", {"schema": "mesh", "file": "mesh.ply", "frame": "world"})
    return int(len(vw)), int(len(fw))
