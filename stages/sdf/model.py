"""The wavelet-conditioned triplane SDF network (seed Sec. 3.3, Eq. 4-8) on one code path.

Pieces, all in the unit frame (the scene inside the unit sphere, triplanes over the cube [-1, 1]^3):
- ``sample_planes``: bilinear lookups of three planes xy, xz, yz (``grid_sample``, align_corners=False:
  cell i of R covers [-1 + 2i/R, -1 + 2(i+1)/R]; width axis = first named coordinate).
- ``project_wavelet`` (Eq. 6): splat per-point wavelet features, weighted by |cos| between the pixel ray
  and each plane's normal, as a weighted bilinear average onto the planes. Done once (features frozen).
- ``FusionUNet`` (Eq. 7): shared 2D U-Net psi over the three planes, 4 down / 4 up, then a 1x1 conv.
  The fused plane is ``[F; Z] + conv1x1(psi([F; Z]))`` with the 1x1 conv zero-initialised, so at step 0
  every variant is the same geometric-init sphere and ``no_unet`` is the same path without the residual.
- ``SDFDecoder`` g (Eq. 8): MLP on [PE_6(x); plane features] -> (sdf, feature), geometric sphere init.
- ``ColorHead``: MLP on (x, PE_4(view dir), normal, feature) -> RGB in (0, 1).
Ablations switch channels off (Cw = 0 for no_wavelet, no planes for no_triplane); no copies per variant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes and switches (what ``SDFNetwork`` needs to be rebuilt from its config)."""
    plane_res: int = 64
    plane_channels: int = 16
    wavelet_channels: int = 4           # 0 disables the wavelet branch (no_wavelet)
    use_triplane: bool = True           # False: MLP only (no_triplane)
    use_unet: bool = True               # False: plain concat (no_unet)
    unet_base: int = 12
    pe_freqs: int = 6
    dir_freqs: int = 4
    hidden: int = 64
    sdf_layers: int = 2
    color_hidden: int = 64
    color_layers: int = 2
    feature_dim: int = 32
    init_radius: float = 0.5
    init_variance: float = 0.3


def positional_encoding(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """[N, 3] -> [N, 3 + 6 freqs]: x, sin(2^k x), cos(2^k x) (NeRF encoding, no pi)."""
    out = [x]
    for k in range(freqs):
        out.append(torch.sin(x * (2.0 ** k)))
        out.append(torch.cos(x * (2.0 ** k)))
    return torch.cat(out, -1)


def softplus100(x: torch.Tensor) -> torch.Tensor:
    """softplus(100 x) / 100 with 100 x clamped at -30: no denormal tail (DESIGN: 2x step time)."""
    return F.softplus(torch.clamp(x, min=-0.3), beta=100.0)


_PLANE_AXES = ((0, 1), (0, 2), (1, 2))   # xy, xz, yz: (width coord, height coord)
_PLANE_NORMAL = (2, 1, 0)                # axis normal to each plane: z, y, x


def sample_planes(planes: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Bilinear lookups. planes [3, C, R, R]; x [N, 3] unit frame in [-1, 1] -> [N, 3C] (xy, xz, yz)."""
    grid = torch.stack([x[:, [a, b]] for a, b in _PLANE_AXES], 0)          # [3, N, 2]
    f = F.grid_sample(planes, grid[:, None], mode="bilinear", padding_mode="border",
                      align_corners=False)                                   # [3, C, 1, N]
    return f[:, :, 0].permute(2, 0, 1).reshape(x.shape[0], -1)


def project_wavelet(points: torch.Tensor, feats: torch.Tensor, dirs: torch.Tensor, res: int,
                    eps: float = 1e-8) -> torch.Tensor:
    """Eq. 6 splat. points [N, 3] unit frame; feats [N, Cw]; dirs [N, 3] unit ray directions.

    Each point adds ``|cos(ray, plane normal)| * bilinear weight * feature`` to the four cells around
    its projection on each plane; cells hold the weighted average (0 where nothing landed).
    Returns Z [3, Cw, R, R], same cell layout as ``sample_planes``.
    """
    n, c = feats.shape
    out = torch.zeros(3, c, res * res, dtype=feats.dtype)
    for p, ((a, b), nrm) in enumerate(zip(_PLANE_AXES, _PLANE_NORMAL)):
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


class _Block(nn.Module):
    """3x3 conv + SiLU (one conv per block: the U-Net runs every step, 2 convs cost 40% of a CPU step)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.silu(self.conv1(x))


class FusionUNet(nn.Module):
    """psi (Eq. 7): 4 down / 4 up blocks with skips, then a zero-initialised 1x1 conv (residual)."""

    def __init__(self, channels: int, base: int = 12, depth: int = 4):
        super().__init__()
        chs = [base * min(2 ** i, 4) for i in range(depth + 1)]            # e.g. 12 24 48 48 48
        self.inc = _Block(channels, chs[0])
        self.down = nn.ModuleList([_Block(chs[i], chs[i + 1]) for i in range(depth)])
        self.up = nn.ModuleList([_Block(chs[i + 1] + chs[i], chs[i]) for i in reversed(range(depth))])
        self.out = nn.Conv2d(chs[0], channels, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, C, R, R] (R divisible by 16) -> residual [B, C, R, R]."""
        skips = [self.inc(x)]
        h = skips[0]
        for blk in self.down:
            h = blk(F.avg_pool2d(h, 2))
            skips.append(h)
        skips.pop()
        for blk in self.up:
            s = skips.pop()
            h = blk(torch.cat([F.interpolate(h, scale_factor=2.0, mode="nearest"), s], 1))
        return self.out(h)


class SDFDecoder(nn.Module):
    """g: [PE(x); features] -> [sdf, feature]. Sphere init made exact: sdf = (|x| - radius) + MLP, the
    MLP with IDR's hidden-layer init (PE weights 0) and its sdf output row ~0 at step 0. (IDR's pure
    random-feature sphere is only a noisy star shape at width 64: mean |error| 0.12 measured.)"""

    def __init__(self, feat_in: int, feat_init_mask: torch.Tensor | None, pe_freqs: int, hidden: int,
                 layers: int, feature_dim: int, radius: float):
        super().__init__()
        self.pe_freqs = pe_freqs
        d_in = 3 + 6 * pe_freqs + feat_in
        dims = [d_in] + [hidden] * layers
        self.lins = nn.ModuleList([nn.Linear(dims[i], dims[i + 1]) for i in range(layers)])
        self.last = nn.Linear(hidden, 1 + feature_dim)
        with torch.no_grad():
            for i, lin in enumerate(self.lins):
                nn.init.normal_(lin.weight, 0.0, math.sqrt(2) / math.sqrt(lin.out_features))
                nn.init.zeros_(lin.bias)
                if i == 0:
                    lin.weight[:, 3:3 + 6 * pe_freqs] = 0.0                  # PE starts silent
                    if feat_in and feat_init_mask is not None:
                        lin.weight[:, 3 + 6 * pe_freqs:] *= feat_init_mask[None]
            self.last.weight[0].normal_(0.0, 1e-4)
            self.last.bias[0] = 0.0
        self.radius = radius

    def forward(self, x: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """x [N, 3] unit frame; feat [N, feat_in] -> [N, 1 + feature_dim] (column 0 = sdf)."""
        h = torch.cat([positional_encoding(x, self.pe_freqs), feat], -1)
        for lin in self.lins:
            h = softplus100(lin(h))
        out = self.last(h)
        sphere = torch.linalg.vector_norm(x, dim=-1, keepdim=True) - self.radius
        return torch.cat([out[:, :1] + sphere, out[:, 1:]], -1)


class ColorHead(nn.Module):
    """c(x, d, n, feature) -> RGB in (0, 1) (NeuS 'idr' mode with PE(4) on the view direction)."""

    def __init__(self, feature_dim: int, dir_freqs: int, hidden: int, layers: int):
        super().__init__()
        self.dir_freqs = dir_freqs
        dims = [3 + 3 + 6 * dir_freqs + 3 + feature_dim] + [hidden] * layers + [3]
        self.lins = nn.ModuleList([nn.Linear(dims[i], dims[i + 1]) for i in range(len(dims) - 1)])

    def forward(self, x: torch.Tensor, d: torch.Tensor, n: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        h = torch.cat([x, positional_encoding(d, self.dir_freqs), n, f], -1)
        for i, lin in enumerate(self.lins):
            h = lin(h)
            if i < len(self.lins) - 1:
                h = F.relu(h)
        return torch.sigmoid(h)


class SDFNetwork(nn.Module):
    """Triplane F + projected wavelet planes Z -> U-Net fusion -> g; colour head; NeuS sharpness s."""

    def __init__(self, cfg: ModelConfig, wavelet_planes: torch.Tensor | None = None):
        super().__init__()
        self.cfg = cfg
        c, cw, r = cfg.plane_channels, cfg.wavelet_channels, cfg.plane_res
        self.use_planes = cfg.use_triplane
        if self.use_planes:
            self.planes = nn.Parameter(torch.empty(3, c, r, r).uniform_(-1e-4, 1e-4))
            z = wavelet_planes if (cw and wavelet_planes is not None) else torch.zeros(3, cw, r, r)
            assert z.shape == (3, cw, r, r), (z.shape, (3, cw, r, r))
            self.register_buffer("wavelet_planes", z.float().clone())        # [3, Cw, R, R], frozen
            self.unet = FusionUNet(c + cw, cfg.unet_base) if cfg.use_unet else None
            mask = torch.cat([torch.ones(3, c), torch.zeros(3, cw)], 1).reshape(-1)  # Z weights start 0
            feat_in = 3 * (c + cw)
        else:
            self.planes = None
            self.unet = None
            self.register_buffer("wavelet_planes", torch.zeros(3, 0, 1, 1))
            mask, feat_in = None, 0
        self.sdf = SDFDecoder(feat_in, mask, cfg.pe_freqs, cfg.hidden, cfg.sdf_layers, cfg.feature_dim,
                              cfg.init_radius)
        self.color = ColorHead(cfg.feature_dim, cfg.dir_freqs, cfg.color_hidden, cfg.color_layers)
        self.variance = nn.Parameter(torch.tensor(cfg.init_variance))
        self.bg_color = nn.Parameter(torch.zeros(3))

    # -- planes ----------------------------------------------------------------------------------
    def fused_planes(self) -> torch.Tensor | None:
        """[3, C + Cw, R, R]: [F; Z] (+ U-Net residual). Call once per step (it is differentiable)."""
        if self.planes is None:
            return None
        fz = torch.cat([self.planes, self.wavelet_planes], 1)
        if self.unet is not None:
            fz = fz + self.unet(fz)
        return fz

    def features(self, fused: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        if fused is None:
            return x.new_zeros(x.shape[0], 0)
        return sample_planes(fused, x)

    def sdf_and_feature(self, fused: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] unit frame -> [N, 1 + feature_dim]."""
        return self.sdf(x, self.features(fused, x))

    def sdf_only(self, fused: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] -> sdf [N] (unit-frame distance)."""
        return self.sdf_and_feature(fused, x)[:, 0]

    def inv_s(self) -> torch.Tensor:
        """NeuS sharpness s = exp(10 * variance), clamped to [1, 1e4]."""
        return torch.exp(self.variance * 10.0).clamp(1.0, 1e4)

    def param_groups(self, lr_mlp: float, lr_planes: float) -> list[dict]:
        planes = [self.planes] if self.planes is not None else []
        other = [p for n, p in self.named_parameters() if n != "planes"]
        groups = [{"params": other, "lr": lr_mlp, "base_lr": lr_mlp}]
        if planes:
            groups.append({"params": planes, "lr": lr_planes, "base_lr": lr_planes})
        return groups


class ExportedSDF(nn.Module):
    """Self-contained SDF field for the mesh stage (TorchScript): fused planes baked in as a buffer.

    forward(x [N, 3] unit frame) -> sdf [N] in unit-frame distance.
    """

    def __init__(self, net: SDFNetwork):
        super().__init__()
        with torch.no_grad():
            fused = net.fused_planes()
        self.has_planes = fused is not None
        self.register_buffer("fused", fused.detach().clone() if fused is not None else torch.zeros(3, 1, 1, 1))
        self.decoder = net.sdf

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.has_planes:
            grid = torch.stack([x[:, [0, 1]], x[:, [0, 2]], x[:, [1, 2]]], 0)
            f = F.grid_sample(self.fused, grid[:, None], mode="bilinear", padding_mode="border",
                              align_corners=False)
            feat = f[:, :, 0].permute(2, 0, 1).reshape(x.shape[0], -1)
        else:
            feat = x.new_zeros(x.shape[0], 0)
        return self.decoder(x, feat)[:, 0]
