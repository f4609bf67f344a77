"""Wavelet-conditioned triplane SDF fitted by NeuS volume rendering (seed Sec. 3.1, 3.3, Eq. 2-12).

Design note. Everything happens in the unit frame of the camera_set (``cam_from_unit``); the scene
sits in the unit sphere and the triplanes cover [-1, 1]^3. The frozen wavelet features Z_wave of the
selected training views are back-projected with their depth and splatted once onto the three planes
(Eq. 6, |cos|-weighted bilinear average, per-channel standardised), so each step only runs the U-Net
psi over the three [F; Z] planes (Eq. 7) and then point lookups. The fused planes are
``[F; Z] + conv1x1(psi([F; Z]))`` with a zero-initialised 1x1 conv: every ablation starts as the same
geometric-init sphere and the switches only remove channels or the residual (one code path):
no_triplane (MLP on PE(x) only), no_wavelet (Cw = 0), single_scale_wavelet (finest-scale features
only, when the features carry per-scale maps), no_unet (plain concat), no_ce (L1 instead of BCE),
no_depth, no_eikonal. Rendering: DESIGN's measured scheme (32 gradient-free coarse points, then 16
importance + 8 stratified with gradients), NeuS alpha with learnable s and cos annealing, 25% rays
from background pixels inside the sphere for the mask BCE. softplus(100x) is clamped (no denormals).
Training state is explicit (train.TrainState) and checkpointed to ``ctx.checkpoint_dir``; a resumed
run continues deterministically. Every ``holdout_every``-th view is held out of training (its photo,
depth and wavelet features) and rendered for PSNR figures.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from runner.context import StageContext, StageInputError
from stages.common.cameras import cam_from_unit, read_camera_set
from stages.common.io import read_exr, read_index, read_mask, read_rgb, write_json

from .model import ExportedSDF, ModelConfig, SDFNetwork, project_wavelet
from .render import SamplingConfig, render_image
from .train import RayData, TrainConfig, build_pools, config_digest, rays_for, train

__all__ = ["Params", "run", "fit_sdf", "load_inputs", "build_wavelet_planes"]


@dataclass(frozen=True)
class Params:
    iterations: int = 1200
    """Optimisation steps (the lr schedule and s annealing are laid over this budget; quick: ~6 min on 2 cores)."""
    rays: int = 512
    """Rays per step (a quarter from background pixels inside the sphere when masks exist)."""
    n_coarse: int = 32
    """Gradient-free coarse samples per ray (paper: 64)."""
    n_importance: int = 16
    """Importance samples per ray, with gradients (paper: 64)."""
    n_extra: int = 8
    """Extra stratified samples per ray, with gradients (keep free space seen)."""
    eik_points: int = 256
    """Random points in the cube per step for the Eikonal term (besides the ray samples)."""
    lr_mlp: float = 2e-3
    """Adam lr of the MLPs, U-Net and s."""
    lr_planes: float = 3e-2
    """Adam lr of the triplane features."""
    warmup_frac: float = 0.03
    """Share of the budget for linear lr warm-up."""
    lr_min_frac: float = 0.05
    """Final lr as a share of the base lr (cosine decay)."""
    anneal_frac: float = 0.1
    """Share of the budget over which NeuS cos annealing goes 0 -> 1."""
    w_eikonal: float = 0.1
    """lambda_Eik (Eq. 9)."""
    w_depth: float = 1.0
    """lambda_depth (Eq. 9), confidence-weighted MSE of z-depth in unit-frame units."""
    w_mask: float = 0.1
    """Weight of the mask BCE (only with masks)."""
    w_patch: float = 0.0
    """Weight of the SparseNeuS patch NCC loss (0 = off)."""
    patch_size: int = 5
    """k of the k x k patches of the patch loss."""
    plane_res: int = 64
    """Triplane resolution R (3 x R x R x C)."""
    plane_channels: int = 16
    """Triplane channels C."""
    unet_base: int = 12
    """Channels of the U-Net's first level (x2 per level, capped at x4)."""
    hidden: int = 64
    """Width of the SDF MLP."""
    sdf_layers: int = 2
    """Hidden layers of the SDF MLP."""
    color_hidden: int = 64
    """Width of the colour MLP."""
    color_layers: int = 2
    """Hidden layers of the colour MLP."""
    feature_dim: int = 32
    """Feature vector from the SDF MLP to the colour head."""
    pe_freqs: int = 6
    """Positional-encoding frequencies of x."""
    dir_freqs: int = 4
    """Positional-encoding frequencies of the view direction."""
    init_radius: float = 0.5
    """Radius of the geometric-init sphere (unit frame)."""
    wavelet_stride: int = 2
    """Pixel stride when back-projecting depth for the wavelet splat."""
    no_triplane: bool = False
    """Ablation: MLP on PE(x) only (no planes, hence no wavelet planes)."""
    no_wavelet: bool = False
    """Ablation: triplane only, no projected wavelet features."""
    single_scale_wavelet: bool = False
    """Ablation: only the finest-scale wavelet features (needs per-scale maps in the features)."""
    no_unet: bool = False
    """Ablation: plain concat [F; Z], no U-Net fusion."""
    no_ce: bool = False
    """Ablation: L1 colour/mask losses instead of cross-entropy."""
    no_depth: bool = False
    """Ablation: no depth loss."""
    no_eikonal: bool = False
    """Ablation: no Eikonal loss."""
    holdout_every: int = 8
    """Hold out every N-th view (index % N == N // 2) for PSNR; 0 = train on all."""
    heldout_scale: float = 0.5
    """Resolution scale of the held-out renders."""
    seed: int = 0
    """Seed of the init and of every random draw of the loop."""
    checkpoint_every: int = 100
    """Steps between checkpoints."""
    threads: int = 1
    """torch CPU threads (0 = torch's default). 1 measured faster than 2 on a shared 2-core box (3.6 vs 2.2 it/s)."""


def run(ctx: StageContext, params: Params) -> None:
    """Unpack the context and fit."""
    fit_sdf(images=ctx.input("images"), cameras=ctx.input("cameras"), depth=ctx.input("depth"),
            wavelet=ctx.input("wavelet"), masks=ctx.input("masks") if ctx.has_input("masks") else None,
            inpainted=ctx.input("inpainted") if ctx.has_input("inpainted") else None,
            out_model=ctx.output("model"), out_figures=ctx.output("figures"), params=params,
            checkpoint_dir=ctx.checkpoint_dir, device=ctx.device, log=ctx.log.info, progress=ctx.progress)


# -- inputs ---------------------------------------------------------------------------------------
def _heldout(n: int, every: int) -> list[int]:
    return [i for i in range(n) if every > 0 and i % every == every // 2]


def load_inputs(images: Path, cameras: Path, depth: Path | None, masks: Path | None,
                inpainted: Path | None, holdout_every: int) -> tuple[RayData, np.ndarray]:
    """Read the artifacts into flat per-pixel tensors in the unit frame -> (RayData, world_from_unit)."""
    cams, world_from_unit, _ = read_camera_set(cameras)
    cam_by_id = {c.id: c for c in cams}
    img_idx = read_index(images)
    paint = {e["id"]: Path(inpainted) / e["file"] for e in read_index(inpainted)["images"]} if inpainted else {}
    mask_idx = read_index(masks) if masks else None
    mask_files = {e["id"]: Path(masks) / e["file"] for e in mask_idx["masks"]} if masks else None
    # distractor pixels (255) hide the object: they are neither foreground nor background (mask -1)
    distractor_files = {e["id"]: Path(masks) / e["file"] for e in (mask_idx or {}).get("distractors") or []}
    dep = {e["id"]: e for e in read_index(depth)["depths"]} if depth else {}
    ids = [e["id"] for e in img_idx["images"] if e["id"] in cam_by_id]
    if not ids:
        raise StageInputError(f"{images}/index.json: no image has a camera in {cameras}; run sfm first")
    K, C, views, uvs, rgbs, ms, ds, cs, sizes = [], [], [], [], [], [], [], [], []
    for v, e in enumerate([e for e in img_idx["images"] if e["id"] in cam_by_id]):
        cam = cam_by_id[e["id"]]
        im = read_rgb(paint.get(e["id"], Path(images) / e["file"]))
        h, w = im.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise StageInputError(f"{images}/{e['file']}: image is {w}x{h} but camera {e['id']} is "
                                  f"{cam.width}x{cam.height}; use sfm's undistorted images")
        sizes.append((h, w))
        K.append(cam.K)
        C.append(cam_from_unit(cam.cam_from_world, world_from_unit))
        u, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        uvs.append(np.stack([u.ravel(), vv.ravel()], 1))
        views.append(np.full(h * w, v))
        rgbs.append(im.reshape(-1, 3).astype(np.float32) / 255.0)
        if mask_files is not None:
            if e["id"] not in mask_files:
                raise StageInputError(f"{masks}/index.json: no mask for image {e['id']}")
            m = read_mask(mask_files[e["id"]])
            if m.shape != (h, w):
                import cv2
                m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
            mv = (m.reshape(-1) > 127).astype(np.float32)
            if e["id"] in distractor_files:
                dm = read_mask(distractor_files[e["id"]])
                if dm.shape != (h, w):
                    import cv2
                    dm = cv2.resize(dm, (w, h), interpolation=cv2.INTER_NEAREST)
                mv[(dm.reshape(-1) > 127) & (mv < 0.5)] = -1.0
            ms.append(mv)
        if depth is not None:
            de = dep.get(e["id"])
            if de is None:
                ds.append(np.zeros(h * w, np.float32)); cs.append(np.zeros(h * w, np.float32))
            else:
                z = read_exr(Path(depth) / de["depth"])
                cf = read_exr(Path(depth) / de["confidence"]) if de.get("confidence") else np.ones_like(z)
                if z.shape != (h, w):
                    import cv2
                    z = cv2.resize(z, (w, h), interpolation=cv2.INTER_NEAREST)
                    cf = cv2.resize(cf, (w, h), interpolation=cv2.INTER_NEAREST)
                z = np.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0)
                ds.append(np.where(z > 0, z, 0).reshape(-1).astype(np.float32))
                cs.append(np.clip(np.nan_to_num(cf), 0, 1).reshape(-1).astype(np.float32))
    t = lambda a: torch.from_numpy(np.ascontiguousarray(np.concatenate(a)))
    n = len(ids)
    ho = _heldout(n, holdout_every)
    data = RayData(ids=ids, sizes=sizes, K=torch.tensor(np.stack(K), dtype=torch.float32),
                   cam=torch.tensor(np.stack(C), dtype=torch.float32), view=t(views).long(),
                   uv=t(uvs).float(), rgb=t(rgbs).float(), mask=t(ms).float() if ms else None,
                   depth=t(ds).float() if ds else None, conf=t(cs).float() if cs else None,
                   train_views=[i for i in range(n) if i not in ho], heldout_views=ho)
    return data, world_from_unit


def read_wavelet_features(wavelet: Path, single_scale: bool) -> tuple[dict[str, np.ndarray], list[str], str]:
    """{id: [C, h, w] float32} of the selected views, the selected ids, and a note on the scales used.

    With ``single_scale`` the entry's per-scale maps are used when the index carries them
    (``scales``: [{"file", "scale"}...], finest first); otherwise all-scale Z_wave (noted)."""
    idx = read_index(wavelet)
    sel = set(idx.get("selected") or [e["id"] for e in idx["features"]])
    out, note = {}, "multi-scale Z_wave"
    for e in idx["features"]:
        if e["id"] not in sel:
            continue
        f = Path(wavelet) / e["file"]
        if single_scale:
            sc = e.get("scales")
            if sc:
                f = Path(wavelet) / sc[0]["file"]
                note = "single (finest) scale from the per-scale maps"
            else:
                note = "single_scale_wavelet requested but the features carry no per-scale maps: used Z_wave"
        a = np.load(f).astype(np.float32)
        if a.ndim != 3:
            raise StageInputError(f"{f}: wavelet feature must be [C, h, w], got shape {a.shape}")
        out[e["id"]] = a
    return out, sorted(sel), note


def build_wavelet_planes(data: RayData, feats: dict[str, np.ndarray], res: int, stride: int,
                         radius: float = 1.0) -> torch.Tensor:
    """Back-project the selected training views' depth (mask & prior > 0), carry each pixel's Z_wave
    (bilinear in the low-res map) and splat with |cos| weights (Eq. 6) -> Z [3, Cw, R, R], each
    channel standardised over the occupied cells (0 elsewhere)."""
    import torch.nn.functional as F
    pts, fts, drs = [], [], []
    for v in data.train_views:
        vid = data.ids[v]
        if vid not in feats or data.depth is None:
            continue
        h, w = data.sizes[v]
        sel = torch.nonzero(data.view == v)[:, 0].reshape(h, w)[stride // 2::stride, stride // 2::stride].reshape(-1)
        ok = data.depth[sel] > 0
        if data.mask is not None:
            ok &= data.mask[sel] > 0.5
        sel = sel[ok]
        if sel.numel() == 0:
            continue
        o, d, zc = rays_for(data, sel)
        p = o + d * (data.depth[sel] / zc)[:, None]
        inside = p.norm(dim=-1) < radius
        fm = torch.from_numpy(feats[vid])[None]                                  # [1, C, fh, fw]
        uv = data.uv[sel]
        g = torch.stack([uv[:, 0] / w * 2 - 1, uv[:, 1] / h * 2 - 1], -1)[None, None]
        f = F.grid_sample(fm, g, mode="bilinear", padding_mode="border", align_corners=False)[0, :, 0].T
        pts.append(p[inside]); fts.append(f[inside]); drs.append(d[inside])
    cw = next(iter(feats.values())).shape[0] if feats else 0
    if not pts:
        return torch.zeros(3, cw, res, res)
    z = project_wavelet(torch.cat(pts), torch.cat(fts), torch.cat(drs), res)
    occ = z.abs().sum(1, keepdim=True) > 0                                       # [3, 1, R, R]
    for c in range(cw):
        vals = z[:, c:c + 1][occ]
        if vals.numel() > 1:
            z[:, c:c + 1] = torch.where(occ, (z[:, c:c + 1] - vals.mean()) / (vals.std() + 1e-6), 0.0)
    return z


# -- the core -------------------------------------------------------------------------------------
def model_config(p: Params, wavelet_channels: int) -> ModelConfig:
    return ModelConfig(plane_res=p.plane_res, plane_channels=p.plane_channels,
                       wavelet_channels=0 if (p.no_wavelet or p.no_triplane) else wavelet_channels,
                       use_triplane=not p.no_triplane, use_unet=not p.no_unet, unet_base=p.unet_base,
                       pe_freqs=p.pe_freqs, dir_freqs=p.dir_freqs, hidden=p.hidden, sdf_layers=p.sdf_layers,
                       color_hidden=p.color_hidden, color_layers=p.color_layers, feature_dim=p.feature_dim,
                       init_radius=p.init_radius)


def train_config(p: Params) -> TrainConfig:
    return TrainConfig(iterations=p.iterations, rays=p.rays, eik_points=p.eik_points, lr_mlp=p.lr_mlp,
                       lr_planes=p.lr_planes, warmup_frac=p.warmup_frac, lr_min_frac=p.lr_min_frac,
                       anneal_frac=p.anneal_frac, w_eikonal=0.0 if p.no_eikonal else p.w_eikonal,
                       w_depth=0.0 if p.no_depth else p.w_depth, w_mask=p.w_mask, w_patch=p.w_patch,
                       patch_size=p.patch_size, use_ce=not p.no_ce, seed=p.seed,
                       checkpoint_every=p.checkpoint_every)


def fit_sdf(images: Path, cameras: Path, depth: Path | None, wavelet: Path | None, masks: Path | None,
            inpainted: Path | None, out_model: Path, out_figures: Path, params: Params,
            checkpoint_dir: Path | None = None, device: str = "cpu", log=print, progress=None,
            stop_after: int | None = None) -> dict:
    """Fit the SDF and write the sdf_model + figures artifacts. Returns the sdf_model index."""
    t_all = time.perf_counter()
    if params.threads > 0:
        torch.set_num_threads(params.threads)
    torch.manual_seed(params.seed)
    data, world_from_unit = load_inputs(images, cameras, depth, masks, inpainted, params.holdout_every)
    samp = SamplingConfig(n_coarse=params.n_coarse, n_importance=params.n_importance, n_extra=params.n_extra)
    build_pools(data, samp.radius)
    if data.fg_pool.numel() == 0:
        raise StageInputError(f"{masks or images}: no training pixel sees the unit sphere (empty masks?)")
    feats, selected, scale_note = ({}, [], "none")
    use_wave = not (params.no_wavelet or params.no_triplane)
    if wavelet is not None and use_wave:
        feats, selected, scale_note = read_wavelet_features(wavelet, params.single_scale_wavelet)
    if use_wave and not feats:
        log("no wavelet features for any training view: the wavelet planes are empty")
    cw = next(iter(feats.values())).shape[0] if feats else 4
    t0 = time.perf_counter()
    z = build_wavelet_planes(data, feats, params.plane_res, params.wavelet_stride, samp.radius) if use_wave \
        else None
    t_proj = time.perf_counter() - t0
    mcfg = model_config(params, cw)
    torch.manual_seed(params.seed)
    net = SDFNetwork(mcfg, z)
    tcfg = train_config(params)
    digest = config_digest({"params": asdict(params), "ids": data.ids, "n": int(data.view.numel())})
    ckpt = Path(checkpoint_dir) / "sdf_train.pt" if checkpoint_dir else None
    log(f"sdf: {len(data.train_views)} training views, {len(data.heldout_views)} held out, "
        f"{data.fg_pool.numel()} fg / {data.bg_pool.numel()} bg rays, wavelet views {len(feats)} ({scale_note}), "
        f"device {device}, threads {torch.get_num_threads()}")
    st = train(net, data, tcfg, samp, ckpt, digest, device, log, progress, stop_after)
    net.cpu().eval()
    per_step = params.rays * (params.n_importance + params.n_extra) + params.eik_points
    throughput = {
        "grad_samples_per_step": per_step,
        "coarse_samples_per_step": params.rays * params.n_coarse,
        "train_seconds": round(st.train_seconds, 2),
        "iterations": st.step,
        "iterations_per_s": round(st.step / max(st.train_seconds, 1e-9), 3),
        "samples_per_s_fwd_bwd": round(per_step * st.step / max(st.train_seconds, 1e-9), 1),
        "train_cpu_seconds": round(st.train_cpu_seconds, 2),
        "samples_per_cpu_s": round(per_step * st.step / max(st.train_cpu_seconds, 1e-9), 1),
        "threads": torch.get_num_threads(), "device": device,
        "note": "wall time of whole steps (sampling, U-Net, render, backward, Adam) on a possibly shared machine",
    }
    out_model = Path(out_model); out_figures = Path(out_figures)
    out_model.mkdir(parents=True, exist_ok=True); out_figures.mkdir(parents=True, exist_ok=True)
    torch.save({"config": asdict(mcfg), "state_dict": net.state_dict()}, out_model / "model.pt")
    scripted = torch.jit.script(ExportedSDF(net))
    scripted.save(str(out_model / "sdf.pt"))
    write_json(out_model / "curve.json", st.curve)
    # held-out renders
    from .figures import heldout_figures, loss_figure
    figs = [loss_figure(st.curve, out_figures / "loss_curves.png")]
    heldout, hfigs = heldout_figures(net, data, samp, params.heldout_scale, out_figures)
    figs += hfigs
    write_json(out_figures / "index.json", {"schema": "figures", "figures": figs})
    idx = {"schema": "sdf_model", "weights": "model.pt", "sdf_function": "sdf.pt", "curve": "curve.json",
           "frame": "unit", "bound_radius": samp.radius,
           "config": {"model": asdict(mcfg), "train": asdict(tcfg), "sampling": asdict(samp),
                      "params": asdict(params), "wavelet": {"views": len(feats), "selected": selected,
                                                             "scales": scale_note,
                                                             "projection_seconds": round(t_proj, 2)}},
           "world_from_unit": np.asarray(world_from_unit).tolist(), "heldout": heldout,
           "throughput": throughput, "final": st.curve[-1] if st.curve else {},
           "stage_seconds": round(time.perf_counter() - t_all, 1)}
    write_json(out_model / "index.json", idx)
    log(f"sdf: done {st.step} steps in {st.train_seconds:.0f}s ({throughput['samples_per_s_fwd_bwd']:.0f} "
        f"samples/s fwd+bwd), held-out mean PSNR {heldout.get('mean_psnr')}")
    return idx
