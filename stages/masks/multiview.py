"""Optional multi-view check: flag pixels no other view confirms as transient (a person in one view).

There is no depth yet when masks run (the depth stage consumes masks), so the 3D point behind each
pixel is found by a small plane sweep: for a reference view at ~``side`` px, fronto-parallel
planes in inverse depth over the unit sphere's depth range (plus the plane at infinity) warp the
``sources`` nearest views onto it by homographies; the cost of a plane is the mean of the best
``best_k`` per-source 5x5 colour differences (images divided by their median grey level so that
exposure changes cancel). A static pixel agrees with some depth; a transient one agrees with none:
pixels whose minimum cost exceeds ``thr`` are transient. Pixels fewer than ``best_k`` sources see
are never flagged. Pixels that match the plane at infinity clearly better than any depth inside
the sphere, and unconfirmed regions that touch the image border and exceed ``backdrop_area`` of it
and are smooth
(an orbit sees a different part of a distant backdrop in every view), are returned as ``far`` and
treated as background, not as distractors. An explicit depth (``depths``)
may replace the sweep: then the cost is taken
at that depth only (used by tests with exact depth).
"""
from __future__ import annotations

import numpy as np

from stages.common.cameras import Camera, cam_from_unit, camera_rays


def _small(rgb: np.ndarray, side: int, normalise: bool) -> tuple[np.ndarray, float]:
    import cv2
    h, w = rgb.shape[:2]
    s = min(1.0, side / max(h, w))
    im = cv2.resize(rgb, (max(8, round(w * s)), max(8, round(h * s))), interpolation=cv2.INTER_AREA)
    f = im.astype(np.float32) / 255.0
    return (f / max(float(np.median(f.mean(2))), 0.05) * 0.5 if normalise else f), s


def _K(cam: Camera, s: float) -> np.ndarray:
    K = cam.K.copy()
    K[:2] *= s
    K[0, 2] -= 0.5  # pixel centres at +0.5 -> OpenCV integer centres
    K[1, 2] -= 0.5
    return K


def _warp(f_j: np.ndarray, Kr: np.ndarray, Ks: np.ndarray, M: np.ndarray, q: float | None,
          dz: np.ndarray | None, hw: tuple[int, int]) -> np.ndarray:
    """Source image f_j seen from the reference: through the plane of inverse depth ``q`` (a
    homography), or, with ``q`` None, through the per-pixel depth ``dz`` (back-project, project, remap);
    -1 outside the source."""
    import cv2
    h, w = hw
    R, t = M[:3, :3], M[:3, 3]
    if q is not None:
        H = Ks @ (R + np.outer(t, [0.0, 0.0, q])) @ np.linalg.inv(Kr)
        return cv2.warpPerspective(f_j, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=(-1, -1, -1))
    K_centres = Kr + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])  # back to pixel centres at +0.5
    ray = camera_rays(K_centres, w, h).reshape(h, w, 3)
    pc = (ray * dz[..., None]) @ R.T + t
    uv = pc @ Ks.T
    z = np.where(pc[..., 2] > 1e-6, uv[..., 2], np.nan)
    mx, my = (uv[..., 0] / z).astype(np.float32), (uv[..., 1] / z).astype(np.float32)
    mx[~(dz > 0)] = -1e6
    return cv2.remap(f_j, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)


def _split_backdrop(flag: np.ndarray, f_i: np.ndarray, backdrop_area: float) -> tuple[np.ndarray, np.ndarray]:
    """(transient, backdrop) from the unconfirmed pixels ``flag``: regions that touch the image border,
    exceed ``backdrop_area`` of it and are smooth are backdrop (an orbit sees a different part of a
    distant backdrop in every view); a textured sprite at the border stays a distractor."""
    import cv2
    h, w = flag.shape
    n, lab, st, _ = cv2.connectedComponentsWithStats(flag, connectivity=8)
    x0, y0, bw, bh, area = (st[:, k] for k in range(5))
    backdrop = (area > backdrop_area * flag.size) & ((x0 == 0) | (y0 == 0) | (x0 + bw == w) | (y0 + bh == h))
    backdrop[0] = False
    if backdrop.any():
        g = f_i.mean(2)
        std = np.sqrt(np.clip(cv2.blur(g * g, (7, 7)) - cv2.blur(g, (7, 7)) ** 2, 0, None))
        for c in np.nonzero(backdrop)[0]:
            backdrop[c] = np.median(std[lab == c]) < 0.03
    return (flag > 0) & ~backdrop[lab], backdrop[lab]


def transient_masks(images: list[np.ndarray], cams: list[Camera], world_from_unit: np.ndarray,
                    planes: int = 32, sources: int = 4, best_k: int = 2, thr: float = 0.04, side: int = 192,
                    depths: list[np.ndarray] | None = None, far_margin: float = 0.03, win: int = 5,
                    normalise: bool = False, backdrop_area: float = 0.08
                    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(transient, far) boolean [H, W] masks per view (same order as ``images``); far = backdrop."""
    import cv2
    smalls = [_small(im, side, normalise) for im in images]
    poses = [cam_from_unit(c.cam_from_world, world_from_unit) for c in cams]
    centers = np.array([-P[:3, :3].T @ P[:3, 3] for P in poses])
    axes = np.array([P[2, :3] for P in poses])
    out, far_out = [], []
    k3 = np.ones((3, 3), np.uint8)
    for i, (f_i, s_i) in enumerate(smalls):
        h, w = f_i.shape[:2]
        Kr = _K(cams[i], s_i)
        d = np.linalg.norm(centers - centers[i], axis=1) + 10.0 * (axes @ axes[i] < 0.3)
        d[i] = np.inf
        src = [j for j in np.argsort(d)[:sources] if np.isfinite(d[j])]
        H0, W0 = images[i].shape[:2]
        if len(src) < best_k:
            out.append(np.zeros((H0, W0), bool))
            far_out.append(np.zeros((H0, W0), bool))
            continue
        dist = float(np.linalg.norm(centers[i]))
        near, far_d = max(0.05, dist - 1.0), dist + 1.0
        dz = cv2.resize(depths[i].astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST) if depths is not None else None
        inv = [None] if depths is not None else list(np.linspace(1.0 / near, 1.0 / far_d, planes)) + [0.0]
        best = np.full((h, w), np.inf, np.float32)
        inf_cost = np.full((h, w), np.inf, np.float32)
        for q in inv:
            costs = []
            for j in src:
                warped = _warp(smalls[j][0], Kr, _K(cams[j], smalls[j][1]), poses[j] @ np.linalg.inv(poses[i]),
                               q, dz, (h, w))
                valid = cv2.erode((warped[..., 0] >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                # sampling-insensitive difference (Birchfield-Tomasi style): distance of the reference
                # colour to the source's 3x3 min..max envelope, so +-1 px of depth quantisation is free
                lo, hi = cv2.erode(warped, k3), cv2.dilate(warped, k3)
                c = cv2.blur(np.maximum(np.maximum(f_i - hi, lo - f_i), 0).mean(2), (win, win))
                costs.append(np.where(valid, c, np.inf))
            cost = np.sort(np.stack(costs), axis=0)[:best_k].mean(0)  # inf where fewer than best_k sources see it
            if q == 0.0:
                inf_cost = cost
            else:
                best = np.minimum(best, cost)
        far = np.isfinite(inf_cost) & (inf_cost + far_margin < best)
        best = np.minimum(best, inf_cost)
        flag = cv2.morphologyEx((np.isfinite(best) & (best > thr)).astype(np.uint8), cv2.MORPH_OPEN, k3)
        flag, backdrop = _split_backdrop(flag, f_i, backdrop_area)
        far = cv2.morphologyEx((far | backdrop).astype(np.uint8), cv2.MORPH_OPEN, k3)
        up = lambda m: cv2.resize(m.astype(np.float32), (W0, H0), interpolation=cv2.INTER_LINEAR) > 0.5  # noqa: E731
        out.append(up(flag))
        far_out.append(up(far) & ~out[-1])
    return out, far_out
