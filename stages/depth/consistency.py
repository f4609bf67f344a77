"""Multi-view geometric consistency, fusion, confidence and image-guided hole filling.

A reference pixel is consistent with a neighbour view when its 3D point, projected into the
neighbour, read back at the neighbour's depth (bilinear) and reprojected, lands within
``px`` pixels and ``rel`` relative depth of where it started (COLMAP / MVSNet style). The depth
of consistent pixels is averaged with the reprojected neighbour depths (cheap multi-view fusion);
confidence = min(1, consistent views / ``full_views``) for pixels whose NCC passes ``min_ncc``, so
confidence >= 0.5 means agreement with at least one other view when full_views = 2. Pixels that
fail are refilled from consistent ones by an edge-aware fill in inverse depth and get a low,
fixed confidence.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .ops import box_mean, edge_aware_fill
from .views import View


def _t(m: np.ndarray, device: str) -> torch.Tensor:
    return torch.tensor(m, dtype=torch.float32, device=device)


def check_pair(ref: View, src: View, d_ref: torch.Tensor, d_src: torch.Tensor, px: float, rel: float,
               device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(consistent [H, W] bool, depth of the neighbour's point along the reference axis [H, W]).
    The neighbour depth is read bilinearly at the exact projection (all four taps known), as MVSNet."""
    h, w = ref.hw
    hs, ws = src.hw
    sel = torch.nonzero(d_ref.reshape(-1) > 0)[:, 0]                # only pixels with a depth
    d0 = d_ref.reshape(-1)[sel]
    u0 = (sel % w).float() + 0.5
    v0 = torch.div(sel, w, rounding_mode="floor").float() + 0.5
    X = torch.linalg.inv(_t(ref.K, device)) @ torch.stack([u0, v0, torch.ones_like(u0)]) * d0[None]
    rel_m = _t(src.pose @ np.linalg.inv(ref.pose), device)          # src_from_ref
    p = _t(src.K, device) @ (rel_m[:3, :3] @ X + rel_m[:3, 3:4])
    zs = p[2]
    us, vs = p[0] / zs.clamp_min(1e-8), p[1] / zs.clamp_min(1e-8)
    inside = (zs > 1e-6) & (us >= 0) & (us < ws) & (vs >= 0) & (vs < hs)
    grid = torch.stack([2 * us / ws - 1, 2 * vs / hs - 1], -1).reshape(1, 1, -1, 2)
    both = torch.stack([d_src, (d_src > 0).float()])[None]          # [1, 2, Hs, Ws]
    dn, known = F.grid_sample(both, grid, mode="bilinear", align_corners=False)[0, :, 0]
    dn = torch.where(inside & (known > 0.999), dn, torch.zeros_like(dn))  # bilinear, all 4 taps known
    Xn = torch.linalg.inv(_t(src.K, device)) @ torch.stack([us, vs, torch.ones_like(us)]) * dn[None]
    inv_rel = torch.linalg.inv(rel_m)
    q = _t(ref.K, device) @ (inv_rel[:3, :3] @ Xn + inv_rel[:3, 3:4])
    zr = q[2]
    ur, vr = q[0] / zr.clamp_min(1e-8), q[1] / zr.clamp_min(1e-8)
    err = torch.sqrt((ur - u0) ** 2 + (vr - v0) ** 2)
    ok_s = (dn > 0) & (err < px) & ((zr - d0).abs() < rel * d0)
    ok = torch.zeros(h * w, dtype=torch.bool, device=device)
    z_out = torch.zeros(h * w, device=device)
    ok[sel] = ok_s
    z_out[sel] = torch.where(dn > 0, zr, torch.zeros_like(zr))
    return ok.reshape(h, w), z_out.reshape(h, w)


def consistency_confidence(views: list[View], depths: list[torch.Tensor], nccs: list[torch.Tensor],
                           neighbours: list[list[int]], px: float, rel: float, full_views: int,
                           min_ncc: float, fuse: bool, device: str) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Fused depths and confidences [H, W] for all views (before hole filling)."""
    out_d, out_c = [], []
    for i, v in enumerate(views):
        d = depths[i]
        count = torch.zeros_like(d)
        acc = d.clone()
        for j in neighbours[i]:
            ok, zr = check_pair(v, views[j], d, depths[j], px, rel, device)
            count += ok.float()
            acc += torch.where(ok, zr, torch.zeros_like(zr))
        fused = acc / (1 + count) if fuse else d
        conf = (count / max(1, full_views)).clamp(0, 1) * (nccs[i] >= min_ncc).float() * (d > 0).float()
        out_d.append(torch.where(d > 0, fused, d))
        out_c.append(conf)
    return out_d, out_c


def fill_holes(view: View, depth: torch.Tensor, conf: torch.Tensor, fill_conf: float,
               device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace unconfident pixels (conf < 0.5) inside the region of interest (mask, else the image) by
    an edge-aware fill from confident ones, in inverse depth. Returns (depth, confidence)."""
    roi = torch.ones_like(depth, dtype=torch.bool) if view.mask is None else torch.from_numpy(view.mask).to(device)
    known = (conf >= 0.5) & roi
    # seeds need local support: isolated confident specks (wrong but consistent by chance) would spread
    known = known & (box_mean(known[None, None].float(), 2)[0, 0] >= 0.3)
    if not bool(known.any()):
        return depth * roi, conf * roi
    ys, xs = torch.nonzero(roi, as_tuple=True)
    y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1   # work in the ROI box
    img = np.ascontiguousarray(view.image[y0:y1, x0:x1])
    guide = torch.from_numpy(img).to(device=device, dtype=torch.float32).permute(2, 0, 1) / 255.0
    kc, dc = known[y0:y1, x0:x1], depth[y0:y1, x0:x1]
    inv_c = torch.where(kc, 1.0 / dc.clamp_min(1e-8), torch.zeros_like(dc))
    f_inv, f_ok = edge_aware_fill(inv_c, kc, guide, roi[y0:y1, x0:x1] & ~kc)
    filled_inv, filled = torch.zeros_like(depth), torch.zeros_like(known)
    filled_inv[y0:y1, x0:x1], filled[y0:y1, x0:x1] = f_inv, f_ok
    d = torch.where(known, depth, torch.where(filled, 1.0 / filled_inv.clamp_min(1e-8), torch.zeros_like(depth)))
    c = torch.where(known, conf, torch.where(filled, torch.full_like(conf, fill_conf), torch.zeros_like(conf)))
    return d * roi, c * roi

