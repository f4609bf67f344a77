"""Evaluator cross-check: our chamfer / F1 against Open3D on the same samples.

Our evaluator (stages/evaluate/geometry.py) samples both meshes at one fixed density and measures
exact point-to-TRIANGLE distances (vcglib grid search via pymeshlab). Two independent checks:

A. same samples, same definition: the evaluator's own sample sets and T&T voxel representatives
   (reproduced by replaying its random generator), distances by Open3D's RaycastingScene
   ``compute_distance`` (Embree BVH, point-to-triangle). Chamfer and F1 must agree to 1 %.
B. nearest-sample vs nearest-sample (the T&T / DTU scripts' style): Open3D's
   ``compute_point_cloud_distance`` from our samples to a dense Open3D uniform sampling of the
   other mesh. A nearest-sample distance overestimates the surface distance by ~half the sample
   spacing for points on the surface, so B converges to our numbers as the density grows; it is
   reported at two densities to show the trend, not held to 1 %.
"""
from __future__ import annotations

import numpy as np

from stages.evaluate.distances import voxel_downsample
from stages.evaluate.geometry import compare_meshes, cull_by_masks, sample_points


def _metrics(acc, comp, ir_by_t, ig_by_t, radius, max_dist, taus):
    a = float(acc[acc < max_dist].mean()) if (acc < max_dist).any() else max_dist
    c = float(comp[comp < max_dist].mean()) if (comp < max_dist).any() else max_dist
    out = {"chamfer": 0.5 * (a + c), "chamfer_rel": 0.5 * (a + c) / radius, "accuracy": a, "completeness": c}
    for t in taus:
        tau = t * radius
        p = float((acc[ir_by_t[t]] < tau).mean())
        r = float((comp[ig_by_t[t]] < tau).mean())
        out[f"f1@{t:g}"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return out


def _rel(a, b):
    return abs(a - b) / max(abs(b), 1e-12)


def crosscheck(rec_v, rec_f, gt_v, gt_f, radius, spacing_rel=0.005, max_dist_rel=0.1, taus_rel=(0.005, 0.01),
               tau_rel=0.005, seed=0, oversample=2.0, cull_views=None, cull_dilate_px=0,
               dense_factors=(2, 4)) -> dict:
    import open3d as o3d
    taus = tuple(sorted(set(taus_rel) | {tau_rel}))
    ours, arrays = compare_meshes(rec_v, rec_f, gt_v, gt_f, radius, spacing_rel=spacing_rel,
                                  max_dist_rel=max_dist_rel, taus_rel=tuple(taus_rel), tau_rel=tau_rel,
                                  outliers="drop", seed=seed, cull_views=cull_views,
                                  cull_dilate_px=cull_dilate_px, oversample=oversample)
    # replay the evaluator's generator: same samples, same voxel representatives
    rng = np.random.default_rng(seed)
    spacing = spacing_rel * radius
    P_rec = sample_points(rec_v, rec_f, spacing, rng, oversample)
    if cull_views:
        P_rec = P_rec[cull_by_masks(P_rec, cull_views, cull_dilate_px)]
    P_gt = sample_points(gt_v, gt_f, spacing, rng, oversample)
    assert len(P_rec) == len(arrays["rec_points"]) and np.allclose(P_rec, arrays["rec_points"]), "replay mismatch"
    ir, ig = {}, {}
    for t in taus:
        ir[t] = voxel_downsample(P_rec, t * radius / 2, rng)
        ig[t] = voxel_downsample(P_gt, t * radius / 2, rng)
    max_dist = max_dist_rel * radius
    cap = max(max_dist, max(taus) * radius) * 1.0001

    def scene(v, f):
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3d.core.Tensor(np.asarray(v, np.float32)), o3d.core.Tensor(np.asarray(f, np.uint32)))
        return sc

    acc_o = scene(gt_v, gt_f).compute_distance(o3d.core.Tensor(P_rec.astype(np.float32))).numpy().astype(np.float64)
    comp_o = scene(rec_v, rec_f).compute_distance(o3d.core.Tensor(P_gt.astype(np.float32))).numpy().astype(np.float64)
    acc_o[acc_o > cap] = np.inf
    comp_o[comp_o > cap] = np.inf
    ref = _metrics(arrays["acc"], arrays["comp"], ir, ig, radius, max_dist, taus)
    o3d_a = _metrics(acc_o, comp_o, ir, ig, radius, max_dist, taus)
    evaluator = {"chamfer": ours["chamfer"], "chamfer_rel": ours["chamfer_rel"],
                 **{f"f1@{t:g}": ours["fscore"][f"{t:g}"]["f1"] for t in taus}}
    keys = ["chamfer"] + [f"f1@{t:g}" for t in taus]
    rel_a = {k: _rel(o3d_a[k], evaluator[k]) for k in keys}
    out = {"n_rec_samples": int(len(P_rec)), "n_gt_samples": int(len(P_gt)), "evaluator": evaluator,
           "replayed_with_vcglib": ref,
           "A_open3d_point_to_triangle": {**o3d_a, "rel_diff": rel_a, "max_rel_diff": max(rel_a.values()),
                                          "agree_1pct": bool(max(rel_a.values()) <= 0.01),
                                          "per_point_max_abs_diff_rel": float(np.nanmax(np.abs(
                                              np.where(np.isfinite(acc_o) & np.isfinite(arrays["acc"]),
                                                       acc_o - arrays["acc"], 0))) / radius)}}
    # B: nearest-sample distances to dense Open3D samplings of the other mesh
    B = {}
    for fct in dense_factors:
        def dense(v, f, n_ref):
            m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(v, np.float64)),
                                          o3d.utility.Vector3iVector(np.asarray(f, np.int32)))
            return m.sample_points_uniformly(number_of_points=int(n_ref))
        pc_rec = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P_rec))
        pc_gt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P_gt))
        d_gt = dense(gt_v, gt_f, len(P_gt) * fct * fct)
        d_rec = dense(rec_v, rec_f, len(P_rec) * fct * fct)
        acc_b = np.asarray(pc_rec.compute_point_cloud_distance(d_gt), np.float64)
        comp_b = np.asarray(pc_gt.compute_point_cloud_distance(d_rec), np.float64)
        mb = _metrics(acc_b, comp_b, ir, ig, radius, max_dist, taus)
        B[f"dense_x{fct * fct}"] = {**mb, "rel_diff": {k: _rel(mb[k], evaluator[k]) for k in keys},
                                    "dense_spacing_rel": spacing_rel / fct}
    out["B_open3d_nearest_sample"] = B
    return out
