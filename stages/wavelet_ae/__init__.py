"""Haar wavelet autoencoder on depth at three scales; frozen features Z_wave per view.

Design note. Each depth map is normalised per view (valid = depth > 0 and confidence > conf_min;
0.5/99.5 percentiles of the valid depths -> -1/+1, clipped; invalid pixels = ``fill``) and resized
to the finest scale (long side ``resolution``, sides multiples of 8). W1, W2, W3 are single-level
Haar DWTs (haar.py, pywt's convention) of that map and of its 1/2 and 1/4 area-downsamplings.
Encoders Phi_1..3 (ResNet blocks; Phi_1, Phi_2 resample to the smallest grid by stride-2 convs)
are summed (Eq. 4) into (mu, logvar); Z_wave = mu, 4 channels at 1/4 of the finest scale. The
decoder (SMC residual blocks) predicts the finest-scale Haar bands; IDWT gives the depth. Global
residual paths make the untrained AE equal to bicubic up-sampling of the 1/4-scale map, so what
training adds is detail (model.py). Losses, crops/flips, checkpoint/resume: train.py. Held-out
views (every ``holdout_every``-th) never enter training; their PSNR / high-band error against
bicubic are written into the model index. Files: data.py (I/O, normalisation, view score),
evaluate.py, features.py (Z_wave, selection), figures.py, core.py (``build``: the whole stage).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from runner.context import StageContext, StageInputError

from .core import build
from .train import TrainConfig


@dataclass(frozen=True)
class Params:
    resolution: int = 256
    """Finest scale, long side in px (scales: resolution, /2, /4; Z_wave at /4, as the paper's 64x64x4)."""
    fill: float = 1.0
    """Normalised value given to invalid pixels (valid depths span [-1, 1], near = -1)."""
    conf_min: float = 0.0
    """A pixel is valid when depth > 0 and confidence > conf_min."""
    width: int = 16
    """Base channel width (Phi_1 and the decoder's finest level; x2, x4 on coarser levels)."""
    enc_blocks: int = 1
    """ResNet blocks per resolution in each encoder."""
    dec_blocks: int = 1
    """SMC residual blocks per resolution in the decoder."""
    skip: bool = True
    """Global residual paths (untrained AE = bicubic of the 1/2-scale map; see model.py)."""
    steps: int = 600
    """Training steps."""
    batch: int = 8
    """Crops per step."""
    crop: int = 64
    """Training crop side at the finest scale, px (multiple of 8)."""
    lr: float = 2e-3
    """AdamW peak learning rate (3% warm-up, cosine to 10%)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    ll_weight: float = 1.0
    """Weight of the Gaussian-blurred L1 on the LL band."""
    high_weight: float = 1.0
    """Weight of the Charbonnier loss on LH, HL, HH."""
    kl_weight: float = 1e-5
    """Weight of the per-element KL of the latent to N(0, 1)."""
    blur_sigma: float = 1.0
    """Gaussian blur sigma (px of the LL band) of the LL reconstruction loss; 0 = plain L1."""
    charbonnier_eps: float = 1e-3
    """Charbonnier epsilon."""
    adv_weight: float = 0.0
    """Weight of the optional hinge PatchGAN term (0 = off)."""
    adv_start: int = 0
    """Step from which the adversarial term is used."""
    seed: int = 0
    """Seed of initialisation, crops, flips and latent noise."""
    checkpoint_every: int = 100
    """Steps between training checkpoints in ctx.checkpoint_dir."""
    holdout_every: int = 10
    """Every k-th view (index order, starting at 0) is held out of training for the metrics; 0 = none."""
    select: Literal["all", "top_k", "ids"] = "all"
    """Views the sdf stage should use: all, the top_k by close-up score, or select_ids."""
    select_k: int = 8
    """k for select = top_k."""
    select_ids: tuple[str, ...] = ()
    """View ids for select = ids."""
    pretrain_dirs: tuple[str, ...] = ()
    """Extra depth_set folders (or folders of depth EXRs) to train on; relative to the scene folder."""
    pretrained: str | None = None
    """A wavelet_model folder to load instead of training; relative to the scene folder or absolute."""
    figure_views: int = 3
    """Views shown in the figures."""


def _path(ctx: StageContext, p: str, what: str) -> Path:
    q = Path(p) if Path(p).is_absolute() else ctx.scene.path(p, what)
    if not q.exists():
        raise StageInputError(f"{what}: {p!r} does not exist ({q}); fix the path in scene.yaml or pipeline.yaml")
    return q


def train_config(params: Params) -> TrainConfig:
    keys = TrainConfig.__dataclass_fields__
    return TrainConfig(**{k: getattr(params, k) for k in keys})


def run(ctx: StageContext, params: Params) -> None:
    build(ctx.input("depth"), ctx.input("images") if ctx.has_input("images") else None,
          ctx.output("model"), ctx.output("features"), ctx.output("figures"), train_config(params),
          {"resolution": params.resolution, "fill": params.fill, "conf_min": params.conf_min},
          params.holdout_every, params.select, params.select_k, tuple(params.select_ids), params.figure_views,
          [_path(ctx, p, "wavelet_ae.pretrain_dirs") for p in params.pretrain_dirs],
          _path(ctx, params.pretrained, "wavelet_ae.pretrained") if params.pretrained else None,
          ctx.checkpoint_dir, ctx.device, ctx.log.info, ctx.progress)
