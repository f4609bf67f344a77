"""NeuS volume rendering (the wavelet-SDF paper's Eq. 2-3) with surface-focused sampling, unit frame.

Per ray: near/far from the bounding sphere. ``n_coarse`` gradient-free samples are drawn by
inverse CDF over the ray's passage through the occupied cells of an ``OccupancyGrid`` (cells whose
|SDF| is small, refreshed from the SDF during training, as Instant-NGP's and nerfacc's grids are),
plus a little uniform mass, so they land in the surface band instead of empty space. Their NeuS
weights drive ``n_importance`` inverse-CDF samples, and ``n_extra`` stratified samples keep free
space seen; those two sets carry gradients. Rendering uses the NeuS discrete opacity
alpha_i = max((Phi_s(f_prev) - Phi_s(f_next)) / Phi_s(f_prev), 0) with section end-point SDFs from
f(mid) and the ray-normal cosine (cos annealing).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .background import render_background, start_distance
from .params import Params
from .rays import near_far_sphere

RADIUS = 1.0                     # the bounding sphere of the unit frame
COARSE_INV_S_MIN = 64.0          # the coarse pass never sees a sharper density than this


@dataclass
class RenderOut:
    """What ``render_rays`` returns for N rays of S samples each (M = N S + extra points)."""
    color: torch.Tensor          # [N, 3] in (0, 1), background composited
    opacity: torch.Tensor        # [N]
    depth_t: torch.Tensor        # [N] ray distance, opacity-normalised
    depth_full: torch.Tensor     # [N] ray distance of the composite: sum w t + (1 - opacity) x sphere exit
    normal: torch.Tensor         # [N, 3] weighted, unit frame (not normalised)
    grad: torch.Tensor           # [N S, 3] SDF gradients at the samples (detached unless Params.normal_grad)
    eik_grad: torch.Tensor       # [K, 3] SDF gradients (second-order graph) at the Eikonal points
    eik_inside: torch.Tensor     # [K] bool: Eikonal point inside the bounding sphere
    weights: torch.Tensor        # [N, S]
    t: torch.Tensor              # [N, S] sample mid-points
    sdf: torch.Tensor            # [N, S]
    inv_s: torch.Tensor          # [] NeuS sharpness
    hit: torch.Tensor            # [N] bool: the ray meets the sphere
    opacity_geo: torch.Tensor    # [N] the opacity with s held (``Params.s_from: color``; else ``opacity``)
    depth_t_geo: torch.Tensor    # [N] depth_t with s held (else ``depth_t``)
    depth_full_geo: torch.Tensor  # [N] depth_full with s held (else ``depth_full``)


class OccupancyGrid:
    """A [G, G, G] bool grid over [-1, 1]^3 ([z, y, x], cell centres at -1 + (i + 0.5) 2/G): cells where
    the surface may be. ``refresh`` marks cells whose |SDF| at the centre is below ``band`` plus half
    the cell diagonal (a surface through the cell can be that far from its centre)."""

    def __init__(self, res: int):
        self.res = res
        self.occ = torch.ones(res, res, res, dtype=torch.bool)

    def centres(self) -> torch.Tensor:
        c = (torch.arange(self.res, dtype=torch.float32) + 0.5) * (2.0 / self.res) - 1.0
        zz, yy, xx = torch.meshgrid(c, c, c, indexing="ij")
        return torch.stack([xx, yy, zz], -1).reshape(-1, 3)

    @torch.no_grad()
    def refresh(self, sdf_fn, band: float, gen: torch.Generator | None = None, chunk: int = 1 << 17,
                recheck: float = 1 / 16) -> float:
        """Re-mark from sdf_fn(x [N, 3]) -> [N]; returns the occupied share. Only cells within two of an
        occupied cell, and a random ``recheck`` share of the others, are evaluated (all of them while
        the grid is still all occupied, as it starts)."""
        x = self.centres()
        occ = self.occ
        if bool(occ.all()):
            cand = torch.ones_like(occ)
        else:
            near = F.max_pool3d(occ[None, None].float(), 5, stride=1, padding=2)[0, 0] > 0
            cand = near | (torch.rand(occ.shape, generator=gen) < recheck)
        idx = torch.nonzero(cand.reshape(-1)).squeeze(1)
        f = torch.cat([sdf_fn(x[idx[i:i + chunk]]).float() for i in range(0, idx.numel(), chunk)])
        half_diag = 3 ** 0.5 / self.res
        hit = (f.abs() < band + half_diag) & (x[idx].norm(dim=-1) < RADIUS + half_diag)
        new = torch.zeros(occ.numel(), dtype=torch.bool)
        new[idx[hit]] = True
        self.occ = new.reshape(occ.shape)
        self.evaluated = int(idx.numel())
        return float(self.occ.float().mean())

    def query(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., 3] -> bool [...] (outside the cube: False)."""
        i = torch.floor((x + 1.0) * (0.5 * self.res)).long()
        ok = ((i >= 0) & (i < self.res)).all(-1)
        i = i.clamp(0, self.res - 1)
        return self.occ[i[..., 2], i[..., 1], i[..., 0]] & ok


def _section_alpha(prev_sdf: torch.Tensor, next_sdf: torch.Tensor, inv_s) -> torch.Tensor:
    prev_cdf = torch.sigmoid(prev_sdf * inv_s)
    next_cdf = torch.sigmoid(next_sdf * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def weights_from_alpha(alpha: torch.Tensor) -> torch.Tensor:
    """alpha [N, S] -> weights [N, S] = alpha_i prod_{j<i} (1 - alpha_j)."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-7], -1), -1)[:, :-1]
    return alpha * trans


def _composite_depths(w: torch.Tensor, tm: torch.Tensor, far: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights w [N, S] at mid-points tm [N, S] -> opacity [N], depth_t [N] (the SDF's mean depth) and
    depth_full [N] (what is not the SDF's lies at the sphere's exit ``far``)."""
    opacity = w.sum(-1)
    wt = (w * tm).sum(-1)
    return opacity, wt / opacity.clamp_min(1e-4), wt + (1.0 - opacity) * far


def coarse_weights(t: torch.Tensor, sdf: torch.Tensor, inv_s: float) -> torch.Tensor:
    """NeuS ``up_sample`` weights over the S-1 sections of sorted samples t [N, S] with sdf [N, S]."""
    dist = (t[:, 1:] - t[:, :-1]).clamp_min(1e-6)
    mid = 0.5 * (sdf[:, :-1] + sdf[:, 1:])
    cos = (sdf[:, 1:] - sdf[:, :-1]) / dist
    prev_cos = torch.cat([torch.zeros_like(cos[:, :1]), cos[:, :-1]], -1)
    cos = torch.minimum(prev_cos, cos).clamp(-1e3, 0.0)
    prev = mid - cos * dist * 0.5
    nxt = mid + cos * dist * 0.5
    return weights_from_alpha(_section_alpha(prev, nxt, inv_s))


def sample_pdf(bins: torch.Tensor, weights: torch.Tensor, n: int, gen: torch.Generator | None,
               deterministic: bool = False) -> torch.Tensor:
    """Inverse-CDF samples. bins [N, S+1] edges, weights [N, S] -> [N, n] sorted (no gradient)."""
    w = weights + 1e-5
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    if deterministic:
        u = torch.linspace(0.5 / n, 1 - 0.5 / n, n, dtype=bins.dtype).expand(bins.shape[0], n)
    else:   # stratified: one uniform draw per CDF stratum
        u = (torch.arange(n, dtype=bins.dtype) + torch.rand(bins.shape[0], n, generator=gen, dtype=bins.dtype)) / n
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


def coarse_samples(o: torch.Tensor, d: torch.Tensor, near: torch.Tensor, far: torch.Tensor, n: int,
                   occ: OccupancyGrid | None, gen: torch.Generator | None, deterministic: bool,
                   march: int = 192) -> torch.Tensor:
    """[N, n] sorted gradient-free sample distances: inverse CDF over ``march`` equal bins weighted by
    occupancy (+1% uniform), or stratified over [near, far] without a grid."""
    if occ is None:
        return stratified(near, far, n, gen, deterministic)
    edges = near[:, None] + (far - near)[:, None] * torch.linspace(0, 1, march + 1, dtype=near.dtype)
    mids = 0.5 * (edges[:, 1:] + edges[:, :-1])
    w = occ.query(o[:, None] + d[:, None] * mids[..., None]).float()
    w = w + 0.01 * w.sum(-1, keepdim=True).clamp_min(1.0) / march
    return sample_pdf(edges, w, n, gen, deterministic)


def render_rays(net, fused: torch.Tensor | None, o: torch.Tensor, d: torch.Tensor, p: Params,
                gen: torch.Generator | None, cos_anneal: float = 1.0, deterministic: bool = False,
                need_graph: bool = True, extra_points: torch.Tensor | None = None,
                occ: OccupancyGrid | None = None, bf16: bool = False, geometry_grad: bool = True) -> RenderOut:
    """Render rays o, d [N, 3] (unit frame, d unit length); ``extra_points`` [K, 3] get SDF gradients
    too (for the Eikonal term). ``bf16``: the network runs under CPU/CUDA bfloat16 autocast.
    ``geometry_grad`` False: the SDF, its feature, the normals and s are constants of the graph (the
    colour refinement: only the colour head, appearance planes and background get gradients)."""
    n = o.shape[0]
    near, far, hit = near_far_sphere(o, d, RADIUS)
    inv_s = net.inv_s() if geometry_grad else net.inv_s().detach()
    amp = torch.autocast(o.device.type, dtype=torch.bfloat16, enabled=bf16)
    with torch.no_grad():   # 1) coarse, gradient-free
        tc = coarse_samples(o, d, near, far, p.n_coarse, occ, gen, deterministic)
        pc = o[:, None] + d[:, None] * tc[..., None]
        with amp:
            sdf_c = net.sdf_only(fused.detach() if fused is not None else None, pc.reshape(-1, 3))
        wc = coarse_weights(tc, sdf_c.float().reshape(n, -1), max(float(inv_s), COARSE_INV_S_MIN))
        mids = 0.5 * (tc[:, 1:] + tc[:, :-1])
        bins = torch.cat([near[:, None], mids, far[:, None]], -1)                   # [N, S+1]
        wbins = torch.cat([wc[:, :1] * 0.5, 0.5 * (wc[:, 1:] + wc[:, :-1]), wc[:, -1:] * 0.5], -1)
        ti = sample_pdf(bins, wbins, p.n_importance, gen, deterministic)
        te = stratified(near, far, p.n_extra, gen, deterministic) if p.n_extra else ti[:, :0]
        t, _ = torch.sort(torch.cat([ti, te], -1), -1)
        dists = torch.cat([t[:, 1:] - t[:, :-1], (far - t[:, -1])[:, None].clamp_min(1e-4)], -1)
        tm = t + 0.5 * dists                                                          # mid-points
    # 2) fine, with gradients
    pts = (o[:, None] + d[:, None] * tm[..., None]).reshape(-1, 3)
    second = need_graph and p.normal_grad
    with torch.enable_grad():
        x = pts.detach().requires_grad_(True)
        with amp:
            out = net.sdf_and_feature(fused, x)
        out = out.float()                                     # fp32 for the sigmoid differences
        sdf_flat = out[:, 0]
        grad = torch.autograd.grad(sdf_flat, x, torch.ones_like(sdf_flat), create_graph=second,
                                   retain_graph=need_graph)[0].float()
        eik_grad, eik_inside = eikonal_gradients(net, fused, pts, grad if second else None, extra_points, gen,
                                                 need_graph, amp)
    if not second:
        grad = grad.detach()
    if not geometry_grad:
        out = out.detach()
        sdf_flat = out[:, 0]
    sdf = sdf_flat.reshape(n, -1)
    dirs = d[:, None].expand(n, tm.shape[1], 3).reshape(-1, 3)
    normal = F.normalize(grad, dim=-1)
    with amp:
        rgb = net.radiance(pts, dirs, normal, out[:, 1:])
    rgb = rgb.float().reshape(n, -1, 3)
    true_cos = (dirs * grad).sum(-1).reshape(n, -1)
    iter_cos = -(F.relu(-true_cos * 0.5 + 0.5) * (1.0 - cos_anneal) + F.relu(-true_cos) * cos_anneal)
    prev_sdf, next_sdf = sdf - iter_cos * dists * 0.5, sdf + iter_cos * dists * 0.5
    w = weights_from_alpha(_section_alpha(prev_sdf, next_sdf, inv_s) * hit[:, None])
    opacity, depth_t, depth_full = _composite_depths(w, tm, far)
    const = torch.sigmoid(net.bg_color)
    if net.background is not None:   # the NeRF beyond the sphere, behind the SDF
        with amp:
            bg = render_background(net.background, o, d, start_distance(o, d, far, hit), p.bg_samples, const,
                                   gen, deterministic)
    else:
        bg = const.expand(n, 3)
    color = (w[..., None] * rgb).sum(1) + (1.0 - opacity)[:, None] * bg.float()
    nrm = (w[..., None] * normal.reshape(n, -1, 3)).sum(1)
    opacity_geo, depth_t_geo, depth_full_geo = opacity, depth_t, depth_full
    if p.s_from == "color" and torch.is_grad_enabled():   # the same weights, s a constant in their graph
        w_geo = weights_from_alpha(_section_alpha(prev_sdf, next_sdf, inv_s.detach()) * hit[:, None])
        opacity_geo, depth_t_geo, depth_full_geo = _composite_depths(w_geo, tm, far)
    return RenderOut(color=color, opacity=opacity, depth_t=depth_t, depth_full=depth_full, normal=nrm, grad=grad, eik_grad=eik_grad,
                     eik_inside=eik_inside, weights=w, t=tm, sdf=sdf, inv_s=inv_s, hit=hit, opacity_geo=opacity_geo,
                     depth_t_geo=depth_t_geo, depth_full_geo=depth_full_geo)


def eikonal_gradients(net, fused, pts: torch.Tensor, sample_grad: torch.Tensor | None,
                      extra_points: torch.Tensor | None, gen: torch.Generator | None, need_graph: bool,
                      amp) -> tuple[torch.Tensor, torch.Tensor]:
    """SDF gradients with a second-order graph at the Eikonal points -> (grad [K, 3], inside [K]).

    With ``sample_grad`` (the ray samples' own second-order gradients) the points are every ray sample
    plus ``extra_points``; without, ``extra_points`` and as many ray samples drawn at random."""
    if extra_points is None:
        g = sample_grad if sample_grad is not None else pts.new_zeros(0, 3)
        return g, pts.norm(dim=-1)[:g.shape[0]] < RADIUS
    k = extra_points.shape[0]
    picked = pts if sample_grad is not None else \
        pts[torch.randint(0, pts.shape[0], (min(k, pts.shape[0]),), generator=gen).to(pts.device)]
    xs = extra_points if sample_grad is not None else torch.cat([extra_points, picked], 0)
    xs = xs.detach().requires_grad_(True)
    with amp:
        f = net.sdf_only(fused, xs)
    f = f.float()
    g = torch.autograd.grad(f, xs, torch.ones_like(f), create_graph=need_graph)[0].float()
    inside = torch.cat([torch.ones(k, dtype=torch.bool, device=pts.device),
                        xs[k:].detach().norm(dim=-1) < RADIUS])
    if sample_grad is not None:
        g = torch.cat([g, sample_grad], 0)
        inside = torch.cat([torch.ones(k, dtype=torch.bool, device=pts.device), pts.norm(dim=-1) < RADIUS])
    return g, inside


def surface_points(net, fused: torch.Tensor | None, o: torch.Tensor, d: torch.Tensor, p: Params,
                   occ: OccupancyGrid | None, gen: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where rays o, d [B, 3] first enter the surface, differentiably (IDR-style): the first sign change
    of ``p.search_samples`` gradient-free samples drawn as the coarse pass draws its own, linearly
    interpolated, then one Newton step t = t0 - f(q0) / (d . grad f(q0)) whose f carries the graph.
    Returns t [B] (ray distance), unit normals [B, 3] (detached) and a mask [B] of rays that found a
    front-facing crossing."""
    near, far, hit = near_far_sphere(o, d, RADIUS)
    with torch.no_grad():
        ts = coarse_samples(o, d, near, far, p.search_samples, occ, gen, False)
        f = net.sdf_only(fused.detach() if fused is not None else None, (o[:, None] + d[:, None] * ts[..., None]).reshape(-1, 3))
        f = f.float().reshape(ts.shape)
        change = (f[:, :-1] > 0) & (f[:, 1:] <= 0)
        ok = change.any(-1) & hit
        k = change.float().argmax(-1, keepdim=True)
        fa, fb = f.gather(1, k)[:, 0], f.gather(1, k + 1)[:, 0]
        ta, tb = ts.gather(1, k)[:, 0], ts.gather(1, k + 1)[:, 0]
        t0 = ta + (tb - ta) * fa / (fa - fb).clamp_min(1e-9)
    with torch.enable_grad():
        x = (o + d * t0[:, None]).detach().requires_grad_(True)
        fx = net.sdf_only(fused, x).float()
        g = torch.autograd.grad(fx, x, torch.ones_like(fx), retain_graph=True)[0].float().detach()
    cos = (g * d).sum(-1)
    ok = ok & (cos < -0.05)
    t = t0 - fx / torch.where(ok, cos, torch.full_like(cos, -1.0))
    return t, F.normalize(g, dim=-1), ok


def render_image(net, o: torch.Tensor, d: torch.Tensor, p: Params, occ: OccupancyGrid | None = None,
                 chunk: int = 4096) -> dict[str, torch.Tensor]:
    """Deterministic full render in chunks (no parameter gradients). o, d [N, 3] -> colour [N, 3],
    depth_t [N], opacity [N], normal [N, 3]."""
    keys = ("color", "depth_t", "opacity", "normal")
    outs: dict[str, list] = {k: [] for k in keys}
    with torch.no_grad():
        fused = net.fused_planes()
    for i in range(0, o.shape[0], chunk):
        r = render_rays(net, fused, o[i:i + chunk], d[i:i + chunk], p, None, 1.0, deterministic=True,
                        need_graph=False, occ=occ)
        for k in keys:
            outs[k].append(getattr(r, k).detach())
    return {k: torch.cat(v, 0) for k, v in outs.items()}
