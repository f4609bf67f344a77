"""Training data, explicit training state, the optimisation loop with checkpoint/resume.

``TrainState`` is exactly what a checkpoint holds: model + optimiser state dicts, the step, the RNG
state of the one ``torch.Generator`` that draws every random number of the loop, and the loss curve.
The lr schedule and the NeuS cos annealing are pure functions of the step, so they need no state.
A checkpoint is written to a temp file and ``os.replace``d; a resumed run (same config) continues
from the saved step and gives the same result as an uninterrupted one (same ops, same draws).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from . import losses as L
from .model import SDFNetwork
from .render import SamplingConfig, render_rays


# -- data -----------------------------------------------------------------------------------------
@dataclass
class RayData:
    """All pixels of all views, flat. Unit frame. P = total pixels."""
    ids: list[str]
    sizes: list[tuple[int, int]]          # (H, W) per view
    K: torch.Tensor                       # [V, 3, 3] pixels
    cam: torch.Tensor                     # [V, 4, 4] cam_from_unit (rigid)
    view: torch.Tensor                    # [P] int64 view index
    uv: torch.Tensor                      # [P, 2] pixel centres
    rgb: torch.Tensor                     # [P, 3] in [0, 1] (inpainted colour where given)
    mask: torch.Tensor | None             # [P] {0, 1, -1 = distractor: ignored} or None
    depth: torch.Tensor | None            # [P] z-depth prior, unit frame, 0 = unknown
    conf: torch.Tensor | None             # [P] in [0, 1]
    train_views: list[int]
    heldout_views: list[int]
    fg_pool: torch.Tensor = field(default=None)   # [Pf] pixel indices: training rays (mask & hit)
    bg_pool: torch.Tensor = field(default=None)   # [Pb] training background rays inside the sphere


def rays_for(data: RayData, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel indices [B] -> origins [B, 3], unit directions [B, 3] (unit frame), cam-z per unit t [B]."""
    v = data.view[idx]
    K = data.K[v]
    cam = data.cam[v]
    uv = data.uv[idx]
    x = (uv[:, 0] - K[:, 0, 2]) / K[:, 0, 0]
    y = (uv[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    dc = torch.stack([x, y, torch.ones_like(x)], -1)
    dc = dc / dc.norm(dim=-1, keepdim=True)
    R, t = cam[:, :3, :3], cam[:, :3, 3]
    d = (R.transpose(1, 2) @ dc[..., None])[..., 0]
    o = -(R.transpose(1, 2) @ t[..., None])[..., 0]
    return o, d, dc[:, 2]


def build_pools(data: RayData, radius: float) -> None:
    """Training pools: foreground (mask, or every sphere-hitting pixel) and background-in-sphere."""
    from .render import near_far_sphere
    train = torch.zeros(len(data.ids), dtype=torch.bool)
    train[data.train_views] = True
    keep = train[data.view]
    hit = torch.zeros_like(keep)
    for s in range(0, data.view.shape[0], 1 << 18):
        idx = torch.arange(s, min(s + (1 << 18), data.view.shape[0]))
        o, d, _ = rays_for(data, idx)
        hit[idx] = near_far_sphere(o, d, radius)[2]
    if data.mask is not None:
        data.fg_pool = torch.nonzero(keep & hit & (data.mask > 0.5))[:, 0]
        data.bg_pool = torch.nonzero(keep & hit & (data.mask <= 0.5) & (data.mask >= 0))[:, 0]  # -1: distractor
    else:
        data.fg_pool = torch.nonzero(keep & hit)[:, 0]
        data.bg_pool = torch.zeros(0, dtype=torch.long)


# -- config of the loop ---------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainConfig:
    iterations: int = 1200
    rays: int = 512
    bg_fraction: float = 0.25
    eik_points: int = 256
    lr_mlp: float = 2e-3
    lr_planes: float = 3e-2
    warmup_frac: float = 0.03
    lr_min_frac: float = 0.05
    anneal_frac: float = 0.1
    w_color: float = 1.0
    w_eikonal: float = 0.1
    w_depth: float = 1.0
    w_mask: float = 0.1
    w_patch: float = 0.0
    patch_size: int = 5
    patch_rays: int = 64
    patch_sources: int = 4
    use_ce: bool = True
    seed: int = 0
    checkpoint_every: int = 100


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up then cosine decay to ``lr_min_frac`` over the budget."""
    warm = max(1, int(cfg.warmup_frac * cfg.iterations))
    if step < warm:
        return (step + 1) / warm
    p = (step - warm) / max(1, cfg.iterations - warm)
    return cfg.lr_min_frac + (1 - cfg.lr_min_frac) * 0.5 * (1 + math.cos(math.pi * min(p, 1.0)))


def cos_anneal(step: int, cfg: TrainConfig) -> float:
    end = cfg.anneal_frac * cfg.iterations
    return 1.0 if end <= 0 else min(1.0, step / end)


# -- state + checkpoint ---------------------------------------------------------------------------
@dataclass
class TrainState:
    """What a checkpoint holds."""
    step: int
    model: dict
    optimizer: dict
    rng: torch.Tensor
    curve: list
    config_digest: str
    train_seconds: float = 0.0
    train_cpu_seconds: float = 0.0


def config_digest(obj: dict) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def save_checkpoint(path: Path, st: TrainState) -> None:
    tmp = Path(str(path) + ".tmp")
    torch.save(st.__dict__, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> TrainState | None:
    if not Path(path).exists():
        return None
    try:
        d = torch.load(path, map_location="cpu", weights_only=False)
        return TrainState(**d)
    except Exception:
        return None  # a corrupt checkpoint means start over; never a crash


# -- the loop -------------------------------------------------------------------------------------
def select_sources(data: RayData, n: int) -> dict[int, list[int]]:
    """Per training view, the ``n`` nearest other training views by camera-centre distance."""
    c = -(data.cam[:, :3, :3].transpose(1, 2) @ data.cam[:, :3, 3:])[..., 0]
    out = {}
    tv = data.train_views
    for v in tv:
        d = [(float((c[v] - c[u]).norm()), u) for u in tv if u != v]
        out[v] = [u for _, u in sorted(d)[:n]]
    return out


def train(net: SDFNetwork, data: RayData, cfg: TrainConfig, samp: SamplingConfig, ckpt_path: Path | None,
          digest: str, device: str = "cpu", log: Callable[[str], None] = print,
          progress: Callable | None = None, stop_after: int | None = None) -> TrainState:
    """Fit ``net`` to ``data``; resume from ``ckpt_path`` when it holds a state of the same digest.
    ``stop_after``: return after that many total steps (tests emulate a kill with it)."""
    dev = torch.device(device)
    net.to(dev)
    opt = torch.optim.Adam(net.param_groups(cfg.lr_mlp, cfg.lr_planes), betas=(0.9, 0.99), eps=1e-15)
    gen = torch.Generator().manual_seed(cfg.seed)
    st = load_checkpoint(ckpt_path) if ckpt_path else None
    if st is not None and st.config_digest == digest:
        net.load_state_dict(st.model)
        opt.load_state_dict(st.optimizer)
        gen.set_state(st.rng)
        log(f"resumed from checkpoint at step {st.step}/{cfg.iterations}")
    else:
        st = TrainState(0, {}, {}, gen.get_state(), [], digest)
    use_amp = dev.type == "cuda"
    grays = srcs = None
    if cfg.w_patch > 0:
        grays = (data.rgb @ torch.tensor([0.299, 0.587, 0.114])).to(dev)
        srcs = select_sources(data, cfg.patch_sources)
    steps = range(st.step, cfg.iterations if stop_after is None else min(stop_after, cfg.iterations))
    it = progress(steps, "fit") if progress else steps
    t_start, c_start = time.perf_counter(), time.process_time()
    t0, last_log = time.perf_counter(), time.perf_counter()
    n_fg = int(round(cfg.rays * (1 - cfg.bg_fraction))) if data.bg_pool.numel() else cfg.rays
    n_bg = cfg.rays - n_fg
    for step in it:
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * lr_factor(step, cfg)
        fi = data.fg_pool[torch.randint(0, data.fg_pool.numel(), (n_fg,), generator=gen)]
        if n_bg:
            bi = data.bg_pool[torch.randint(0, data.bg_pool.numel(), (n_bg,), generator=gen)]
            idx = torch.cat([fi, bi])
        else:
            idx = fi
        o, d, zc = (a.to(dev) for a in rays_for(data, idx))
        eik = (torch.rand(cfg.eik_points, 3, generator=gen) * 2 - 1).to(dev) * samp.radius
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=use_amp):
            fused = net.fused_planes()
            r = render_rays(net, fused, o, d, samp, gen, cos_anneal(step, cfg), extra_points=eik)
        color = r["color"].float()
        rgb = data.rgb[idx].to(dev)
        terms = {}
        fg = torch.zeros(idx.shape[0], dtype=torch.bool, device=dev)
        fg[:n_fg] = True
        if cfg.w_color > 0:
            terms["color"] = (L.color_bce if cfg.use_ce else L.color_l1)(color[fg], rgb[fg])
        if data.mask is not None and cfg.w_mask > 0:
            m = data.mask[idx].to(dev)
            terms["mask"] = (L.mask_bce if cfg.use_ce else L.mask_l1)(r["opacity"].float(), m)
        if cfg.w_eikonal > 0:
            terms["eikonal"] = L.eikonal(r["grad"].float(), r["inside"])
        if data.depth is not None and cfg.w_depth > 0:
            zp = data.depth[idx].to(dev)
            cf = data.conf[idx].to(dev) if data.conf is not None else torch.ones_like(zp)
            terms["depth"] = L.depth_mse((r["depth_t"].float() * zc)[fg], zp[fg], cf[fg])
        if cfg.w_patch > 0:
            terms["patch"] = _patch_term(net, r, idx, o, d, data, grays, srcs, cfg, dev, n_fg)
        weights = {"color": cfg.w_color, "mask": cfg.w_mask, "eikonal": cfg.w_eikonal, "depth": cfg.w_depth,
                   "patch": cfg.w_patch}
        loss = sum(weights[k] * v for k, v in terms.items())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        st.step = step + 1
        if step % 10 == 0 or st.step == cfg.iterations:
            with torch.no_grad():
                psnr = -10 * math.log10(max(float(((color[fg] - rgb[fg]) ** 2).mean()), 1e-10))
            st.curve.append({"step": st.step, "loss": float(loss.detach()), "psnr": psnr, "s": float(r["inv_s"].detach()),
                             **{k: float(v.detach()) for k, v in terms.items()}})
        now = time.perf_counter()
        if now - last_log > 30 or st.step == cfg.iterations:
            last_log = now
            rate = (st.step - steps.start) / (now - t0)
            eta = (cfg.iterations - st.step) / max(rate, 1e-9)
            c = st.curve[-1]
            log(f"step {st.step}/{cfg.iterations} loss {c['loss']:.4f} psnr {c['psnr']:.2f} s {c['s']:.0f} "
                + " ".join(f"{k} {c[k]:.4g}" for k in terms) + f" | {rate:.2f} it/s ETA {eta:.0f}s")
        if ckpt_path and (st.step % cfg.checkpoint_every == 0 or st.step == cfg.iterations):
            st.train_seconds += time.perf_counter() - t_start
            st.train_cpu_seconds += time.process_time() - c_start
            t_start, c_start = time.perf_counter(), time.process_time()
            _snap(st, net, opt, gen)
            save_checkpoint(ckpt_path, st)
    st.train_seconds += time.perf_counter() - t_start
    st.train_cpu_seconds += time.process_time() - c_start
    _snap(st, net, opt, gen)
    return st


def _snap(st: TrainState, net, opt, gen) -> None:
    st.model = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    st.optimizer = opt.state_dict()
    st.rng = gen.get_state()


def _patch_term(net, r, idx, o, d, data, grays, srcs, cfg, dev, n_fg) -> torch.Tensor:
    """SparseNeuS patch NCC on the first ``patch_rays`` foreground rays, grouped by reference view."""
    k = min(cfg.patch_rays, n_fg)
    sel = torch.arange(k, device=dev)
    q = o[sel] + d[sel] * r["depth_t"][sel, None]
    n = r["normal"][sel]
    views = data.view[idx[:k]]
    total, count = q.new_zeros(()), 0
    Ks, cams = data.K.to(dev).float(), data.cam.to(dev).float()
    for v in torch.unique(views).tolist():
        m = (views == v).to(dev)
        if int(m.sum()) == 0 or not srcs.get(v):
            continue
        h, w = data.sizes[v]
        start = int(torch.nonzero(data.view == v)[0, 0])
        img = grays[start:start + h * w].reshape(h, w)
        # gray images of sources at the reference's resolution (all views share a size in practice)
        gs = torch.stack([grays[int(torch.nonzero(data.view == s)[0, 0]):][:h * w].reshape(h, w)
                          for s in [v] + srcs[v]], 0)
        loc = [0] + list(range(1, len(srcs[v]) + 1))
        Kv = torch.stack([Ks[s] for s in [v] + srcs[v]])
        Cv = torch.stack([cams[s] for s in [v] + srcs[v]])
        total = total + L.patch_ncc_loss(data.uv[idx[:k]].to(dev)[m], q[m], n[m], 0, loc[1:], gs, Kv, Cv,
                                         cfg.patch_size) * int(m.sum())
        count += int(m.sum())
        del img
    return total / max(count, 1)
