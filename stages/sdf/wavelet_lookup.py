"""Two further ways for the frozen wavelet features Z_wave to reach the SDF, beside the paper's Eq. 6
splat on the 64^2 triplane (Params ``wavelet_lookup`` and ``wavelet_fine_res``, both off by default).

- ``splat_fine``: the same Eq. 6 splat at a fine resolution (e.g. 256^2, where a cell is ~1 px of a
  256 px view and the Haar high bands are not yet averaged away), plus a coverage channel (how much
  splat weight landed, log-scaled), with rim cells cleaned: cells that got little weight, or that lie
  on the rim of the covered region, are emptied (the probe found speckled outliers there). Read by
  ``sample_planes`` beside the fine levels, not through the U-Net.
- ``PixelWavelet``: our extension of the paper's projection, the pixel-aligned lookup of SparseNeuS,
  PixelNeRF and IBRNet made depth-aware. A query point x is projected into every training view with
  features; view v counts with weight ``conf_v * exp(-((z_v(x) - D_v(u)) / band)^2 / 2)``, where z_v
  is x's camera depth and D_v the prior depth at its pixel: x is near the surface that view saw,
  neither in front of it (free space) nor behind it (occluded). The features are the weighted mean of
  Z_wave(u) over views, ``sum_v w_v Z_v / (sum_v w_v + 0.1)`` (fading to 0 where no view agrees),
  and a coverage channel ``1 - exp(-sum_v w_v)``. The splat keeps where a surface projects on a plane
  but not where along the plane normal; this lookup keeps the position along each ray.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .planes import project_wavelet, standardise_channels


def splat_fine(points: torch.Tensor, feats: torch.Tensor, dirs: torch.Tensor, res: int,
               min_share: float = 0.1) -> torch.Tensor:
    """points [N, 3] unit frame; feats [N, Cw]; dirs [N, 3] unit -> [3, Cw + 1, R, R]: the Eq. 6 splat,
    each channel standardised over the kept cells, then coverage log(1 + weight) / its max.

    A cell is kept when its weight is at least ``min_share`` of the median weight of the covered cells
    and all of its 4-neighbours are covered (one cell of the rim eroded away); others read 0."""
    z, den = project_wavelet(points, feats, dirs, res, with_weights=True)     # [3, Cw, R, R], [3, R, R]
    covered = den > 0
    med = den[covered].median() if bool(covered.any()) else den.new_tensor(0.0)
    eroded = -F.max_pool2d(-covered.float()[:, None], 3, stride=1, padding=1)[:, 0] > 0.5
    keep = covered & (den >= min_share * med) & eroded                       # [3, R, R]
    z = standardise_channels(z, keep[:, None])
    cov = torch.where(keep, torch.log1p(den), 0.0)
    cov = cov / cov.max().clamp_min(1e-6)
    return torch.cat([z, cov[:, None]], 1)


class PixelWavelet(nn.Module):
    """The depth-aware pixel-aligned lookup. Buffers (all frozen, all unit frame):

    - ``proj`` [V, 3, 4]: x -> (gx z, gy z, z) with (gx, gy) the ``grid_sample`` coordinates of the
      view (align_corners=False: -1 and 1 are the image's outer edges) and z the camera depth;
    - ``zmaps`` [V, Cw, h, w]: Z_wave of each view, channels standardised over all views' pixels;
    - ``depth`` [V, 2, H, W]: prior z-depth (0 = unknown) and its confidence.
    Views of other sizes are resampled to the first view's map sizes (the normalised coordinates keep
    each view's own geometry)."""

    def __init__(self, proj: torch.Tensor, zmaps: torch.Tensor, depth: torch.Tensor, band: float):
        super().__init__()
        self.register_buffer("proj", proj.float().clone())
        self.register_buffer("zmaps", zmaps.float().clone())
        self.register_buffer("depth", depth.float().clone())
        self.band = float(band)

    @property
    def out_dim(self) -> int:
        return int(self.zmaps.shape[1]) + 1 if self.proj.shape[0] > 0 else 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] unit frame -> [N, Cw + 1]: visibility-weighted mean Z_wave, coverage in [0, 1)."""
        v = self.proj.shape[0]
        xh = torch.cat([x, torch.ones_like(x[:, :1])], -1)                        # [N, 4]
        q = torch.einsum("vij,nj->vni", self.proj.to(x.dtype), xh)               # [V, N, 3]
        z = q[..., 2]
        g = q[..., :2] / z.clamp_min(1e-3)[..., None]                             # [V, N, 2]
        grid = g[:, None]                                                         # [V, 1, N, 2]
        dc = F.grid_sample(self.depth.to(x.dtype), grid.detach(), mode="nearest", padding_mode="zeros",
                           align_corners=False)[:, :, 0]                          # [V, 2, N]
        d, conf = dc[:, 0], dc[:, 1]
        ok = (d > 0) & (z > 1e-3) & (g.abs() <= 1).all(-1)
        w = torch.where(ok, conf * torch.exp(-0.5 * ((z - d) / self.band) ** 2), torch.zeros_like(z))  # [V, N]
        f = F.grid_sample(self.zmaps.to(x.dtype), grid, mode="bilinear", padding_mode="border",
                          align_corners=False)[:, :, 0]                           # [V, Cw, N]
        ws = w.sum(0)                                                             # [N]
        mean = (f * w[:, None]).sum(0) / (ws + 0.1)                               # [Cw, N]
        cov = 1.0 - torch.exp(-ws)
        return torch.cat([mean, cov[None]], 0).T


def empty_pixel_lookup(channels: int) -> PixelWavelet:
    """A lookup with no views (the variant off): out_dim 0."""
    return PixelWavelet(torch.zeros(0, 3, 4), torch.zeros(0, channels, 1, 1), torch.zeros(0, 2, 1, 1), 1.0)
