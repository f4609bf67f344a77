"""Loss terms (the wavelet-SDF paper's Eq. 9-12) and the SparseNeuS patch loss (local-plane homography + NCC).

All inputs in the unit frame. Colours in [0, 1]. ``no_ce`` swaps the cross-entropy colour/mask terms
for L1 (the NeuS colour loss) so the row measures the loss form, not the absence of photometry.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


def color_bce(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 10 on colours: BCE(pred [N, 3] in (0,1), target [N, 3] in [0,1]) minus its minimum
    (the target's entropy), so a perfect fit reads 0."""
    p = pred.clamp(1e-4, 1 - 1e-4)
    t = target.clamp(0.0, 1.0)
    bce = -(t * torch.log(p) + (1 - t) * torch.log(1 - p))
    tc = t.clamp(1e-4, 1 - 1e-4)
    ent = -(tc * torch.log(tc) + (1 - tc) * torch.log(1 - tc))
    return (bce - ent).mean()


def color_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (pred - target).abs().mean()


def eikonal(grad: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 11: mean (||grad f|| - 1)^2 over points [M, 3] (``valid`` [M] bool selects)."""
    e = (grad.norm(dim=-1) - 1.0) ** 2
    if valid is not None:
        e = e[valid]
    return e.mean() if e.numel() else grad.sum() * 0


def depth_mse(pred_z: torch.Tensor, prior_z: torch.Tensor, conf: torch.Tensor, robust_rel: float = 0.0) -> torch.Tensor:
    """Eq. 12 weighted by confidence: sum c rho(z - z_prior) / sum c over rays with prior_z > 0, where rho
    is the square (``robust_rel`` 0) or the Cauchy loss d^2 log(1 + (e / d)^2) of scale d = robust_rel z_prior:
    the square below d, and a pull on the surface that fades as 1 / e beyond it. [N] z-depths, unit frame."""
    w = conf * (prior_z > 0)
    e2 = (pred_z - prior_z) ** 2
    if robust_rel > 0:
        d2 = (robust_rel * prior_z).square().clamp_min(1e-12)
        e2 = d2 * torch.log1p(e2 / d2)
    return (w * e2).sum() / w.sum().clamp_min(1e-6)


def mask_bce(opacity: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """BCE between rendered opacity [N] and the foreground mask [N] in {0, 1}."""
    return F.binary_cross_entropy(opacity.clamp(1e-3, 1 - 1e-3), mask)


def mask_l1(opacity: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (opacity - mask).abs().mean()


# -- SparseNeuS patch loss ------------------------------------------------------------------------
@dataclass
class PatchViews:
    """What the patch loss reads: gray images [H, W] per view and each training view's sources."""
    grays: list[torch.Tensor]
    sources: dict[int, list[int]]

    @staticmethod
    def build(data, n_sources: int = 4) -> "PatchViews":
        """Gray images of every view; per training view the ``n_sources`` nearest other training views
        by camera-centre distance."""
        gray = data.rgb @ torch.tensor([0.299, 0.587, 0.114])
        grays = [gray[data.offsets[v]:data.offsets[v + 1]].reshape(data.sizes[v]) for v in range(len(data.ids))]
        c = -(data.cam[:, :3, :3].transpose(1, 2) @ data.cam[:, :3, 3:])[..., 0]
        tv = data.train_views
        src = {v: sorted((u for u in tv if u != v), key=lambda u: float((c[v] - c[u]).norm()))[:n_sources]
               for v in tv}
        return PatchViews(grays, src)


def patch_term(depth_t: torch.Tensor, normal: torch.Tensor, idx: torch.Tensor, o: torch.Tensor, d: torch.Tensor,
               data, views: PatchViews, k: int, max_rays: int = 64) -> torch.Tensor:
    """SparseNeuS patch NCC on the first ``max_rays`` rays, grouped by reference view.

    depth_t [B] rendered ray distances, normal [B, 3], idx [B] pixel indices, o, d [B, 3] rays."""
    b = min(max_rays, idx.shape[0])
    q = o[:b] + d[:b] * depth_t[:b, None]
    n = normal[:b]
    ref_views = data.view[idx[:b]].to(q.device)
    total, count = q.new_zeros(()), 0
    for v in torch.unique(ref_views).tolist():
        m = ref_views == v
        srcs = views.sources.get(v) or []
        if not srcs or any(data.sizes[s] != data.sizes[v] for s in srcs):
            continue
        vs = [v] + srcs
        gs = torch.stack([views.grays[s] for s in vs], 0).to(q.device)
        total = total + patch_ncc_loss(data.uv[idx[:b]].to(q.device)[m], q[m], n[m], 0, list(range(1, len(vs))), gs,
                                       data.K[vs].to(q.device), data.cam[vs].to(q.device), k) * int(m.sum())
        count += int(m.sum())
    return total / max(count, 1)


def plane_homography(K_ref: torch.Tensor, K_src: torch.Tensor, cam_ref: torch.Tensor, cam_src: torch.Tensor,
                     q: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Homography ref pixels -> src pixels induced by the plane through q with normal n.

    K_* [3, 3]; cam_* [4, 4] cam_from_unit; q, n [B, 3] unit frame -> H [B, 3, 3].
    SparseNeuS Eq. 1: H = K (R_i + t_i n^T R_r^T / (n^T (q + R_r^T t_r))) K^-1 with (R_i, t_i) the
    pose of the source relative to the reference (R_i = R_s R_r^T, t_i = t_s - R_i t_r). Derivation:
    X = R_r^T (X_r - t_r) on the plane n^T X = n^T q  <=>  n^T R_r^T X_r / (n^T (q + R_r^T t_r)) = 1.
    """
    Rr, tr = cam_ref[:3, :3], cam_ref[:3, 3]
    Rs, ts = cam_src[:3, :3], cam_src[:3, 3]
    Ri = Rs @ Rr.T
    ti = ts - Ri @ tr
    nr = n @ Rr.T                                     # [B, 3] = (R_r n)^T = n^T R_r^T
    den = (n * (q + (Rr.T @ tr)[None])).sum(-1)        # [B]
    den = torch.where(den.abs() < 1e-6, torch.full_like(den, 1e-6), den)
    M = Ri[None] + ti[None, :, None] * nr[:, None, :] / den[:, None, None]
    return K_src[None] @ M @ torch.linalg.inv(K_ref)[None]


def patch_offsets(k: int, step: float = 1.0) -> torch.Tensor:
    """[k*k, 2] pixel offsets of a k x k patch centred at 0."""
    r = (torch.arange(k, dtype=torch.float32) - (k - 1) / 2) * step
    v, u = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], -1)


def sample_gray(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of a gray image [H, W] at pixel coords uv [..., 2] (centres at +0.5) -> [...]."""
    h, w = img.shape
    g = torch.stack([uv[..., 0] / w * 2 - 1, uv[..., 1] / h * 2 - 1], -1)
    out = F.grid_sample(img[None, None], g.reshape(1, 1, -1, 2), mode="bilinear", padding_mode="zeros",
                        align_corners=False)
    return out.reshape(uv.shape[:-1])


MIN_PATCH_VAR = 1e-5   # per-pixel grey variance below which a reference patch is textureless (8-bit noise ~1e-6)


def ncc(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    """Normalised cross-correlation of patches a, b [..., P] -> [...] in [-1, 1]. ``eps`` only guards
    the division: a larger one (1e-4 here before) halves the score of low-contrast patches."""
    a = a - a.mean(-1, keepdim=True)
    b = b - b.mean(-1, keepdim=True)
    return (a * b).sum(-1) / torch.sqrt((a * a).sum(-1) * (b * b).sum(-1) + eps)


def patch_ncc_loss(uv_ref: torch.Tensor, q: torch.Tensor, n: torch.Tensor, ref: int, srcs: list[int],
                   grays: torch.Tensor, Ks: torch.Tensor, cams: torch.Tensor, k: int = 5, top: int = 2) -> torch.Tensor:
    """Patch loss for rays of one reference view: 1 - mean of the best ``top`` NCCs over source views.

    uv_ref [B, 2] pixel centres in the ref view; q [B, 3] rendered surface points; n [B, 3] normals;
    grays [V, H, W] gray images in [0, 1]; Ks [V, 3, 3]; cams [V, 4, 4] cam_from_unit.
    Gradients reach q and n through the homographies (SparseNeuS / Geo-NeuS style).
    """
    off = patch_offsets(k).to(uv_ref)
    pr = uv_ref[:, None] + off[None]                                                  # [B, P, 2]
    ref_patch = sample_gray(grays[ref], pr)
    hom = torch.cat([pr, torch.ones_like(pr[..., :1])], -1)                           # [B, P, 3]
    scores = []
    for s in srcs:
        H = plane_homography(Ks[ref], Ks[s], cams[ref], cams[s], q, F.normalize(n, dim=-1))
        ps = hom @ H.transpose(1, 2)
        z = ps[..., 2:].clamp_min(1e-6)
        uv = ps[..., :2] / z
        hgt, wid = grays.shape[1:]
        inb = ((uv[..., 0] > 0) & (uv[..., 0] < wid) & (uv[..., 1] > 0) & (uv[..., 1] < hgt)).all(-1)
        sc = ncc(ref_patch, sample_gray(grays[s], uv))
        scores.append(torch.where(inb, sc, torch.full_like(sc, -1.0)))
    sc = torch.stack(scores, -1)                                                       # [B, S]
    best = sc.topk(min(top, sc.shape[1]), -1).values
    textured = ref_patch.var(-1) > MIN_PATCH_VAR                                       # NCC is noise elsewhere
    if not bool(textured.any()):
        return sc.new_zeros(())
    return (1.0 - best[textured]).mean()
