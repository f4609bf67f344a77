"""Plane features: the one bilinear lookup rule, the Eq. 6 wavelet splat, and the fine plane levels.

Cell layout everywhere (``grid_sample`` with ``align_corners=False`` and border padding): plane k of
resolution R covers [-1, 1]^2 of its two axes (xy, xz, yz; the first named axis is the width), cell
i spans [-1 + 2i/R, -1 + 2(i+1)/R] and its value sits at the cell centre. ``lookup`` (gathers, used in
training because its second derivative is cheap) and ``sample_planes`` (``grid_sample``, used by the
TorchScript export and gradient-free passes) compute the same function.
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


def sample_planes(planes: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Bilinear lookups. planes [3, C, R, R]; x [N, 3] unit frame in [-1, 1] -> [N, 3C] (xy, xz, yz)."""
    f = F.grid_sample(planes, plane_coords(x)[:, None], mode="bilinear", padding_mode="border",
                      align_corners=False)                                   # [3, C, 1, N]
    return f[:, :, 0].permute(2, 0, 1).reshape(x.shape[0], -1)


def lookup(table: torch.Tensor, res: int, x: torch.Tensor) -> torch.Tensor:
    """The same bilinear lookup as ``sample_planes`` on a table [3 R R, C] (plane k, row v, column u at
    k R^2 + v R + u). x [N, 3] -> [N, 3C]. Differentiable in x and table, twice (Eikonal), and its
    double backward costs a few gathers instead of ``grid_sample``'s generic second derivative."""
    s = ((plane_coords(x).transpose(0, 1) + 1) * (0.5 * res) - 0.5).clamp(0, res - 1)   # [N, 3, 2]
    i0 = torch.floor(s.detach()).clamp(max=res - 2)
    frac = s - i0
    i0 = i0.long()
    base = torch.arange(3, device=x.device).view(1, 3) * (res * res) + i0[..., 1] * res + i0[..., 0]
    idx = torch.stack([base, base + 1, base + res, base + res + 1], -1).reshape(-1)
    g = table.index_select(0, idx).view(x.shape[0], 3, 4, -1)                # [N, 3, 4, C]
    fu, fv = frac[..., 0:1], frac[..., 1:2]
    top = g[:, :, 0] + fu * (g[:, :, 1] - g[:, :, 0])
    bot = g[:, :, 2] + fu * (g[:, :, 3] - g[:, :, 2])
    return (top + fv * (bot - top)).reshape(x.shape[0], -1)


def table_to_planes(table: torch.Tensor, res: int) -> torch.Tensor:
    """[3 R R, C] -> [3, C, R, R] (the layout ``sample_planes`` reads)."""
    return table.reshape(3, res, res, -1).permute(0, 3, 1, 2).contiguous()


def project_wavelet(points: torch.Tensor, feats: torch.Tensor, dirs: torch.Tensor, res: int,
                    eps: float = 1e-8) -> torch.Tensor:
    """Eq. 6 splat. points [N, 3] unit frame; feats [N, Cw]; dirs [N, 3] unit ray directions.

    Each point adds ``|cos(ray, plane normal)| * bilinear weight * feature`` to the four cells around
    its projection on each plane; cells hold the weighted average (0 where nothing landed).
    Returns Z [3, Cw, R, R], same cell layout as ``sample_planes``.
    """
    n, c = feats.shape
    out = torch.zeros(3, c, res * res, dtype=feats.dtype)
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
    return out.reshape(3, c, res, res)


class FineLevels(nn.Module):
    """Multi-resolution learnable planes (K-Planes' multiscale planes) beside the paper's triplane.

    Level l is a table [3 R_l^2, C] read by ``lookup``; its features are scaled by a coarse-to-fine
    weight in [0, 1] (Neuralangelo's progressive levels: a level starts contributing when its weight
    leaves 0). Features start near zero, so an untrained level changes nothing.
    """

    def __init__(self, levels: tuple[int, ...], channels: int):
        super().__init__()
        self.levels = tuple(int(r) for r in levels)
        self.channels = channels
        self.tables = nn.ParameterList([nn.Parameter(torch.empty(3 * r * r, channels).uniform_(-1e-4, 1e-4))
                                        for r in self.levels])

    @property
    def out_dim(self) -> int:
        return 3 * self.channels * len(self.levels)

    def forward(self, x: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """x [N, 3] -> [N, 3 C L]; weights [L] (None = all 1)."""
        out = []
        for i, (t, r) in enumerate(zip(self.tables, self.levels)):
            f = lookup(t, r, x)
            out.append(f if weights is None else f * weights[i])
        return torch.cat(out, -1) if out else x.new_zeros(x.shape[0], 0)

    def planes(self) -> list[torch.Tensor]:
        """The levels as [3, C, R, R] planes (for the export)."""
        return [table_to_planes(t.detach(), r) for t, r in zip(self.tables, self.levels)]
