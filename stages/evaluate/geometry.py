"""DTU-style Chamfer and Tanks-and-Temples-style precision/recall/F1 between two meshes.

Both surfaces are sampled at one fixed density: area-uniform random points at ``oversample`` per
spacing^2, then DTU's random-order radius thinning at ``spacing`` (= spacing_rel x GT radius).
Distances from each sample set to the other mesh are exact point-to-triangle distances
(``distances.mesh_distance``), searched up to cap = max(max_dist, largest tau).
DTU: accuracy = mean rec->GT distance, completeness = mean GT->rec distance, over distances below
``max_dist`` (outliers == "drop", the DTU scripts' rule; their share is reported) or with
distances clamped at it (outliers == "clamp"); chamfer = (acc + comp) / 2. T&T: both sample sets
are voxel-downsampled at tau/2 (one representative sample per voxel, so points stay on the
surface) and precision/recall = share within tau, F1 = 2PR/(P+R).

Crop (``crop`` = (center, radius)): only the surface inside that sphere is scored, on both meshes:
samples are drawn on the faces that reach into it and those outside it are dropped; distances are
still to the whole other mesh near the sphere (its faces within radius + cap), so a sample near the
boundary gets its exact distance. Sample budget: when a surface needs more than ``max_points``
samples at ``spacing`` (a reconstruction holding a whole room), the spacing of both sample sets is
raised until it fits and ``sampling.spacing_raised`` records it, instead of failing.
"""
from __future__ import annotations

import numpy as np

from stages.common.cameras import project

from .distances import closest_point_on_triangles, mesh_area, mesh_distance, radius_thin, sample_surface, voxel_downsample

MAX_POINTS = 20_000_000


def sample_points(vertices: np.ndarray, faces: np.ndarray, spacing: float, rng: np.random.Generator,
                  oversample: float = 2.0, max_points: int = MAX_POINTS,
                  crop: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """Fixed-density surface samples [N, 3]: oversampled area-uniform points thinned at ``spacing``;
    ``crop`` (center, radius): only the samples inside that sphere."""
    if len(faces) == 0:
        return np.zeros((0, 3))
    n = int(np.ceil(oversample * mesh_area(vertices, faces) / spacing ** 2))
    if n > max_points:
        raise ValueError(f"sampling at spacing {spacing:.3g} needs {n} points (> {max_points}); "
                         "raise spacing_rel")
    pts, _ = sample_surface(vertices, faces, max(n, 1), rng)
    if crop is not None:
        pts = pts[in_sphere(pts, *crop)]
    return pts[radius_thin(pts, spacing, rng)]


def in_sphere(points: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Keep mask [N]: points within ``radius`` of ``center``."""
    return ((np.asarray(points) - np.asarray(center)) ** 2).sum(1) <= radius * radius


def crop_faces(vertices: np.ndarray, faces: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """The faces [K, 3] of ``faces`` that reach into the sphere (center, radius): exact
    point-to-triangle distance from the centre <= radius (triangles far off are skipped cheaply)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return f
    tri = np.asarray(vertices, dtype=np.float64)[f]
    c = np.asarray(center, dtype=np.float64)
    cen = tri.mean(1)
    ext = np.sqrt(((tri - cen[:, None]) ** 2).sum(2).max(1))
    dc = np.sqrt(((cen - c) ** 2).sum(1))
    keep = dc <= radius                                   # the centroid is inside
    unsure = np.nonzero(~keep & (dc - ext <= radius))[0]
    if len(unsure):
        t = tri[unsure]
        q = closest_point_on_triangles(np.broadcast_to(c, (len(unsure), 3)), t[:, 0], t[:, 1], t[:, 2])
        keep[unsure[((q - c) ** 2).sum(1) <= radius * radius]] = True
    return f[keep]


def cull_by_masks(points: np.ndarray, views: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  dilate_px: int) -> np.ndarray:
    """Keep mask [N]: a point is culled when it projects (in front of the camera) inside some view's
    image but outside that view's mask dilated by ``dilate_px``. views: (K, cam_from_world, mask)."""
    import cv2
    keep = np.ones(len(points), dtype=bool)
    for K, M, mask in views:
        m = (np.asarray(mask) > 127).astype(np.uint8)
        if dilate_px > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
            m = cv2.dilate(m, k)
        uv, z = project(points, K, M)
        h, w = m.shape
        u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(inside)[0]
        keep[idx[m[v[idx], u[idx]] == 0]] = False
    return keep


def _mean_under(d: np.ndarray, max_dist: float, outliers: str) -> float:
    if outliers == "clamp":
        return float(np.minimum(d, max_dist).mean()) if len(d) else float("nan")
    sel = d[d < max_dist]
    return float(sel.mean()) if len(sel) else float(max_dist)


def compare_meshes(rec_v: np.ndarray, rec_f: np.ndarray, gt_v: np.ndarray, gt_f: np.ndarray, radius: float,
                   spacing_rel: float = 0.004, max_dist_rel: float = 0.1, taus_rel: tuple = (0.005, 0.01),
                   tau_rel: float = 0.005, outliers: str = "drop", seed: int = 0,
                   cull_views: list | None = None, cull_dilate_px: int = 0,
                   oversample: float = 2.0, crop: tuple[np.ndarray, float] | None = None,
                   max_points: int = MAX_POINTS) -> tuple[dict, dict]:
    """(metrics dict, arrays for figures {rec_points, acc, gt_points, comp}); ``crop``: (center,
    radius) of the sphere to score inside (see the module docstring), ``max_points``: the sample budget."""
    rng = np.random.default_rng(seed)
    spacing = spacing_rel * radius
    max_dist = max_dist_rel * radius
    cap = max(max_dist, max(taus_rel + (tau_rel,)) * radius) * 1.0001
    rec_f, gt_f = np.asarray(rec_f, dtype=np.int64), np.asarray(gt_f, dtype=np.int64)
    faces_in = {"rec": rec_f, "gt": gt_f}                 # sampled
    faces_near = {"rec": rec_f, "gt": gt_f}               # distance targets
    crop_info = None
    if crop is not None:
        c, r = np.asarray(crop[0], dtype=np.float64), float(crop[1])
        for k, (v, f) in {"rec": (rec_v, rec_f), "gt": (gt_v, gt_f)}.items():
            faces_near[k] = crop_faces(v, f, c, r + cap)
            faces_in[k] = crop_faces(v, faces_near[k], c, r)
        crop = (c, r)
        crop_info = {"center": c.tolist(), "radius": r, "rec_faces": int(len(faces_in["rec"])),
                     "rec_faces_total": int(len(rec_f)), "gt_faces": int(len(faces_in["gt"])),
                     "gt_faces_total": int(len(gt_f))}
        if len(faces_in["rec"]) == 0:
            raise ValueError(f"the reconstruction has no surface inside the evaluation sphere (centre "
                             f"{np.round(c, 4).tolist()}, radius {r:.4g}, GT frame): it missed the object")
    area = max(mesh_area(rec_v, faces_in["rec"]), mesh_area(gt_v, faces_in["gt"]))
    raised = None
    if oversample * area / spacing ** 2 > max_points:     # too many samples: coarser, never a failure
        new = float(np.sqrt(oversample * area / max_points)) * 1.001
        raised = {"from": spacing, "to": new, "from_rel": spacing_rel, "to_rel": new / radius,
                  "max_points": int(max_points),
                  "reason": f"{oversample * area / spacing ** 2:.3g} samples needed at spacing {spacing:.3g} "
                            f"(> {max_points}); area {area:.4g}"}
        spacing = new
    P_rec = sample_points(rec_v, faces_in["rec"], spacing, rng, oversample, max_points, crop)
    n_before = len(P_rec)
    if cull_views:
        P_rec = P_rec[cull_by_masks(P_rec, cull_views, cull_dilate_px)]
    P_gt = sample_points(gt_v, faces_in["gt"], spacing, rng, oversample, max_points, crop)
    if len(P_rec) == 0:
        raise ValueError("the reconstruction has no surface samples left (empty mesh or all culled)")
    acc = mesh_distance(P_rec, gt_v, faces_near["gt"], cap) if len(faces_near["gt"]) else np.full(len(P_rec), np.inf)
    comp = mesh_distance(P_gt, rec_v, faces_near["rec"], cap) if len(faces_near["rec"]) else np.full(len(P_gt), np.inf)
    a = _mean_under(acc, max_dist, outliers)
    c = _mean_under(comp, max_dist, outliers)
    out = {
        "accuracy": a, "completeness": c, "chamfer": 0.5 * (a + c),
        "accuracy_rel": a / radius, "completeness_rel": c / radius, "chamfer_rel": 0.5 * (a + c) / radius,
        "chamfer_clamped_rel": 0.5 * (_mean_under(acc, max_dist, "clamp") +
                                      _mean_under(comp, max_dist, "clamp")) / radius,
        "accuracy_median": float(np.median(acc)), "completeness_median": float(np.median(comp)),
        "accuracy_outlier_share": float((acc >= max_dist).mean()),
        "completeness_outlier_share": float((comp >= max_dist).mean()),
        "max_dist": max_dist, "max_dist_rel": max_dist_rel, "outliers": outliers,
        "sampling": {"spacing": spacing, "spacing_rel": spacing / radius, "oversample": oversample,
                     "rec_points": int(len(P_rec)), "gt_points": int(len(P_gt)),
                     "rec_points_culled": int(n_before - len(P_rec)), "distance": "point-to-triangle (exact)",
                     "spacing_raised": raised},
        "radius": radius, "crop": crop_info,
    }
    fscore = {}
    for t in sorted(set(taus_rel) | {tau_rel}):
        tau = t * radius
        ir = voxel_downsample(P_rec, tau / 2, rng)
        ig = voxel_downsample(P_gt, tau / 2, rng)
        p = float((acc[ir] < tau).mean())
        r = float((comp[ig] < tau).mean())
        f = 2 * p * r / (p + r) if p + r > 0 else 0.0
        fscore[f"{t:g}"] = {"tau": tau, "precision": p, "recall": r, "f1": f,
                            "rec_voxels": int(len(ir)), "gt_voxels": int(len(ig))}
    prim = fscore[f"{tau_rel:g}"]
    out.update({"precision": prim["precision"], "recall": prim["recall"], "f1": prim["f1"],
                "tau_rel": tau_rel, "tau": prim["tau"], "fscore": fscore})
    return out, {"rec_points": P_rec, "acc": acc, "gt_points": P_gt, "comp": comp}
