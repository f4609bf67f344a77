"""Estimated cameras vs GT cameras: Sim(3) from matched camera centres and per-view pose errors.

The camera_set's cam_from_world lives in the reconstruction's world frame (the frame the mesh is
in); ``camera_alignment`` finds gt_from_rec = (s, R, t) with the trimmed Umeyama of
``stages.common.align`` on the centres of cameras whose ids match. ``pose_errors`` maps each
estimated camera into the GT frame (R_est R^T, centre s R c + t) and reports the rotation angle to
the GT rotation and the centre error relative to the GT radius and to the camera spread (mean
distance of the GT centres from their centroid).
"""
from __future__ import annotations

import numpy as np

from stages.common.align import robust_umeyama, rotation_error_deg, similarity_matrix
from stages.common.cameras import Camera


def match_cameras(est: list[Camera], gt: list[Camera]) -> list[tuple[Camera, Camera]]:
    """Pairs (estimated, GT) with the same id, in GT order."""
    by_id = {c.id: c for c in est}
    return [(by_id[g.id], g) for g in gt if g.id in by_id]


def same_frame(pairs: list[tuple[Camera, Camera]], tol_rel: float = 1e-6) -> bool:
    """True when the estimated cameras already sit on the GT ones (poses imported from GT)."""
    ce = np.array([e.center for e, _ in pairs])
    cg = np.array([g.center for _, g in pairs])
    spread = max(float(np.linalg.norm(cg - cg.mean(0), axis=1).mean()), 1e-12)
    return bool(np.abs(ce - cg).max() <= tol_rel * spread and
                all(rotation_error_deg(e.cam_from_world[:3, :3], g.cam_from_world[:3, :3]) < 1e-4
                    for e, g in pairs))


def camera_alignment(pairs: list[tuple[Camera, Camera]], keep: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(gt_from_rec [4, 4] similarity, inlier mask [N]) from matched camera centres."""
    if len(pairs) < 3:
        raise ValueError(f"{len(pairs)} estimated cameras match GT camera ids; Sim(3) needs at least 3")
    ce = np.array([e.center for e, _ in pairs])
    cg = np.array([g.center for _, g in pairs])
    s, R, t, inl = robust_umeyama(ce, cg, keep=keep if len(pairs) >= 5 else 1.0)
    return similarity_matrix(s, R, t), inl


def pose_errors(pairs: list[tuple[Camera, Camera]], gt_from_rec: np.ndarray, radius: float) -> dict:
    """Per-view rotation (deg) and centre errors plus mean/median summaries."""
    s = float(np.cbrt(np.linalg.det(gt_from_rec[:3, :3])))
    R = gt_from_rec[:3, :3] / s
    cg = np.array([g.center for _, g in pairs])
    spread = max(float(np.linalg.norm(cg - cg.mean(0), axis=1).mean()), 1e-12)
    views = []
    for e, g in pairs:
        R_est = e.cam_from_world[:3, :3] @ R.T
        c_est = gt_from_rec[:3, :3] @ e.center + gt_from_rec[:3, 3]
        err = float(np.linalg.norm(c_est - g.center))
        views.append({"id": g.id, "rot_deg": rotation_error_deg(R_est, g.cam_from_world[:3, :3]),
                      "center_err": err, "center_err_rel": err / radius, "center_err_spread": err / spread})
    rot = np.array([v["rot_deg"] for v in views])
    cen = np.array([v["center_err_rel"] for v in views])
    return {"views": views, "n": len(views),
            "rot_deg_mean": float(rot.mean()), "rot_deg_median": float(np.median(rot)),
            "rot_deg_max": float(rot.max()),
            "center_err_rel_mean": float(cen.mean()), "center_err_rel_median": float(np.median(cen)),
            "center_err_spread_median": float(np.median([v["center_err_spread"] for v in views])),
            "camera_spread": spread, "scale": s}
