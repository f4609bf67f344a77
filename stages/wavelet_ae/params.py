"""The wavelet_ae stage's params: passed as they are to the core, the training loop and the readers."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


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
    """Global residual paths (the untrained AE equals bicubic up-sampling of the 1/2-scale map)."""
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
    """The middle view of every block of k (index i with i % k == k // 2) is held out of training; 0 = none."""
    select: Literal["all", "top_k", "ids"] = "all"
    """Views the sdf stage should use: all, the top_k by close-up score, or select_ids."""
    select_k: int = 8
    """k for select = top_k."""
    select_ids: tuple[str, ...] = ()
    """View ids for select = ids."""
    pretrain_dirs: tuple[str, ...] = ()
    """Extra depth_set folders (or folders of depth EXRs) to train on; absolute, or relative to the scene folder (then the repository)."""
    pretrained: str | None = None
    """A wavelet_model folder to load instead of training; absolute, or relative to the scene folder (then the repository)."""
    figure_views: int = 3
    """Views shown in the figures."""
