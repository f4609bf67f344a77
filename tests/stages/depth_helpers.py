"""Analytic test scenes for the depth stage: a procedurally textured sphere (optionally in front of a
textured backdrop plane), ray-cast exactly with 3x3 supersampling, and writers for the artifacts
the depth stage reads (image_set, camera_set, point_cloud, mask_set, gt)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.cameras import Camera, look_at, write_camera_set
from stages.common.io import write_exr, write_image_set, write_json, write_mask, write_ply

RADIUS = 0.6
PLANE_Z = -0.75


def _texture(X: np.ndarray, seed: int = 3) -> np.ndarray:
    """RGB in [0, 1] for points X [N, 3]: random 3D Fourier features (view-independent)."""
    rng = np.random.default_rng(seed)
    out = np.full((len(X), 3), 0.5)
    for c in range(3):
        w = rng.normal(size=(12, 3))
        w = w / np.linalg.norm(w, axis=1, keepdims=True) * rng.uniform(6, 30, size=(12, 1))
        ph = rng.uniform(0, 2 * np.pi, 12)
        out[:, c] += (0.35 / np.sqrt(12)) * np.sin(X @ w.T + ph).sum(1) * 1.6
    return np.clip(out, 0, 1)


def ring_poses(n: int, dist: float = 2.6, elev_deg: float = 25.0) -> list[np.ndarray]:
    """cam_from_unit [4, 4] for n cameras on a ring (alternating elevations) looking at the origin."""
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        e = np.radians(elev_deg + (8.0 if i % 2 else -8.0))
        c = dist * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
        poses.append(look_at(c, np.zeros(3)))
    return poses


def render(K: np.ndarray, pose: np.ndarray, w: int, h: int, backdrop: bool, ss: int = 2, sphere: bool = True):
    """(rgb [H, W, 3] uint8, z-depth [H, W] (0 = miss), sphere mask [H, W] bool) in the unit frame."""
    o_ = np.arange(ss) / ss + 0.5 / ss
    u, v = np.meshgrid((np.arange(w)[:, None] + o_[None]).ravel(), (np.arange(h)[:, None] + o_[None]).ravel())
    depth, hit_s, X, col = _cast(K, pose, u.ravel(), v.ravel(), backdrop, sphere)
    rgb = col.reshape(h, ss, w, ss, 3).mean((1, 3))
    uc, vc = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_c, hit_c, _, _ = _cast(K, pose, uc.ravel(), vc.ravel(), backdrop, sphere)
    fg = hit_c.reshape(h, w) if sphere else d_c.reshape(h, w) > 0
    return np.round(rgb * 255).astype(np.uint8), d_c.reshape(h, w).astype(np.float32), fg


def _cast(K, pose, u, v, backdrop, sphere=True):
    R, t = pose[:3, :3], pose[:3, 3]
    d_cam = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(K).T  # z = 1
    d = d_cam @ R
    o = -R.T @ t
    b = d @ o
    a = (d * d).sum(1)
    disc = b * b - a * (o @ o - RADIUS ** 2)
    ts = np.where((disc > 0) & sphere, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    hit_s = np.isfinite(ts) & (ts > 0)
    tp = np.where(np.abs(d[:, 2]) > 1e-9, (PLANE_Z - o[2]) / d[:, 2], np.inf)
    hit_p = backdrop & (tp > 0) & (~hit_s | (tp < ts))
    tz = np.where(hit_s & ~hit_p, ts, np.where(hit_p, tp, 0.0))   # ray parameter = z-depth (d_cam z = 1)
    hit_s = hit_s & ~hit_p
    X = o + d * tz[:, None]
    col = np.where((hit_s | hit_p)[:, None], _texture(X), 0.08)
    return tz, hit_s, X, col


def make_scene(folder: Path, n_views: int = 8, size: int = 64, backdrop: bool = False, masks: bool = True,
               world_scale: float = 2.5, world_shift=(0.3, -1.0, 2.0), height: int | None = None,
               sphere: bool = True, points_unit: np.ndarray | None = None, K: np.ndarray | None = None) -> dict:
    """Write images/, cameras/, points/, masks/ (optional), gt/ under folder; return the exact data
    (unit frame): {"ids", "K", "poses", "depths", "fg", "world_from_unit"}."""
    folder = Path(folder)
    h = height or size
    f = 1.1 * size
    K = np.array([[f, 0, size / 2], [0, f, h / 2], [0, 0, 1.0]]) if K is None else K
    poses = ring_poses(n_views)
    ids = [f"v{i:03d}" for i in range(n_views)]
    imgs, depths, fgs = [], [], []
    for p in poses:
        im, dep, fg = render(K, p, size, h, backdrop, sphere=sphere)
        imgs.append(im), depths.append(dep), fgs.append(fg)
    wfu = np.eye(4)
    wfu[:3, :3] *= world_scale
    wfu[:3, 3] = world_shift
    cams = [Camera(i, size, h, K, cam_from_gt(p, wfu)) for i, p in zip(ids, poses)]  # rigid cam_from_world
    write_image_set(folder / "images", ids, imgs)
    write_camera_set(folder / "cameras", cams, wfu)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3))
    pts = pts / np.linalg.norm(pts, axis=1, keepdims=True) * RADIUS if points_unit is None else points_unit
    pw = pts @ wfu[:3, :3].T + wfu[:3, 3]
    (folder / "points").mkdir(parents=True, exist_ok=True)
    write_ply(folder / "points" / "points.ply", pw, vertex_attrs={"track_length": np.full(len(pw), 3, np.int32)})
    write_json(folder / "points" / "index.json", {"schema": "point_cloud", "file": "points.ply",
                                                   "count": len(pw), "frame": "world"})
    if masks:
        (folder / "masks").mkdir(parents=True, exist_ok=True)
        for i, fg in zip(ids, fgs):
            write_mask(folder / "masks" / f"{i}.png", fg)
        write_json(folder / "masks" / "index.json", {"schema": "mask_set", "foreground_value": 255, "masks": [
            {"id": i, "file": f"{i}.png", "width": size, "height": h} for i in ids]})
    # GT in a third frame: gt_world = g * unit rotated + shift (depth scales by g).
    g = 0.7
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    gfu = np.eye(4)
    gfu[:3, :3] = g * Rz
    gfu[:3, 3] = [5.0, 0, -1]
    gt = folder / "gt"
    gt.mkdir(parents=True, exist_ok=True)
    gt_cams = [Camera(i, size, h, K, cam_from_gt(p, gfu)) for i, p in zip(ids, poses)]
    write_camera_set(gt, gt_cams, np.eye(4))
    import os
    os.replace(gt / "index.json", gt / "cameras.json")
    for i, dep in zip(ids, depths):
        write_exr(gt / f"{i}.depth.exr", dep * g)
    write_json(gt / "index.json", {"schema": "gt", "available": True, "mesh": None, "cameras": "cameras.json",
                                   "depths": [{"id": i, "file": f"{i}.depth.exr"} for i in ids],
                                   "masks": None, "radius": RADIUS * g, "center": gfu[:3, 3].tolist()})
    return {"ids": ids, "K": K, "poses": poses, "depths": depths, "fg": fgs, "world_from_unit": wfu}


def cam_from_gt(cam_from_unit: np.ndarray, gt_from_unit: np.ndarray) -> np.ndarray:
    """Rigid cam_from_gt-world for a unit-frame pose, with gt = s R unit + c (scale s multiplies t)."""
    s = np.cbrt(np.linalg.det(gt_from_unit[:3, :3]))
    R_g, c = gt_from_unit[:3, :3] / s, gt_from_unit[:3, 3]
    M = np.eye(4)
    M[:3, :3] = cam_from_unit[:3, :3] @ R_g.T
    M[:3, 3] = s * cam_from_unit[:3, 3] - M[:3, :3] @ c
    return M


def synthetic_scene(folder: Path, obj: str = "vase", views: int = 40, resolution: int = 256, seed: int = 0,
                    n_points: int = 4000) -> dict:
    """Render a built-in synthetic object (stages.ingest.synthetic) and write its artifacts with EXACT
    cameras: camera_set in the GT world frame with world_from_unit = (radius, centre), points = a random
    subset of GT mesh vertices (world), masks = the object masks. Returns GT depth in the unit frame."""
    from stages.ingest.synthetic import render_synthetic
    sc = render_synthetic(obj, views=views, resolution=resolution, seed=seed)
    folder = Path(folder)
    wfu = np.eye(4)
    wfu[:3, :3] *= sc.radius
    wfu[:3, 3] = sc.center
    h, w = sc.images.shape[1:3]
    cams = [Camera(i, w, h, sc.K, M) for i, M in zip(sc.ids, sc.cam_from_world)]
    write_image_set(folder / "images", list(sc.ids), list(sc.images))
    write_camera_set(folder / "cameras", cams, wfu)
    rng = np.random.default_rng(seed)
    V = sc.vertices[rng.choice(len(sc.vertices), min(n_points, len(sc.vertices)), replace=False)]
    (folder / "points").mkdir(parents=True, exist_ok=True)
    write_ply(folder / "points" / "points.ply", V, vertex_attrs={"track_length": np.full(len(V), 3, np.int32)})
    write_json(folder / "points" / "index.json", {"schema": "point_cloud", "file": "points.ply",
                                                   "count": len(V), "frame": "world"})
    (folder / "masks").mkdir(parents=True, exist_ok=True)
    for i, m in zip(sc.ids, sc.masks):
        write_mask(folder / "masks" / f"{i}.png", m)
    write_json(folder / "masks" / "index.json", {"schema": "mask_set", "foreground_value": 255, "masks": [
        {"id": i, "file": f"{i}.png", "width": w, "height": h} for i in sc.ids]})
    (folder / "gt").mkdir(parents=True, exist_ok=True)
    write_json(folder / "gt" / "index.json", {"schema": "gt", "available": False, "mesh": None, "cameras": None})
    return {"ids": list(sc.ids), "depths": [d / sc.radius for d in sc.depth], "fg": list(sc.masks)}


def depth_errors(maps: dict, gt: dict) -> dict:
    """Median AbsRel over confident (>= 0.5) and over all foreground pixels, coverage, per the issue."""
    conf, allr, cov = [], [], []
    for i, fg, g in zip(gt["ids"], gt["fg"], gt["depths"]):
        d, c = maps[i]
        rel = np.where(d > 0, np.abs(d - g) / np.maximum(g, 1e-9), 1.0)
        conf.append(rel[fg & (c >= 0.5)])
        allr.append(rel[fg])
        cov.append((c[fg] >= 0.5).sum())
    n_fg = sum(int(f.sum()) for f in gt["fg"])
    return {"median_absrel_confident": float(np.median(np.concatenate(conf))), "coverage": sum(cov) / n_fg,
            "median_absrel_all_fg": float(np.median(np.concatenate(allr))),
            "mean_absrel_all_fg": float(np.mean(np.concatenate(allr)))}


def dtu_scene(src: Path, folder: Path, ids: list[int]) -> None:
    """Artifacts for MonoSDF's DTU scan (cameras.npz + *_rgb.png) without SfM: P = world_mat decomposed,
    K cropped as SOURCE.txt says (cx -= 200; K[:2] *= 384 / 1200), world_from_unit = scale_mat, and an
    empty point cloud (so depth bounds come from the unit sphere)."""
    import cv2
    from stages.common.io import read_rgb
    cams_npz = np.load(Path(src) / "cameras.npz")
    folder = Path(folder)
    names, imgs, cams = [], [], []
    for i in ids:
        P = cams_npz[f"world_mat_{i}"][:3, :4]
        K, R, c, *_ = cv2.decomposeProjectionMatrix(P)
        K = K / K[2, 2]
        K[0, 2] -= 200
        K[:2] *= 384 / 1200
        c = (c[:3] / c[3]).ravel()
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = -R @ c
        im = read_rgb(Path(src) / f"{i:06d}_rgb.png")
        names.append(f"{i:06d}")
        imgs.append(im)
        cams.append(Camera(f"{i:06d}", im.shape[1], im.shape[0], K, M))
    write_image_set(folder / "images", names, imgs)
    write_camera_set(folder / "cameras", cams, cams_npz["scale_mat_0"])
    (folder / "points").mkdir(parents=True, exist_ok=True)
    write_ply(folder / "points" / "points.ply", np.zeros((0, 3)), vertex_attrs={"track_length": np.zeros(0, np.int32)})
    write_json(folder / "points" / "index.json", {"schema": "point_cloud", "file": "points.ply", "count": 0,
                                                   "frame": "world"})
    (folder / "gt").mkdir(parents=True, exist_ok=True)
    write_json(folder / "gt" / "index.json", {"schema": "gt", "available": False, "mesh": None, "cameras": None})


def reprojection_disagreement(out: Path, cameras: Path, min_conf: float) -> dict:
    """Median relative disagreement when each view's depth (conf >= min_conf) is reprojected into its
    listed sources and compared with their depth there (bilinear, both known)."""
    import torch
    from stages.common.io import read_exr, read_index
    from stages.depth.consistency import check_pair
    from stages.depth.views import View
    from stages.common.cameras import cam_from_unit, read_camera_set
    cams, wfu, _ = read_camera_set(cameras)
    byid = {c.id: c for c in cams}
    idx = read_index(out)
    maps = {e["id"]: (read_exr(out / e["depth"]), read_exr(out / e["confidence"])) for e in idx["depths"]}
    views = {i: View(i, np.zeros((byid[i].height, byid[i].width, 3), np.uint8), byid[i].K,
                     cam_from_unit(byid[i].cam_from_world, wfu), None) for i in maps}
    rels = []
    for e in idx["depths"]:
        d, c = maps[e["id"]]
        d = torch.from_numpy(np.where(c >= min_conf, d, 0))
        for s in e.get("sources", []):
            ok, zr = check_pair(views[e["id"]], views[s], d, torch.from_numpy(maps[s][0]), 1e9, 1e9, "cpu")
            r = ((zr - d).abs() / d.clamp_min(1e-9))[ok]
            rels.append(r.numpy())
    r = np.concatenate(rels)
    return {"median_rel": float(np.median(r)), "p90_rel": float(np.percentile(r, 90)), "pairs_pixels": int(r.size)}
