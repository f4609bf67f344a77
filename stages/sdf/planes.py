"""Plane features: the one bilinear lookup rule, the Eq. 6 wavelet splat, and the fine plane levels.

Cell layout everywhere (``grid_sample`` with ``align_corners=False`` and border padding): plane k of
resolution R covers [-1, 1]^2 of its two axes (xy, xz, yz; the first named axis is the width), cell
i spans [-1 + 2i/R, -1 + 2(i+1)/R] and its value sits at the cell centre. ``plane_parts`` (and
``sample_planes``, its parts concatenated) is the one lookup (training, export, gradient-free passes);
``grid_sample``'s kernels, double backward included, measured 1.6-2x faster here than the same
bilinear rule written as gathers.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

PLANE_AXES = ((0, 1), (0, 2), (1, 2))   # xy, xz, yz: (width coord, height coord)
PLANE_NORMAL = (2, 1, 0)                # axis normal to each plane: z, y, x


def plane_coords(x: torch.Tensor) -> torch.Tensor:
    """x [N, 3] unit frame -> [3, N, 2] coordinates on the xy, xz, yz planes."""
    return torch.stack([x[:, [0, 1]], x[:, [0, 2]], x[:, [1, 2]]], 0)          # the PLANE_AXES order


def plane_parts(planes: torch.Tensor, x: torch.Tensor) -> list[torch.Tensor]:
    """Bilinear lookups. planes [3, C, R, R]; x [N, 3] unit frame in [-1, 1] -> [N, C] per plane (xy, xz,
    yz), strided views of grid_sample's [3, C, 1, N] output: ``torch.cat`` with the other parts reads
    them once (a reshape first would copy them twice)."""
    f = F.grid_sample(planes, plane_coords(x)[:, None], mode="bilinear", padding_mode="border",
                      align_corners=False)                                   # [3, C, 1, N]
    return [f[k, :, 0].t() for k in range(planes.shape[0])]


def sample_planes(planes: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Bilinear lookups. planes [3, C, R, R]; x [N, 3] unit frame in [-1, 1] -> [N, 3C] (xy, xz, yz)."""
    return torch.cat(plane_parts(planes, x), -1)


def standardise_channels(x: torch.Tensor, keep: torch.Tensor, zero_outside: bool = True) -> torch.Tensor:
    """x [A, C, ...], keep [A, 1, ...] bool -> each channel minus its mean over the kept entries, over
    their std (left as it is with fewer than 2 kept entries); 0 outside ``keep`` with ``zero_outside``."""
    out = x.clone()
    for c in range(x.shape[1]):
        xc = x[:, c:c + 1]
        vals = xc[keep]
        if vals.numel() > 1:
            xc = (xc - vals.mean()) / (vals.std() + 1e-6)
        out[:, c:c + 1] = torch.where(keep, xc, 0.0) if zero_outside else xc
    return out


def project_wavelet(points: torch.Tensor, feats: torch.Tensor, dirs: torch.Tensor, res: int,
                    eps: float = 1e-8, with_weights: bool = False):
    """Eq. 6 splat. points [N, 3] unit frame; feats [N, Cw]; dirs [N, 3] unit ray directions.

    Each point adds ``|cos(ray, plane normal)| * bilinear weight * feature`` to the four cells around
    its projection on each plane; cells hold the weighted average (0 where nothing landed).
    Returns Z [3, Cw, R, R], same cell layout as ``sample_planes`` (and, ``with_weights``, the
    summed weight of each cell [3, R, R]).
    """
    n, c = feats.shape
    out = torch.zeros(3, c, res * res, dtype=feats.dtype)
    dens = torch.zeros(3, res * res, dtype=feats.dtype)
    for p, ((a, b), nrm) in enumerate(zip(PLANE_AXES, PLANE_NORMAL)):
        w_cos = dirs[:, nrm].abs()                                          # [N]
        u = (points[:, a] + 1) * 0.5 * res - 0.5                            # continuous cell coords
        v = (points[:, b] + 1) * 0.5 * res - 0.5
        u0, v0 = torch.floor(u), torch.floor(v)
        num = torch.zeros(res * res, c, dtype=feats.dtype)
        den = torch.zeros(res * res, dtype=feats.dtype)
        for du in (0, 1):
            for dv in (0, 1):
                ui, vi = u0 + du, v0 + dv
                wb = (1 - (u - ui).abs()) * (1 - (v - vi).abs())
                ok = (ui >= 0) & (ui < res) & (vi >= 0) & (vi < res) & (wb > 0)
                idx = (vi[ok] * res + ui[ok]).long()
                w = (w_cos * wb)[ok]
                num.index_add_(0, idx, feats[ok] * w[:, None])
                den.index_add_(0, idx, w)
        out[p] = (num / den.clamp_min(eps)[:, None]).T * (den > eps)
        dens[p] = den * (den > eps)
    z = out.reshape(3, c, res, res)
    return (z, dens.reshape(3, res, res)) if with_weights else z


class FineLevels(nn.Module):
    """Multi-resolution learnable planes (K-Planes' multiscale planes) beside the paper's triplane.

    Level l is a [3, C, R_l, R_l] parameter read by ``sample_planes``; its features are scaled by a
    coarse-to-fine weight in [0, 1] (Neuralangelo's progressive levels: a level starts contributing
    when its weight leaves 0). Features start near zero, so an untrained level changes nothing.
    """

    def __init__(self, levels: tuple[int, ...], channels: int, product: bool = False):
        super().__init__()
        self.levels = tuple(int(r) for r in levels)
        self.channels = channels
        self.product = product
        base = 1.0 if product else 0.0
        self.planes = nn.ParameterList([nn.Parameter(torch.empty(3, channels, r, r).uniform_(base - 1e-4, base + 1e-4))
                                        for r in self.levels])

    @property
    def out_dim(self) -> int:
        return (1 if self.product else 3) * self.channels * len(self.levels)

    def parts(self, x: torch.Tensor, weights: torch.Tensor | None = None) -> list[torch.Tensor]:
        """x [N, 3] -> per level [N, C] for each of xy, xz, yz, or one [N, C] with ``product`` (K-Planes' Hadamard
        product of the three planes, minus 1 so an untrained level reads ~0); weights [L]."""
        out = []
        for i, pl in enumerate(self.planes):
            f = plane_parts(pl, x)
            if self.product:
                f = [f[0] * f[1] * f[2] - 1.0]
            out += f if weights is None else [g * weights[i].to(g.dtype) for g in f]
        return out

    def level_planes(self) -> list[torch.Tensor]:
        """The levels as detached [3, C, R, R] tensors (for the export)."""
        return [pl.detach() for pl in self.planes]
