"""NeuS volume rendering (seed Eq. 2-3) with hierarchical sampling, in the unit frame.

Per ray: near/far from the bounding sphere; a gradient-free coarse pass of ``n_coarse`` stratified
points whose NeuS weights drive ``n_importance`` inverse-CDF samples, plus ``n_extra`` stratified samples
(with gradients) so free space keeps being seen (DESIGN: 2.6x faster per iteration than all-with-grad).
Rendering uses the NeuS discrete opacity alpha_i = max((Phi_s(f_prev) - Phi_s(f_next)) / Phi_s(f_prev), 0)
with section end-point SDFs estimated from f(mid) and the ray-normal cosine (cos annealing).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class SamplingConfig:
    n_coarse: int = 32
    n_importance: int = 16
    n_extra: int = 8
    radius: float = 1.0
    coarse_inv_s_min: float = 64.0


def near_far_sphere(o: torch.Tensor, d: torch.Tensor, radius: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ray-sphere intersection. o, d [N, 3] (d unit) -> near [N], far [N], hit [N] bool."""
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - radius ** 2
    disc = b * b - c
    hit = disc > 0
    sq = torch.sqrt(disc.clamp_min(0))
    near = (-b - sq).clamp_min(0.0)
    far = -b + sq
    far = torch.where(hit, far, near + 1e-3)
    return near, far, hit & (far > near)


def neus_alpha_from_points(sdf: torch.Tensor, inv_s: torch.Tensor | float) -> torch.Tensor:
    """NeuS up-sampling alpha from SDF at sample points (not mid-points). sdf [N, S] -> alpha [N, S-1].

    Cosines come from consecutive SDF differences (clamped <= 0, the entering side) as in NeuS."""
    return _section_alpha(sdf[:, :-1], sdf[:, 1:], inv_s)


def _section_alpha(prev_sdf: torch.Tensor, next_sdf: torch.Tensor, inv_s) -> torch.Tensor:
    prev_cdf = torch.sigmoid(prev_sdf * inv_s)
    next_cdf = torch.sigmoid(next_sdf * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def weights_from_alpha(alpha: torch.Tensor) -> torch.Tensor:
    """alpha [N, S] -> weights [N, S] = alpha_i prod_{j<i} (1 - alpha_j)."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-7], -1), -1)[:, :-1]
    return alpha * trans


def coarse_weights(t: torch.Tensor, sdf: torch.Tensor, inv_s: float) -> torch.Tensor:
    """NeuS ``up_sample`` weights over the S-1 sections of sorted samples t [N, S] with sdf [N, S]."""
    dist = (t[:, 1:] - t[:, :-1]).clamp_min(1e-6)
    mid = 0.5 * (sdf[:, :-1] + sdf[:, 1:])
    cos = (sdf[:, 1:] - sdf[:, :-1]) / dist
    prev_cos = torch.cat([torch.zeros_like(cos[:, :1]), cos[:, :-1]], -1)
    cos = torch.minimum(prev_cos, cos).clamp(-1e3, 0.0)
    prev = mid - cos * dist * 0.5
    nxt = mid + cos * dist * 0.5
    alpha = _section_alpha(prev, nxt, inv_s)
    return weights_from_alpha(alpha)


def sample_pdf(bins: torch.Tensor, weights: torch.Tensor, n: int, gen: torch.Generator | None,
               deterministic: bool = False) -> torch.Tensor:
    """Inverse-CDF samples. bins [N, S+1] edges, weights [N, S] -> [N, n] (no gradient)."""
    w = weights + 1e-5
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    if deterministic:
        u = torch.linspace(0.5 / n, 1 - 0.5 / n, n, dtype=bins.dtype).expand(bins.shape[0], n)
    else:
        u = torch.rand(bins.shape[0], n, generator=gen, dtype=bins.dtype)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True)
    lo = (idx - 1).clamp(0, cdf.shape[1] - 1)
    hi = idx.clamp(0, cdf.shape[1] - 1)
    c0, c1 = cdf.gather(1, lo), cdf.gather(1, hi)
    b0, b1 = bins.gather(1, lo), bins.gather(1, hi)
    den = torch.where(c1 - c0 < 1e-5, torch.ones_like(c0), c1 - c0)
    return b0 + (u - c0) / den * (b1 - b0)


def stratified(near: torch.Tensor, far: torch.Tensor, n: int, gen: torch.Generator | None,
               deterministic: bool) -> torch.Tensor:
    """[N] near/far -> [N, n] stratified t (cell centres when deterministic)."""
    k = torch.arange(n, dtype=near.dtype)
    j = torch.full((near.shape[0], n), 0.5, dtype=near.dtype) if deterministic else \
        torch.rand(near.shape[0], n, generator=gen, dtype=near.dtype)
    return near[:, None] + (far - near)[:, None] * (k + j) / n


def render_rays(net, fused: torch.Tensor | None, o: torch.Tensor, d: torch.Tensor, cfg: SamplingConfig,
                gen: torch.Generator | None, cos_anneal: float = 1.0, deterministic: bool = False,
                need_graph: bool = True, extra_points: torch.Tensor | None = None) -> dict:
    """Render rays o, d [N, 3] (unit frame, d unit length).

    Returns colour [N, 3] in (0, 1), opacity [N], depth_t [N] (ray distance, opacity-normalised),
    normal [N, 3] (weighted, unit frame), grad [M, 3] (SDF gradients at all sampled points, then at
    ``extra_points`` [K, 3] if given: for the Eikonal term), inside [M] (points inside the sphere),
    weights [N, S], t [N, S] (mid-points), inv_s.
    """
    n = o.shape[0]
    near, far, hit = near_far_sphere(o, d, cfg.radius)
    inv_s = net.inv_s()
    # 1) coarse, gradient-free
    with torch.no_grad():
        tc = stratified(near, far, cfg.n_coarse, gen, deterministic)
        pc = o[:, None] + d[:, None] * tc[..., None]
        sdf_c = net.sdf_only(fused.detach() if fused is not None else None, pc.reshape(-1, 3)).float().reshape(n, -1)
        wc = coarse_weights(tc, sdf_c, max(float(inv_s), cfg.coarse_inv_s_min))
        mids = 0.5 * (tc[:, 1:] + tc[:, :-1])
        bins = torch.cat([near[:, None], mids, far[:, None]], -1)                   # [N, S+1]
        wbins = torch.cat([wc[:, :1] * 0.5, 0.5 * (wc[:, 1:] + wc[:, :-1]), wc[:, -1:] * 0.5], -1)
        ti = sample_pdf(bins, wbins, cfg.n_importance, gen, deterministic)
        te = stratified(near, far, cfg.n_extra, gen, deterministic) if cfg.n_extra else ti[:, :0]
        t, _ = torch.sort(torch.cat([ti, te], -1), -1)
        dists = torch.cat([t[:, 1:] - t[:, :-1], (far - t[:, -1])[:, None].clamp_min(1e-4)], -1)
        tm = t + 0.5 * dists                                                          # mid-points
    # 2) fine, with gradients
    pts = (o[:, None] + d[:, None] * tm[..., None]).reshape(-1, 3)
    if extra_points is not None:
        pts_all = torch.cat([pts, extra_points], 0)
    else:
        pts_all = pts
    with torch.enable_grad():
        pts_all = pts_all.detach().requires_grad_(True)
        out = net.sdf_and_feature(fused, pts_all).float()  # fp32 for the sigmoid differences
        sdf_all = out[:, 0]
        grad_all = torch.autograd.grad(sdf_all, pts_all, torch.ones_like(sdf_all), create_graph=need_graph)[0].float()
    m = pts.shape[0]
    sdf = sdf_all[:m].reshape(n, -1)
    grad = grad_all[:m]
    feat = out[:m, 1:]
    dirs = d[:, None].expand(n, tm.shape[1], 3).reshape(-1, 3)
    normal = F.normalize(grad, dim=-1)
    rgb = net.color(pts_all[:m], dirs, normal, feat).float().reshape(n, -1, 3)
    true_cos = (dirs * grad).sum(-1).reshape(n, -1)
    iter_cos = -(F.relu(-true_cos * 0.5 + 0.5) * (1.0 - cos_anneal) + F.relu(-true_cos) * cos_anneal)
    prev = sdf - iter_cos * dists * 0.5
    nxt = sdf + iter_cos * dists * 0.5
    alpha = _section_alpha(prev, nxt, inv_s)
    alpha = alpha * hit[:, None]
    w = weights_from_alpha(alpha)
    opacity = w.sum(-1)
    bg = torch.sigmoid(net.bg_color)
    color = (w[..., None] * rgb).sum(1) + (1.0 - opacity)[:, None] * bg
    depth_t = (w * tm).sum(-1) / opacity.clamp_min(1e-4)
    nrm = (w[..., None] * normal.reshape(n, -1, 3)).sum(1)
    inside = torch.cat([(pts.norm(dim=-1) < cfg.radius),
                        torch.ones(grad_all.shape[0] - m, dtype=torch.bool)]) if extra_points is not None \
        else pts.norm(dim=-1) < cfg.radius
    return {"color": color, "opacity": opacity, "depth_t": depth_t, "normal": nrm, "grad": grad_all,
            "inside": inside, "weights": w, "t": tm, "inv_s": inv_s, "hit": hit, "sdf": sdf}


def render_image(net, o: torch.Tensor, d: torch.Tensor, cfg: SamplingConfig, chunk: int = 4096) -> dict:
    """Deterministic full render in chunks (no parameter gradients). o, d [N, 3] -> colour, depth_t,
    opacity, normal as numpy-ready tensors."""
    outs = {"color": [], "depth_t": [], "opacity": [], "normal": []}
    with torch.no_grad():
        fused = net.fused_planes()
    for i in range(0, o.shape[0], chunk):
        r = render_rays(net, fused, o[i:i + chunk], d[i:i + chunk], cfg, None, 1.0, deterministic=True,
                        need_graph=False)
        for k in outs:
            outs[k].append(r[k].detach())
    return {k: torch.cat(v, 0) for k, v in outs.items()}
