"""The optimisation loop: explicit training state, checkpoint and resume, two phases on one counter.

Steps ``[0, warm)`` are the geometric warm start (regression to the fused TSDF, warmstart.py), steps
``[warm, warm + iterations)`` NeuS volume rendering, and the ``refine_steps`` after them the colour
refinement on the frozen surface (the appearance planes switched on). ``TrainState`` is exactly what a checkpoint
holds: model + optimiser state dicts, the step, the RNG state of the one ``torch.Generator`` that
draws every random number of the loop, the occupancy grid and the loss curve. The lr schedule, the
coarse-to-fine level weights and the cos annealing are pure functions of the step. A checkpoint is
written to a temp file and ``os.replace``d; a resumed run (same config) continues from the saved
step and gives the same result as an uninterrupted one (same ops, same draws).
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from runner.files import atomic_write

from . import losses as L
from stages.common.evaluation import psnr

from .model import SDFNetwork
from .params import Params
from .background import render_background, start_distance
from .rays import RayData, near_far_sphere, rays_for
from .render import RADIUS, OccupancyGrid, render_rays, surface_points
from .warmstart import TSDFVolume, hinge_depth, warm_loss, warm_targets

OCC_RES = 128                    # occupancy grid cells per axis
OCC_EVERY = 100                  # steps between occupancy refreshes
BG_FRACTION = 0.25               # share of rays drawn from background pixels when masks exist


# -- schedules (pure functions of the step) -------------------------------------------------------
def warm_steps(p: Params, vol: TSDFVolume | None) -> int:
    return p.warm_steps if vol is not None else 0


def lr_factor(step: int, total: int, warmup_frac: float, min_frac: float) -> float:
    """Linear warm-up then cosine decay to ``min_frac`` over ``total`` steps."""
    warm = max(1, int(warmup_frac * total))
    if step < warm:
        return (step + 1) / warm
    q = (step - warm) / max(1, total - warm)
    return min_frac + (1 - min_frac) * 0.5 * (1 + math.cos(math.pi * min(q, 1.0)))


def level_weights(step: int, span: int, n: int) -> torch.Tensor:
    """Coarse-to-fine weights [n] of the fine levels: level i ramps 0 -> 1 over the i-th of n equal
    parts of the first ``span`` steps (all 1 after it)."""
    if n == 0:
        return torch.zeros(0)
    q = 1.0 if span <= 0 else min(1.0, step / span)
    return torch.tensor([min(1.0, max(0.0, q * n - i)) for i in range(n)])


def cos_anneal(step: int, p: Params, warmed: bool) -> float:
    end = 0.0 if warmed else p.anneal_frac * p.iterations
    return 1.0 if end <= 0 else min(1.0, step / end)


# -- state + checkpoint ---------------------------------------------------------------------------
@dataclass
class TrainState:
    """What a checkpoint holds."""
    step: int
    model: dict
    optimizer: dict
    rng: torch.Tensor
    occupancy: torch.Tensor | None
    curve: list = field(default_factory=list)
    config_digest: str = ""
    train_seconds: float = 0.0
    train_cpu_seconds: float = 0.0
    color_seconds: float = 0.0          # wall time of the colour-refinement steps (part of train_seconds)


def config_digest(obj: dict) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def save_checkpoint(path: Path, st: TrainState) -> None:
    with atomic_write(path, "wb") as f:
        torch.save(st.__dict__, f)


def load_checkpoint(path: Path) -> TrainState | None:
    if not Path(path).exists():
        return None
    try:
        return TrainState(**torch.load(path, map_location="cpu", weights_only=False))
    except Exception:
        return None  # a corrupt or old checkpoint means start over; never a crash


def snapshot(st: TrainState, net: SDFNetwork, opt: torch.optim.Optimizer, gen: torch.Generator,
             occ: OccupancyGrid) -> None:
    st.model = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    st.optimizer = opt.state_dict()
    st.rng = gen.get_state()
    st.occupancy = occ.occ.clone()


# -- one step of each phase -----------------------------------------------------------------------
def warm_step(net: SDFNetwork, vol: TSDFVolume, data: RayData, p: Params, gen: torch.Generator, dev: torch.device,
              bf16: bool) -> dict[str, torch.Tensor]:
    """Loss terms of one warm-start step: TSDF regression (+ hinge), and the Eikonal term on points
    near the surface and in the whole ball (beyond the truncation only the Eikonal term shapes f);
    with a background model, its colour on a batch of rays that pass the sphere by (it has no SDF in
    front of it there, so it can learn the room while the SDF learns the object)."""
    x, target, fused_target = warm_targets(vol, p.warm_points, gen)
    x, target, fused_target = x.to(dev), target.to(dev), fused_target.to(dev)
    n = x.shape[0]
    ne = min(p.eik_points * 2, n // 2) if p.w_eikonal > 0 and not p.no_eikonal else 0
    order = torch.cat([torch.arange(ne), torch.arange(n - ne, n), torch.arange(ne, n - ne)]).to(dev)
    x, target, fused_target = x[order], target[order], fused_target[order]   # Eikonal points first
    xe = x[:2 * ne].clone().requires_grad_(True)
    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
        fused = net.fused_planes()
        fe = net.sdf_only(fused, xe).float()            # separate calls: only these get a second-order graph
        f = torch.cat([fe, net.sdf_only(fused, x[2 * ne:]).float()])
    terms = {"tsdf": warm_loss(f, target, fused_target, vol.trunc, hinge_depth(vol, x))}
    if net.background is not None and data.out_pool.numel():
        idx = data.out_pool[torch.randint(0, data.out_pool.numel(), (p.rays,), generator=gen)]
        o, d, _ = (a.to(dev) for a in rays_for(data, idx))
        near, far, hit = near_far_sphere(o, d, RADIUS)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            col = render_background(net.background, o, d, start_distance(o, d, far, hit), p.bg_samples,
                                    torch.sigmoid(net.bg_color), gen, False)
        terms["background"] = (L.color_l1 if p.no_ce else L.color_bce)(col.float(), data.rgb[idx].to(dev))
    if ne:
        g = torch.autograd.grad(fe, xe, torch.ones_like(fe), create_graph=True)[0]
        terms["eikonal"] = L.eikonal(g.float())
    if p.w_curvature > 0:                               # the fused band's points nearest the surface
        near = (fused_target & (target.abs() < 0.5 * vol.trunc)).nonzero().squeeze(1)[:p.eik_points]
        terms["curvature"] = curvature_term(net, fused, x[near], p, bf16)
    return terms


def tsdf_hinge(net: SDFNetwork, fused: torch.Tensor | None, vol: TSDFVolume, p: Params, gen: torch.Generator,
               dev: torch.device, bf16: bool) -> torch.Tensor:
    """The sign of the warm start's fusion held off its fused band (f >= 0 where it says free, f <= 0
    where solid: mean relu(-f sign(target))) at its points off the band, of warm_points / 8 drawn; the
    band, and how far from it the surface settles, are left to the rendering."""
    x, target, fused_target = warm_targets(vol, max(p.warm_points // 8, 1), gen, band_share=0.5)
    off = ~(fused_target & (target.abs() < vol.trunc * 0.999))
    x, target = x[off].to(dev), target[off].to(dev)
    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
        f = net.sdf_only(fused, x).float()
    return torch.relu(-f * torch.sign(target)).mean()


def curvature_h(p: Params) -> float:
    """The curvature term's tap spacing: one cell of the finest plane level (unit frame)."""
    return 2.0 * RADIUS / max(p.fine + (p.plane_res,))


def curvature_term(net: SDFNetwork, fused: torch.Tensor | None, x: torch.Tensor, p: Params,
                   bf16: bool) -> torch.Tensor:
    """Mean |Laplacian f| at points x [K, 3] near the surface (first-order graph only)."""
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
        return L.curvature(L.laplacian(lambda q: net.sdf_only(fused, q), x.detach(), curvature_h(p)))


def neus_step(net: SDFNetwork, data: RayData, p: Params, gen: torch.Generator, dev: torch.device,
              anneal: float, occ: OccupancyGrid, bf16: bool,
              patch: L.PatchViews | None, vol: TSDFVolume | None = None) -> tuple[dict[str, torch.Tensor], float, torch.Tensor]:
    """Loss terms of one rendering step -> (terms, batch PSNR, s)."""
    n_fg = int(round(p.rays * (1 - BG_FRACTION))) if data.bg_pool.numel() else p.rays
    fg_idx = data.fg_pool[torch.randint(0, data.fg_pool.numel(), (n_fg,), generator=gen)]
    bg_idx = data.bg_pool[torch.randint(0, max(data.bg_pool.numel(), 1), (p.rays - n_fg,), generator=gen)]
    idx = torch.cat([fg_idx, bg_idx])
    o, d, zc = (a.to(dev) for a in rays_for(data, idx))
    eik = (torch.rand(p.eik_points, 3, generator=gen) * 2 - 1).to(dev) * RADIUS
    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
        fused = net.fused_planes()
    r = render_rays(net, fused, o, d, p, gen, anneal, extra_points=eik, occ=occ, bf16=bf16)
    rgb = data.rgb[idx].to(dev)
    fg = slice(0, n_fg)
    lit = slice(0, p.rays) if net.background is not None else fg   # a background model explains bg pixels too
    terms = {"color": (L.color_l1 if p.no_ce else L.color_bce)(r.color[lit], rgb[lit])}
    if data.mask is not None and p.w_mask > 0 and net.background is None:   # a rendered background: no mask loss
        terms["mask"] = (L.mask_l1 if p.no_ce else L.mask_bce)(r.opacity_geo, data.mask[idx].to(dev))
    if p.w_eikonal > 0 and not p.no_eikonal:
        terms["eikonal"] = L.eikonal(r.eik_grad, r.eik_inside)
    if data.depth is not None and p.w_depth > 0 and not p.no_depth:
        cf = data.conf[idx].to(dev) if data.conf is not None else torch.ones(idx.shape[0], device=dev)
        # with a rendered background nothing else asks for opacity where the prior sees a surface (no
        # mask loss, and the background could paint it): the composite's depth puts what is missing
        # at the sphere's exit, so a missing surface costs what its depth error does
        pred = r.depth_full_geo if net.background is not None else r.depth_t_geo
        cf = cf * r.hit * (cf >= p.depth_conf_min)        # no SDF depth off the sphere; no prior below the floor
        terms["depth"] = L.depth_mse((pred * zc)[fg], data.depth[idx].to(dev)[fg], cf[fg], p.depth_robust_rel)
    if p.w_tsdf_hinge > 0 and vol is not None:
        terms["tsdf_hinge"] = tsdf_hinge(net, fused, vol, p, gen, dev, bf16)
    if p.w_curvature > 0:                               # at the expected surface point of opaque rays
        opaque = (r.opacity.detach() > 0.5).nonzero().squeeze(1)[:p.eik_points]
        x = o[opaque] + d[opaque] * r.depth_t.detach()[opaque, None]      # depth_t: opacity-normalised
        terms["curvature"] = curvature_term(net, fused, x, p, bf16)
    if p.w_patch > 0:
        terms["patch"] = patch_loss(net, fused, data, p, gen, dev, occ, patch)
    return terms, psnr(rgb[fg].numpy(), r.color[fg].detach().float().cpu().numpy()), r.inv_s.detach()


def draw_from_pools(a: torch.Tensor, b: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """n entries drawn uniformly from the concatenation of index pools a [A] and b [B] (A >= 1), without
    building it (the pools hold every training pixel)."""
    j = torch.randint(0, a.numel() + b.numel(), (n,), generator=gen)
    idx = a[j.clamp(max=a.numel() - 1)]
    return torch.where(j < a.numel(), idx, b[(j - a.numel()).clamp(min=0)]) if b.numel() else idx


def color_step(net: SDFNetwork, data: RayData, p: Params, gen: torch.Generator, dev: torch.device,
               occ: OccupancyGrid, bf16: bool) -> tuple[dict[str, torch.Tensor], float]:
    """Loss of one colour-refinement step -> ({"color": ...}, batch PSNR): ``color_rays`` rays of the
    colour term's pool (every ray with a background model, else the foreground), rendered with the
    surface as a constant, so only the colour head, the appearance planes and the background learn."""
    bg = data.bg_pool if net.background is not None else data.bg_pool[:0]
    idx = draw_from_pools(data.fg_pool, bg, p.color_rays, gen)
    o, d, _ = (a.to(dev) for a in rays_for(data, idx))
    with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
        fused = net.fused_planes()
    r = render_rays(net, fused, o, d, p, gen, 1.0, need_graph=False, occ=occ, bf16=bf16, geometry_grad=False)
    rgb = data.rgb[idx].to(dev)
    terms = {"color": (L.color_l1 if p.no_ce else L.color_bce)(r.color, rgb)}
    return terms, psnr(rgb.cpu().numpy(), r.color.detach().float().cpu().numpy())


def patch_loss(net: SDFNetwork, fused: torch.Tensor | None, data: RayData, p: Params, gen: torch.Generator,
               dev: torch.device, occ: OccupancyGrid, views: L.PatchViews) -> torch.Tensor:
    """SparseNeuS patch NCC on a batch of ``patch_rays`` foreground rays of its own, at the surface
    points ``surface_points`` finds (one SDF evaluation with gradients per ray)."""
    idx = data.fg_pool[torch.randint(0, data.fg_pool.numel(), (p.patch_rays,), generator=gen)]
    o, d, _ = (a.to(dev) for a in rays_for(data, idx))
    t, n, ok = surface_points(net, fused, o, d, p, occ, gen)
    if not bool(ok.any()):
        return t.sum() * 0.0
    k = ok.nonzero().squeeze(1)
    return L.patch_term(t[k], n[k], idx[k.cpu()], o[k], d[k], data, views, p.patch_size, max_rays=k.numel())


def weighted(terms: dict[str, torch.Tensor], p: Params) -> torch.Tensor:
    w = {"tsdf": 1.0, "color": 1.0, "background": 1.0, "mask": p.w_mask, "eikonal": p.w_eikonal, "depth": p.w_depth,
         "patch": p.w_patch, "curvature": p.w_curvature,
         "tsdf_hinge": p.w_tsdf_hinge}
    return sum(w[k] * v for k, v in terms.items())


@torch.no_grad()
def refresh_occupancy(net: SDFNetwork, occ: OccupancyGrid, dev: torch.device, gen: torch.Generator) -> float:
    """Re-mark the occupancy grid from the current SDF, with a band that narrows as s grows."""
    fused = net.fused_planes()
    return occ.refresh(lambda x: net.sdf_only(fused, x.to(dev)).cpu(), max(8.0 / float(net.inv_s()), 0.01), gen)


def fast_bf16(dev: torch.device) -> bool:
    """Whether bfloat16 autocast runs natively on ``dev`` (elsewhere it is emulated, and slower)."""
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        return dev.type == "cpu" and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


# -- the loop -------------------------------------------------------------------------------------
def train(net: SDFNetwork, data: RayData, p: Params, vol: TSDFVolume | None, ckpt_path: Path | None,
          digest: str, device: str = "cpu", log: Callable[[str], None] = print,
          progress: Callable | None = None, stop_after: int | None = None) -> TrainState:
    """Fit ``net``: warm start on ``vol`` (None: none), then volume rendering; resume from ``ckpt_path``
    when it holds a state of the same digest. ``stop_after``: return after that many total steps."""
    dev = torch.device(device)
    net.to(dev)
    # fused: one kernel over all parameters (the 512^2 fine planes made the per-tensor loop ~35 ms a step here)
    opt = torch.optim.Adam(net.param_groups(p), betas=(0.9, 0.99), eps=1e-15, fused=dev.type in ("cpu", "cuda"))
    gen = torch.Generator().manual_seed(p.seed)
    occ = OccupancyGrid(OCC_RES)
    warm = warm_steps(p, vol)
    refine_from = warm + p.iterations
    total = refine_from + p.refine_steps
    st = load_checkpoint(ckpt_path) if ckpt_path else None
    if st is not None and st.config_digest == digest:
        net.load_state_dict(st.model)
        opt.load_state_dict(st.optimizer)
        gen.set_state(st.rng)
        occ.occ = st.occupancy
        log(f"resumed from checkpoint at step {st.step}/{total}")
    else:
        st = TrainState(0, {}, {}, gen.get_state(), None, [], digest)
    steps = range(st.step, total if stop_after is None else min(stop_after, total))
    it = progress(steps, "fit") if progress else steps
    patch = L.PatchViews.build(data).to(dev) if p.w_patch > 0 else None
    c2f_span = int(p.coarse_to_fine_frac * (warm if warm else p.iterations))
    held = net.geometry_parameters() if warm and p.color_warmup else []
    bf16 = p.bf16 and fast_bf16(dev)
    if p.bf16 and not bf16:
        log(f"sdf: bf16 asked for, but {dev} has no native bfloat16: the fit runs in fp32")
    t_start, c_start, t0 = time.perf_counter(), time.process_time(), time.perf_counter()
    for step in it:
        net.level_weights.copy_(level_weights(step, c2f_span, len(net.fine.levels)))
        phase_step, phase_total = (step, warm) if step < warm else \
            (step - warm, p.iterations) if step < refine_from else (step - refine_from, p.refine_steps)
        geo_scale = 1.0
        if warm and step >= warm:
            geo_scale = p.render_geometry_lr * min(1.0, (step - warm + 1) / max(p.render_geometry_ramp, 1))
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * lr_factor(phase_step, phase_total, p.warmup_frac, p.lr_min_frac) * \
                (geo_scale if g["geometry"] else 1.0)
        if step == warm and warm:
            with torch.no_grad():
                net.variance.fill_(math.log(max(p.warm_inv_s, p.floor_s)) / 10.0)
        if warm <= step < refine_from and (step - warm) % OCC_EVERY == 0:   # the surface is frozen after
            refresh_occupancy(net, occ, dev, gen)
        t_step = time.perf_counter()
        if step >= refine_from:
            net.texture_on()
            (terms, psnr), s = color_step(net, data, p, gen, dev, occ, bf16), net.inv_s().detach()
        elif step < warm:
            terms, psnr, s = warm_step(net, vol, data, p, gen, dev, bf16), float("nan"), net.inv_s().detach()
        else:
            terms, psnr, s = neus_step(net, data, p, gen, dev, cos_anneal(step - warm, p, warm > 0), occ, bf16,
                                       patch, vol)
        loss = weighted(terms, p)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if warm and warm <= step < warm + p.color_warmup:   # colours catch up on the warm start's surface
            for t in held:
                t.grad = None                               # Adam leaves a parameter without a gradient as it is
        opt.step()
        if p.floor_s > 0 and warm and step >= warm:         # projected back onto s >= the floor (a fit from
            # scratch, without a warm start, needs a blunt s to find its surface first)
            with torch.no_grad():
                net.variance.clamp_(min=math.log(p.floor_s) / 10.0)
        if step >= refine_from:
            st.color_seconds += time.perf_counter() - t_step
        st.step = step + 1
        if step % 10 == 0 or st.step == total:
            phase = "warm" if step < warm else "render" if step < refine_from else "color"
            st.curve.append({"step": st.step, "phase": phase, "loss": float(loss.detach()),
                             "psnr": psnr, "s": float(s), **{k: float(v.detach()) for k, v in terms.items()}})
        if ckpt_path and (st.step % p.checkpoint_every == 0 or st.step == total):
            st.train_seconds += time.perf_counter() - t_start
            st.train_cpu_seconds += time.process_time() - c_start
            t_start, c_start = time.perf_counter(), time.process_time()
            snapshot(st, net, opt, gen, occ)
            save_checkpoint(ckpt_path, st)
    st.train_seconds += time.perf_counter() - t_start
    st.train_cpu_seconds += time.process_time() - c_start
    snapshot(st, net, opt, gen, occ)
    log_summary(st, total, time.perf_counter() - t0, log)
    return st


def log_summary(st: TrainState, total: int, seconds: float, log: Callable[[str], None]) -> None:
    if st.curve:
        c = st.curve[-1]
        log(f"step {st.step}/{total} loss {c['loss']:.4f} psnr {c['psnr']:.2f} s {c['s']:.0f} in {seconds:.0f}s")
