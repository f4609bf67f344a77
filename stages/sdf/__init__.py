"""Wavelet-conditioned triplane SDF fitted by NeuS volume rendering (the wavelet-SDF paper, Sec. 3.1,
3.3, Eq. 2-12), with fine plane levels, a geometric warm start and surface-focused sampling.

Design note. Everything happens in the unit frame of the camera_set (``cam_from_unit``); the scene
sits in the unit sphere and the planes cover [-1, 1]^3. The frozen wavelet features Z_wave of the
selected training views are back-projected with their depth and splatted once onto the three 64^2
planes (Eq. 6, |cos|-weighted bilinear average, per-channel standardised); each step runs the U-Net
psi over the three [F; Z] planes (Eq. 7), then point lookups in them and in the fine levels
(128^2 .. 512^2, planes.py), decoded by one MLP (model.py). Every Table-3 switch acts on that one path:
no_triplane (MLP on PE(x) only: no planes of any level), no_wavelet (Cw = 0), single_scale_wavelet
(finest-scale features only), no_unet (plain concat), no_ce (L1 instead of BCE), no_depth (no depth
loss and no warm start), no_eikonal.
Fitting (train.py): first a geometric warm start (warmstart.py): the SDF regresses to a TSDF that
Open3D fuses from the confident depth maps, while the fine levels open coarse to fine; then NeuS
volume rendering refines it (render.py: samples where an occupancy grid says the surface is, NeuS
alpha with learnable s; colour BCE, mask BCE with a quarter of the rays from background pixels,
depth, Eikonal, optional SparseNeuS patch NCC). Beyond the sphere, rays see one learned colour or,
for photos whose scene goes on outside it, a NeRF on the inverted sphere (background.py;
``background: auto`` picks it from what the masks stage found). After the fit, a colour refinement
(``color_refine``, on by default with the background model) trains the colour head, colour-only
appearance planes (model.AppearancePlanes) and the background on the frozen surface. Training state is explicit (train.TrainState) and
checkpointed to ``ctx.checkpoint_dir``; a resumed run continues deterministically. Every
``holdout_every``-th view is held out of everything (photo, depth, wavelet features, TSDF) and
rendered for PSNR figures.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from typing import Callable
from pathlib import Path

import numpy as np
import torch

from runner.context import StageContext, StageInputError
from stages.common.io import MaskSet, WaveletFeatures, write_json

from .model import ExportedSDF, SDFNetwork
from .params import Params
from .planes import project_wavelet, standardise_channels
from .rays import RayData, build_pools, load_inputs, rays_for, view_pixels
from .render import RADIUS, OccupancyGrid
from .train import OCC_RES, config_digest, train, warm_steps
from .warmstart import TSDFVolume, fuse_tsdf
from .wavelet_lookup import PixelWavelet, splat_fine

__all__ = ["Params", "run", "fit_sdf", "prepare_fit", "FitSetup", "load_inputs", "build_wavelet_planes",
           "build_fine_wavelet", "build_pixel_lookup"]


def run(ctx: StageContext, params: Params) -> None:
    """Unpack the context and fit."""
    fit_sdf(images=ctx.input("images"), cameras=ctx.input("cameras"), depth=ctx.input("depth"),
            wavelet=ctx.input("wavelet"), masks=ctx.optional_input("masks"), inpainted=ctx.optional_input("inpainted"),
            out_model=ctx.output("model"), out_figures=ctx.output("figures"), params=params,
            checkpoint_dir=ctx.checkpoint_dir, device=ctx.device, log=ctx.log.info, progress=ctx.progress,
            timings=ctx.write_timings)


# -- inputs ---------------------------------------------------------------------------------------
def read_wavelet_features(wavelet: Path, single_scale: bool) -> tuple[dict[str, np.ndarray], list[str], str]:
    """{id: [C, h, w] float32} of the selected views, the selected ids, and a note on the scales used.

    With ``single_scale`` the entry's per-scale maps are used when the index carries them
    (``scales``: [{"file", "scale"}...], finest first); otherwise all-scale Z_wave (noted)."""
    wf = WaveletFeatures.read(wavelet)
    sel = set(wf.selected)
    out, note = {}, "multi-scale Z_wave"
    for e in wf.features:
        if e.id not in sel:
            continue
        f = wf.folder / e.file
        if single_scale:
            sc = e.fields.get("scales")
            if sc:
                f = wf.folder / sc[0]["file"]
                note = "single (finest) scale from the per-scale maps"
            else:
                note = "single_scale_wavelet requested but the features carry no per-scale maps: used Z_wave"
        a = np.load(f).astype(np.float32)
        if a.ndim != 3:
            raise StageInputError(f"{f}: wavelet feature must be [C, h, w], got shape {a.shape}")
        out[e.id] = a
    return out, sorted(sel), note


def wavelet_points(data: RayData, feats: dict[str, np.ndarray], stride: int, radius: float = 1.0
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """Back-project the selected training views' depth (mask & prior > 0), every ``stride``-th pixel,
    and carry each pixel's Z_wave (bilinear in the low-res map) -> points [N, 3] inside the sphere,
    features [N, Cw], unit ray directions [N, 3]; None when no pixel qualifies."""
    import torch.nn.functional as F
    pts, fts, drs = [], [], []
    for v in data.train_views:
        vid = data.ids[v]
        if vid not in feats or data.depth is None:
            continue
        h, w = data.sizes[v]
        sel = torch.arange(data.offsets[v], data.offsets[v + 1]).reshape(h, w)[stride // 2::stride, stride // 2::stride].reshape(-1)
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
    if not pts:
        return None
    return torch.cat(pts), torch.cat(fts), torch.cat(drs)


def build_wavelet_planes(data: RayData, feats: dict[str, np.ndarray], res: int, stride: int,
                         radius: float = 1.0) -> torch.Tensor:
    """The back-projected Z_wave splatted with |cos| weights (Eq. 6) -> Z [3, Cw, R, R], each channel
    standardised over the occupied cells (0 elsewhere)."""
    cw = next(iter(feats.values())).shape[0] if feats else 0
    got = wavelet_points(data, feats, stride, radius)
    if got is None:
        return torch.zeros(3, cw, res, res)
    z = project_wavelet(*got, res)
    return standardise_channels(z, z.abs().sum(1, keepdim=True) > 0)            # over the occupied cells


def build_fine_wavelet(data: RayData, feats: dict[str, np.ndarray], res: int, stride: int,
                       radius: float = 1.0) -> torch.Tensor | None:
    """The fine splat level with coverage and rim cleaning [3, Cw + 1, R, R] (None without points)."""
    got = wavelet_points(data, feats, stride, radius)
    return splat_fine(*got, res) if got is not None else None


def build_pixel_lookup(data: RayData, feats: dict[str, np.ndarray], band: float) -> PixelWavelet | None:
    """The pixel-aligned lookup over the training views that have features and a depth prior."""
    import torch.nn.functional as F
    views = [v for v in data.train_views if data.ids[v] in feats]
    if not views or data.depth is None:
        return None
    fh, fw = feats[data.ids[views[0]]].shape[1:]
    h0, w0 = data.sizes[views[0]]
    proj, zm, dm = [], [], []
    for v in views:
        h, w = data.sizes[v]
        n = torch.tensor([[2.0 / w, 0.0, -1.0], [0.0, 2.0 / h, -1.0], [0.0, 0.0, 1.0]])   # pixels -> grid coords
        proj.append(n @ data.K[v] @ data.cam[v, :3, :])
        z = torch.from_numpy(feats[data.ids[v]])[None]
        zm.append(F.interpolate(z, size=(fh, fw), mode="bilinear", align_corners=False)[0])
        pix = view_pixels(data, v)
        conf = data.conf[pix] if data.conf is not None else torch.ones(h * w)
        d = torch.stack([data.depth[pix], conf]).reshape(1, 2, h, w)
        dm.append(F.interpolate(d, size=(h0, w0), mode="nearest")[0])
    zmaps, depth = torch.stack(zm), torch.stack(dm)
    valid = F.interpolate(depth[:, :1], size=(fh, fw), mode="nearest") > 0    # [V, 1, fh, fw]
    zmaps = standardise_channels(zmaps, valid, zero_outside=False)
    return PixelWavelet(torch.stack(proj), zmaps, depth, band)


def choose_background(p: Params, masks: Path | None) -> tuple[Params, str]:
    """Resolve ``background: auto`` -> (Params with constant | nerf, why). Constant where the masks are
    the user's, or a masks stage found a dark backdrop, or a mask_set does not say how it was made;
    nerf without masks, or where the masks stage found none / sky / a backdrop, or a dark backdrop too
    small to outline the object (the scene goes on outside the sphere)."""
    if p.background != "auto":
        return p, f"{p.background} (set)"
    mset = MaskSet.read(masks) if masks is not None else None
    found = mset.raw.get("background") if mset is not None else "no masks"
    mode = "constant" if mset is not None and mset.outlines_object else "nerf"
    if found == "dark" and mode == "nerf":
        found = f"dark in {100 * float(mset.raw.get('background_share', 0.0)):.1f} % of the pixels, not an outline"
    return replace(p, background=mode), f"{mode} (auto: masks {found or 'given'})"


# -- the core -------------------------------------------------------------------------------------
@dataclass
class FitSetup:
    """What a fit starts from: the inputs loaded, the TSDF fused, the network built."""
    params: Params                # with ``background: auto`` resolved
    data: RayData
    world_from_unit: np.ndarray   # [4, 4]
    net: SDFNetwork
    vol: TSDFVolume | None        # the warm start's target (None: no warm start)
    digest: str                   # of everything a checkpoint must match to be resumed
    wavelet_info: dict
    tsdf_info: dict
    summary: str                  # one log line
    seconds: dict                 # how long the wavelet projection and the TSDF fusion took (timings, no artifact)


def prepare_fit(images: Path, cameras: Path, depth: Path | None, wavelet: Path | None, masks: Path | None,
                inpainted: Path | None, params: Params, log=print) -> FitSetup:
    """Load the inputs, project the wavelet features, fuse the warm start's TSDF and build the network."""
    p = params
    if p.threads > 0:
        torch.set_num_threads(p.threads)
    torch.manual_seed(p.seed)
    p, bg_note = choose_background(p, masks)
    # with the background model the background is rendered, not masked (NeuS w/o mask): of the masks
    # only the distractors count, and there is no mask loss
    data, world_from_unit = load_inputs(images, cameras, None if p.no_depth else depth, masks, inpainted,
                                        p.holdout_every, distractors_only=p.background == "nerf")
    build_pools(data, RADIUS, beyond=p.background == "nerf")
    if data.fg_pool.numel() == 0:
        raise StageInputError(f"{masks or images}: no training pixel sees the unit sphere (empty masks?)")
    feats, selected, scale_note = ({}, [], "none")
    if wavelet is not None and p.use_wavelet:
        feats, selected, scale_note = read_wavelet_features(wavelet, p.single_scale_wavelet)
    if p.use_wavelet and not feats:
        log("no wavelet features for any training view: the wavelet planes are empty")
    cw = next(iter(feats.values())).shape[0] if feats else 4
    t0 = time.perf_counter()
    z = build_wavelet_planes(data, feats, p.plane_res, p.wavelet_stride, RADIUS) if p.wavelet_splat else None
    zf = build_fine_wavelet(data, feats, p.wavelet_fine, p.wavelet_stride, RADIUS) if p.wavelet_fine else None
    pixel = build_pixel_lookup(data, feats, p.pixel_band) if p.wavelet_pixel else None
    t_proj = time.perf_counter() - t0
    t0 = time.perf_counter()
    vol = fuse_tsdf(data, p) if (p.warm_start and data.depth is not None) else None
    t_tsdf = time.perf_counter() - t0
    torch.manual_seed(p.seed)
    net = SDFNetwork(p, cw, z, zf, pixel)
    digest = config_digest({"params": asdict(p), "ids": data.ids, "n": int(data.view.numel())})
    summary = (f"sdf: {len(data.train_views)} training views, {len(data.heldout_views)} held out, "
               f"{data.fg_pool.numel()} fg / {data.bg_pool.numel()} bg rays, wavelet views {len(feats)} ({scale_note}), "
               f"TSDF {'of ' + str(vol.views) + ' views in ' + format(t_tsdf, '.1f') + ' s' if vol else 'none'}, "
               f"background {bg_note}")
    return FitSetup(p, data, world_from_unit, net, vol, digest,
                    {"views": len(feats), "selected": selected, "scales": scale_note},
                    {"views": vol.views if vol else 0, "observed_share": vol.observed_share if vol else 0.0}, summary,
                    {"projection_s": round(t_proj, 2), "tsdf_s": round(t_tsdf, 2)})


def fit_sdf(images: Path, cameras: Path, depth: Path | None, wavelet: Path | None, masks: Path | None,
            inpainted: Path | None, out_model: Path, out_figures: Path, params: Params,
            checkpoint_dir: Path | None = None, device: str = "cpu", log=print, progress=None,
            stop_after: int | None = None, timings: Callable[[dict], None] | None = None) -> dict:
    """Fit the SDF and write the sdf_model + figures artifacts. Returns the sdf_model index; how long it
    took goes to ``timings`` (a callable taking a dict, e.g. ``StageContext.write_timings``), not into
    the artifacts, so a rerun that fits the same weights publishes the same bytes."""
    t_all = time.perf_counter()
    s = prepare_fit(images, cameras, depth, wavelet, masks, inpainted, params, log)
    ckpt = Path(checkpoint_dir) / "sdf_train.pt" if checkpoint_dir else None
    log(f"{s.summary}, device {device}, threads {torch.get_num_threads()}")
    st = train(s.net, s.data, s.params, s.vol, ckpt, s.digest, device, log, progress, stop_after)
    s.net.cpu().eval()
    idx = export(s.net, s.data, s.params, st, warm_steps(s.params, s.vol), s.world_from_unit, Path(out_model),
                 Path(out_figures), s.wavelet_info, s.tsdf_info)
    write_json(Path(out_model) / "index.json", idx)
    t = throughput(st, idx["budget"], device)
    t.update(s.seconds, stage_s=round(time.perf_counter() - t_all, 1))
    if timings is not None:
        timings(t)
    log(f"sdf: done {st.step} steps in {st.train_seconds:.0f}s ({t['samples_per_s_fwd_bwd']:.0f} "
        f"samples/s fwd+bwd), held-out mean PSNR {idx['heldout'].get('mean_psnr')}")
    return idx


def budget(p: Params, st, warm: int) -> dict:
    """What the fit computed: samples per step and steps of each phase."""
    return {"grad_samples_per_step": p.rays * (p.n_importance + p.n_extra) + p.eik_points,
            "coarse_samples_per_step": p.rays * p.n_coarse, "patch_search_samples_per_step": p.patch_rays * p.search_samples,
            "warm_points_per_step": p.warm_points, "warm_steps": warm,
            "render_steps": min(max(st.step - warm, 0), p.iterations),
            "color_steps": max(st.step - warm - p.iterations, 0), "iterations": st.step}


def throughput(st, b: dict, device: str) -> dict:
    """How fast the fit ran (the stage's timings.json): samples per second forward + backward over the
    warm-start and rendering steps, from the loop's wall clock."""
    fit_seconds = st.train_seconds - st.color_seconds       # the SDF's own steps (warm start + rendering)
    samples = b["grad_samples_per_step"] * b["render_steps"] + b["warm_points_per_step"] * b["warm_steps"]
    return {"samples_per_s_fwd_bwd": round(samples / max(fit_seconds, 1e-9), 1),
            "iterations_per_s": round(st.step / max(st.train_seconds, 1e-9), 3),
            "train_s": round(st.train_seconds, 2), "color_s": round(st.color_seconds, 2),
            "train_cpu_s": round(st.train_cpu_seconds, 2), "threads": torch.get_num_threads(), "device": device,
            "note": "wall time of whole steps (sampling, U-Net, render, backward, Adam) on a possibly shared machine; "
                    "samples/s over the warm-start and rendering steps (the colour refinement's time is color_s)"}


def export(net: SDFNetwork, data: RayData, p: Params, st, warm: int, world_from_unit, out_model: Path, out_figures: Path,
           wavelet_info: dict, tsdf_info: dict) -> dict:
    """Write model.pt, the TorchScript SDF, the curve and the figures; return the sdf_model index."""
    from .figures import heldout_figures, loss_figure
    out_model.mkdir(parents=True, exist_ok=True); out_figures.mkdir(parents=True, exist_ok=True)
    torch.save({"params": asdict(p), "wavelet_channels": net.wavelet_channels, "state_dict": net.state_dict()},
               out_model / "model.pt")
    torch.jit.script(ExportedSDF(net)).save(str(out_model / "sdf.pt"))
    write_json(out_model / "curve.json", st.curve)
    occ = OccupancyGrid(OCC_RES)
    if st.occupancy is not None:
        occ.occ = st.occupancy
    figs = [loss_figure(st.curve, out_figures / "loss_curves.png")]
    heldout, hfigs = heldout_figures(net, data, p, occ, out_figures)
    figs += hfigs
    write_json(out_figures / "index.json", {"schema": "figures", "figures": figs})
    return {"schema": "sdf_model", "weights": "model.pt", "sdf_function": "sdf.pt", "curve": "curve.json",
            "frame": "unit", "bound_radius": RADIUS,
            "config": {"params": asdict(p), "wavelet": wavelet_info, "tsdf": tsdf_info},
            "world_from_unit": np.asarray(world_from_unit).tolist(), "heldout": heldout,
            "budget": budget(p, st, warm), "final": st.curve[-1] if st.curve else {}}
