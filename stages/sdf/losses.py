"""Loss terms (the wavelet-SDF paper's Eq. 9-12) and the SparseNeuS patch loss (local-plane homography + NCC).

All inputs in the unit frame. Colours in [0, 1]. ``no_ce`` swaps the cross-entropy colour/mask terms
for L1 (the NeuS colour loss) so the row measures the loss form, not the absence of photometry.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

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


def laplacian(sdf: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, h: float) -> torch.Tensor:
    """Central-difference Laplacian of f at points x [K, 3] (unit frame), taps h apart on each axis ->
    [K] (1 / unit length): 6 f-evaluations around each point plus f(x)."""
    E = torch.eye(3, dtype=x.dtype, device=x.device) * h
    taps = torch.cat([x[:, None], x[:, None] + E, x[:, None] - E], 1)          # [K, 7, 3]
    f = sdf(taps.reshape(-1, 3)).reshape(x.shape[0], 7)
    f = f.float() if f.dtype in (torch.bfloat16, torch.float16) else f        # differences need fp32 at least
    return (f[:, 1:].sum(1) - 6.0 * f[:, 0]) / (h * h)


def curvature(lap: torch.Tensor) -> torch.Tensor:
    """Neuralangelo's curvature loss: mean |Laplacian f| over the points [K]."""
    return lap.abs().mean() if lap.numel() else lap.sum() * 0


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
MIN_PATCH_VAR = 1e-5   # per-pixel grey variance below which a reference patch is textureless (8-bit noise ~1e-6)


@dataclass
class PatchViews:
    """What the patch loss reads: the grey images of every view, flat in ``RayData``'s pixel order, and each
    training view's source views."""
    gray: torch.Tensor       # [P] grey values of every pixel, view after view (RayData.offsets)
    offsets: torch.Tensor    # [V] first pixel of each view in ``gray``
    hw: torch.Tensor         # [V, 2] (H, W) of each view
    sources: torch.Tensor    # [V, S] the source views of each training view (row of a non-training view: unused)
    usable: torch.Tensor     # [V] bool: a training view whose sources all have its size

    @staticmethod
    def build(data, n_sources: int = 4) -> "PatchViews":
        """Grey images of every view; per training view the ``n_sources`` nearest other training views
        by camera-centre distance."""
        gray = data.rgb @ torch.tensor([0.299, 0.587, 0.114])
        c = -(data.cam[:, :3, :3].transpose(1, 2) @ data.cam[:, :3, 3:])[..., 0]
        tv, n = list(data.train_views), len(data.ids)
        s = min(n_sources, len(tv) - 1)
        sources = torch.zeros(n, max(s, 1), dtype=torch.long)
        usable = torch.zeros(n, dtype=torch.bool)
        for v in tv:
            src = sorted((u for u in tv if u != v), key=lambda u: float((c[v] - c[u]).norm()))[:s]
            if src:
                sources[v] = torch.tensor(src)
                usable[v] = all(data.sizes[u] == data.sizes[v] for u in src)
        return PatchViews(gray, torch.tensor(data.offsets[:-1]), torch.tensor(data.sizes), sources, usable)

    def to(self, dev: torch.device) -> "PatchViews":
        return PatchViews(*(t.to(dev) for t in (self.gray, self.offsets, self.hw, self.sources, self.usable)))

    def sample(self, view: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """Bilinear grey values of views ``view`` [...] at pixel coordinates uv [..., 2] (centres at +0.5;
        zero outside the image, as grid_sample's zero padding) -> [...], differentiable in uv."""
        hw = self.hw[view]
        x, y = uv[..., 0] - 0.5, uv[..., 1] - 0.5
        x0, y0 = torch.floor(x.detach()), torch.floor(y.detach())
        fx, fy = x - x0, y - y0
        out = uv.new_zeros(uv.shape[:-1])
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                xi, yi = (x0 + dx).long(), (y0 + dy).long()
                inside = (xi >= 0) & (xi < hw[..., 1]) & (yi >= 0) & (yi < hw[..., 0])
                flat = self.offsets[view] + yi.clamp_min(0) * hw[..., 1] + xi.clamp_min(0)
                out = out + wx * wy * torch.where(inside, self.gray[flat.clamp(0, self.gray.numel() - 1)], 0.0)
        return out


def patch_term(depth_t: torch.Tensor, normal: torch.Tensor, idx: torch.Tensor, o: torch.Tensor, d: torch.Tensor,
               data, views: PatchViews, k: int, max_rays: int = 64, top: int = 2) -> torch.Tensor:
    """SparseNeuS patch NCC on the first ``max_rays`` rays: per ray 1 - the mean of its best ``top`` NCCs over
    its reference view's sources, averaged over the textured rays of each reference view, the views weighted
    by their rays. All rays at once: the reference views' homographies are one batch.

    depth_t [B] rendered ray distances, normal [B, 3], idx [B] pixel indices, o, d [B, 3] rays (unit frame).
    Gradients reach the surface points and normals through the homographies (SparseNeuS / Geo-NeuS style)."""
    b, dev = min(max_rays, idx.shape[0]), depth_t.device
    ref = data.view[idx[:b].cpu()].to(dev)
    keep = views.usable[ref].nonzero().squeeze(1)
    if keep.numel() == 0:
        return depth_t.sum() * 0.0
    ref, pix = ref[keep], idx[:b].cpu()[keep.cpu()]
    src = views.sources[ref]                                                             # [B, S]
    q = (o[:b] + d[:b] * depth_t[:b, None])[keep]
    n = F.normalize(normal[:b][keep], dim=-1)
    pr = data.uv[pix].to(dev)[:, None] + patch_offsets(k).to(dev)[None]                  # [B, P, 2]
    ref_patch = views.sample(ref[:, None].expand(-1, pr.shape[1]), pr)                   # [B, P]
    K, cam = data.K.to(dev), data.cam.to(dev)
    H = plane_homography(K[ref][:, None], K[src], cam[ref][:, None], cam[src], q[:, None], n[:, None])  # [B, S, 3, 3]
    hom = torch.cat([pr, torch.ones_like(pr[..., :1])], -1)                              # [B, P, 3]
    ps = hom[:, None] @ H.transpose(-1, -2)                                              # [B, S, P, 3]
    uv = ps[..., :2] / ps[..., 2:].clamp_min(1e-6)
    hw = views.hw[src][:, :, None]                                                       # [B, S, 1, 2]
    inb = ((uv[..., 0] > 0) & (uv[..., 0] < hw[..., 1]) & (uv[..., 1] > 0) & (uv[..., 1] < hw[..., 0])).all(-1)
    sc = ncc(ref_patch[:, None], views.sample(src[..., None].expand(-1, -1, pr.shape[1]), uv))
    sc = torch.where(inb, sc, torch.full_like(sc, -1.0))                                 # [B, S]
    per_ray = (1.0 - sc.topk(min(top, sc.shape[1]), -1).values).mean(-1)                 # [B]
    textured = ref_patch.var(-1) > MIN_PATCH_VAR                                         # NCC is noise elsewhere
    nv = len(data.ids)
    loss_sum = per_ray.new_zeros(nv).index_add(0, ref, torch.where(textured, per_ray, 0.0))
    n_textured = per_ray.new_zeros(nv).index_add(0, ref, textured.float())
    n_rays = per_ray.new_zeros(nv).index_add(0, ref, torch.ones_like(per_ray))
    view_loss = torch.where(n_textured > 0, loss_sum / n_textured.clamp_min(1.0), 0.0)
    return (view_loss * n_rays).sum() / n_rays.sum()


def plane_homography(K_ref: torch.Tensor, K_src: torch.Tensor, cam_ref: torch.Tensor, cam_src: torch.Tensor,
                     q: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Homography ref pixels -> src pixels induced by the plane through q with normal n; every argument
    broadcasts over its leading dimensions.

    K_* [..., 3, 3]; cam_* [..., 4, 4] cam_from_unit; q, n [..., 3] unit frame -> H [..., 3, 3].
    SparseNeuS Eq. 1: H = K (R_i + t_i n^T R_r^T / (n^T (q + R_r^T t_r))) K^-1 with (R_i, t_i) the
    pose of the source relative to the reference (R_i = R_s R_r^T, t_i = t_s - R_i t_r). Derivation:
    X = R_r^T (X_r - t_r) on the plane n^T X = n^T q  <=>  n^T R_r^T X_r / (n^T (q + R_r^T t_r)) = 1.
    """
    Rr, tr = cam_ref[..., :3, :3], cam_ref[..., :3, 3]
    Rs, ts = cam_src[..., :3, :3], cam_src[..., :3, 3]
    Ri = Rs @ Rr.transpose(-1, -2)
    ti = ts - (Ri @ tr[..., None])[..., 0]
    nr = (Rr @ n[..., None])[..., 0]                                      # (R_r n)^T = n^T R_r^T
    den = (n * (q + (Rr.transpose(-1, -2) @ tr[..., None])[..., 0])).sum(-1)
    den = torch.where(den.abs() < 1e-6, torch.full_like(den, 1e-6), den)
    M = Ri + ti[..., :, None] * nr[..., None, :] / den[..., None, None]
    return K_src @ M @ torch.linalg.inv(K_ref)


def patch_offsets(k: int, step: float = 1.0) -> torch.Tensor:
    """[k*k, 2] pixel offsets of a k x k patch centred at 0."""
    r = (torch.arange(k, dtype=torch.float32) - (k - 1) / 2) * step
    v, u = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], -1)


def ncc(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    """Normalised cross-correlation of patches a, b [..., P] (broadcast) -> [...] in [-1, 1]. ``eps`` only
    guards the division: a larger one (1e-4 here before) halves the score of low-contrast patches."""
    a = a - a.mean(-1, keepdim=True)
    b = b - b.mean(-1, keepdim=True)
    return (a * b).sum(-1) / torch.sqrt((a * a).sum(-1) * (b * b).sum(-1) + eps)
