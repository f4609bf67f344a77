"""Haar wavelet autoencoder on depth at three scales; frozen features Z_wave per view.

Each depth map is normalised per view (valid = depth > 0 and confidence > conf_min;
0.5/99.5 percentiles of the valid depths -> -1/+1, clipped; invalid pixels = ``fill``) and resized
to the finest scale (long side ``resolution``, sides multiples of 8). W1, W2, W3 are single-level
Haar DWTs (haar.py, pywt's convention) of that map and of its 1/2 and 1/4 area-downsamplings.
Encoders Phi_1..3 (ResNet blocks; Phi_1, Phi_2 resample to the smallest grid by stride-2 convs)
are summed (Eq. 4) into (mu, logvar); Z_wave = mu, 4 channels at 1/4 of the finest scale. The
decoder (SMC residual blocks) predicts the finest-scale Haar bands; IDWT gives the depth. Global
residual paths make the untrained AE equal to bicubic up-sampling of the 1/2-scale map, so what
training adds is detail (model.py). Losses, crops/flips, checkpoint/resume: train.py. Held-out
views (the middle one of every ``holdout_every``, the rule the sdf stage uses too) never enter
training; their PSNR / high-band error against bicubic are written into the model index.
Files: params.py, data.py (I/O, normalisation, view score), evaluate.py, features.py (Z_wave,
selection), figures.py, core.py (``build``: the whole stage).
"""
from __future__ import annotations

from runner.context import StageContext

from .core import Folders, build
from .params import Params

__all__ = ["Params", "run"]


def run(ctx: StageContext, params: Params) -> None:
    folders = Folders(ctx.input("depth"), ctx.optional_input("images"), ctx.output("model"), ctx.output("features"),
                      ctx.output("figures"), ctx.checkpoint_dir)
    build(params, folders, pretrain_dirs=[ctx.param_path(p, "wavelet_ae.pretrain_dirs") for p in params.pretrain_dirs],
          pretrained=ctx.param_path(params.pretrained, "wavelet_ae.pretrained") if params.pretrained else None,
          device=ctx.device, log=ctx.log.info, progress=ctx.progress)
