"""The wavelet-conditioned triplane SDF network (the wavelet-SDF paper's Sec. 3.3, Eq. 4-8) with fine
plane levels, on one code path. Built from the stage's frozen ``Params``.

Pieces, all in the unit frame (the scene inside the unit sphere, planes over the cube [-1, 1]^3):
- the paper's triplane F [3, C, R, R] and the projected wavelet planes Z [3, Cw, R, R] (Eq. 6, frozen),
  fused by ``FusionUNet`` psi (Eq. 7): ``[F; Z] + conv1x1(psi([F; Z]))`` with the 1x1 conv
  zero-initialised, so every ablation starts as the same geometric-init sphere and ``no_unet`` is the
  same path without the residual;
- ``FineLevels`` (planes.py): multi-resolution planes (e.g. 128^2, 256^2, 512^2) opened coarse to fine;
  they hold the detail the 64^2 triplane cannot;
- ``SDFDecoder`` g (Eq. 8): MLP on [PE_6(x); triplane features; fine features] -> (sdf, feature),
  exact sphere init;
- ``ColorHead``: MLP on (x, PE_4(view dir), normal, feature) -> RGB in (0, 1); after the fit, the colour
  refinement adds ``AppearancePlanes`` (colour-only planes) to its logits;
- beyond the sphere, a learned colour, or ``BackgroundNeRF`` (background.py) with ``background: nerf``.
Ablations switch channels off (Cw = 0 for no_wavelet, no planes of any level for no_triplane).
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .background import BackgroundNeRF
from .params import Params
from .planes import FineLevels, plane_parts, sample_planes
from .wavelet_lookup import PixelWavelet, empty_pixel_lookup


def encoding_terms(x: torch.Tensor, freqs: int) -> list[torch.Tensor]:
    """[N, 3] -> [x, [N, 6 freqs] sin(2^k x), cos(2^k x) for k = 0 .. freqs - 1] (NeRF encoding, no pi), for
    one ``torch.cat`` with what follows them. One sin and one cos over all frequencies (the same products
    2^k x, so the same values as a loop)."""
    if freqs == 0:
        return [x]
    scale = (2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device))[:, None]   # [F, 1]
    xs = x[:, None, :] * scale                                                     # [N, F, 3]
    sc = torch.stack([torch.sin(xs), torch.cos(xs)], 2)                            # [N, F, 2, 3]
    return [x, sc.reshape(x.shape[0], 6 * freqs)]


def positional_encoding(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """[N, 3] -> [N, 3 + 6 freqs]: x, sin(2^k x), cos(2^k x) (``encoding_terms`` concatenated)."""
    return torch.cat(encoding_terms(x, freqs), -1)


def softplus100(x: torch.Tensor) -> torch.Tensor:
    """A sharp smooth ReLU, x sigmoid(100 x) (SiLU at slope 100: the shape of softplus(100 x) / 100,
    at half its cost here; ``F.softplus(beta=100)`` is ~4x slower than SiLU on this CPU), with x
    clamped at -0.3 so the tail never reaches denormals (they made steps 2x slower)."""
    return F.silu(torch.clamp(x, min=-0.3) * 100.0) * 0.01


class _Block(nn.Module):
    """3x3 conv + SiLU (one conv per block: the U-Net runs every step)."""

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
        """x [B, C, R, R] (R divisible by 16) -> residual [B, C, R, R]. The convolutions run on channels-last
        activations (here 1.5x faster forward + backward than the default layout, the same values to 1e-8)."""
        skips = [self.inc(x.contiguous(memory_format=torch.channels_last))]
        h = skips[0]
        for blk in self.down:
            h = blk(F.avg_pool2d(h, 2))
            skips.append(h)
        skips.pop()
        for blk in self.up:
            s = skips.pop()
            h = blk(torch.cat([F.interpolate(h, scale_factor=2.0, mode="nearest"), s], 1))
        return self.out(h).contiguous()


class SDFDecoder(nn.Module):
    """g: [PE(x); features] -> [sdf, feature]. Sphere init made exact: sdf = (|x| - radius) + MLP, the
    MLP with IDR's hidden-layer init (PE weights 0, wavelet weights 0) and its sdf output row ~0."""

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

    def hidden_state(self, x: torch.Tensor, feat: list[torch.Tensor]) -> torch.Tensor:
        """x [N, 3] unit frame; feat: the feature parts [N, *] that make up feat_in (one cat with the
        encoding) -> the last hidden layer [N, hidden]."""
        h = torch.cat(encoding_terms(x, self.pe_freqs) + feat, -1)
        for lin in self.lins:
            h = softplus100(lin(h))
        return h

    def forward(self, x: torch.Tensor, feat: list[torch.Tensor]) -> torch.Tensor:
        """x [N, 3] unit frame; feat parts [N, *] -> [N, 1 + feature_dim] (column 0 = sdf)."""
        out = self.last(self.hidden_state(x, feat))
        sphere = torch.linalg.vector_norm(x, dim=-1, keepdim=True) - self.radius
        return out + F.pad(sphere, (0, out.shape[1] - 1))          # the sphere on column 0 only

    def sdf(self, x: torch.Tensor, feat: list[torch.Tensor]) -> torch.Tensor:
        """Column 0 of ``forward`` alone -> [N]: only the output layer's sdf row is multiplied (the
        gradient-free surface searches, the Eikonal points and the warm start need no feature)."""
        h = self.hidden_state(x, feat)
        out = F.linear(h, self.last.weight[:1], self.last.bias[:1])[:, 0]
        return out + (torch.linalg.vector_norm(x, dim=-1) - self.radius)


class ColorHead(nn.Module):
    """c(x, d, n, feature) -> RGB in (0, 1) (NeuS 'idr' mode with PE(4) on the view direction)."""

    def __init__(self, feature_dim: int, dir_freqs: int, hidden: int, layers: int):
        super().__init__()
        self.dir_freqs = dir_freqs
        dims = [3 + 3 + 6 * dir_freqs + 3 + feature_dim] + [hidden] * layers + [3]
        self.lins = nn.ModuleList([nn.Linear(dims[i], dims[i + 1]) for i in range(len(dims) - 1)])

    def logits(self, x: torch.Tensor, d: torch.Tensor, n: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """[N, 3] pre-sigmoid colour."""
        h = torch.cat([x, positional_encoding(d, self.dir_freqs), n, f], -1)
        for i, lin in enumerate(self.lins):
            h = lin(h)
            if i < len(self.lins) - 1:
                h = F.relu(h)
        return h

    def forward(self, x: torch.Tensor, d: torch.Tensor, n: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x, d, n, f))


class AppearancePlanes(nn.Module):
    """Colour-only planes [3, C, R, R] and a small MLP on (their features, PE_4(view dir), normal) whose
    output adds to the colour head's logits (TensoRF's appearance planes). They learn in the colour
    refinement only, on the frozen surface, and the geometry never reads them: the colour head alone
    sees the surface through the SDF's feature vector, which holds no pixel-scale texture. The output
    layer starts at 0, so switching them on leaves every render as it was."""

    def __init__(self, res: int, channels: int, dir_freqs: int, hidden: int):
        super().__init__()
        self.dir_freqs = dir_freqs
        self.planes = nn.Parameter(torch.randn(3, channels, res, res) * 0.1)
        self.hidden = nn.Linear(3 * channels + 3 + 6 * dir_freqs + 3, hidden)
        self.out = nn.Linear(hidden, 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, d: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """x [N, 3] unit frame, d [N, 3] unit, n [N, 3] -> logit offsets [N, 3]."""
        h = torch.cat([sample_planes(self.planes, x), positional_encoding(d, self.dir_freqs), n], -1)
        return self.out(F.relu(self.hidden(h)))


class SDFNetwork(nn.Module):
    """Triplane F + projected wavelet planes Z -> U-Net fusion, fine levels -> g; colour head; NeuS s.

    ``wavelet_channels`` is the channel count of Z (0 when the branch is off); ``wavelet_planes``
    [3, Cw, R, R] the frozen splat (zeros when None). Two variants of the wavelet branch (wavelet_lookup.py):
    ``wavelet_fine`` [3, Cw + 1, Rf, Rf], the fine splat with coverage (``p.wavelet_fine``), and
    ``pixel``, the pixel-aligned lookup (``p.wavelet_pixel``); both read beside the planes, their
    decoder weights starting at 0 as Z's do."""

    def __init__(self, p: Params, wavelet_channels: int, wavelet_planes: torch.Tensor | None = None,
                 wavelet_fine: torch.Tensor | None = None, pixel: PixelWavelet | None = None):
        super().__init__()
        self.params = p
        c, r = p.plane_channels, p.plane_res
        self.wavelet_channels = wavelet_channels if p.use_wavelet else 0
        cw = self.wavelet_channels if p.wavelet_splat else 0
        if not p.no_triplane:
            self.planes = nn.Parameter(torch.empty(3, c, r, r).uniform_(-1e-4, 1e-4))
            z = wavelet_planes if (cw and wavelet_planes is not None) else torch.zeros(3, cw, r, r)
            assert z.shape == (3, cw, r, r), (z.shape, (3, cw, r, r))
            self.register_buffer("wavelet_planes", z.float().clone())        # [3, Cw, R, R], frozen
            self.unet = FusionUNet(c + cw, p.unet_base) if not p.no_unet else None
            mask = torch.cat([torch.ones(3, c), torch.zeros(3, cw)], 1).reshape(-1)  # Z weights start 0
        else:
            self.planes = None
            self.unet = None
            self.register_buffer("wavelet_planes", torch.zeros(3, 0, 1, 1))
            mask = torch.zeros(0)
        self.fine = FineLevels(p.fine, p.fine_channels, p.fine_combine == "product")
        self.register_buffer("level_weights", torch.ones(len(p.fine)))      # coarse-to-fine, set by the loop
        rf = p.wavelet_fine
        if wavelet_fine is None or not rf:
            wavelet_fine = torch.zeros(3, self.wavelet_channels + 1 if rf else 0, rf or 1, rf or 1)
        self.register_buffer("wavelet_fine", wavelet_fine.float().clone())  # [3, Cw + 1, Rf, Rf], frozen
        self.pixel = pixel if (p.wavelet_pixel and pixel is not None) else empty_pixel_lookup(self.wavelet_channels)
        mask = torch.cat([mask, torch.ones(self.fine.out_dim), torch.zeros(3 * self.wavelet_fine.shape[1] + self.pixel.out_dim)])
        feat_in = int(mask.numel())
        self.sdf = SDFDecoder(feat_in, mask if feat_in else None, p.pe_freqs, p.hidden, p.sdf_layers,
                              p.feature_dim, p.init_radius)
        self.color = ColorHead(p.feature_dim, p.dir_freqs, p.color_hidden, p.color_layers)
        self.variance = nn.Parameter(torch.tensor(0.3))
        self.bg_color = nn.Parameter(torch.zeros(3))
        # beyond the sphere: a NeRF on the inverted sphere ("nerf"), else the constant colour alone
        self.background = BackgroundNeRF(p.bg_hidden, p.bg_layers, p.bg_freqs, plane_res=p.bg_plane_res,
                                         plane_channels=p.bg_plane_channels) if p.background == "nerf" else None
        # built last, so a fit without it draws the same init as before; switched on by the colour refinement
        self.appearance = AppearancePlanes(p.appearance_res, p.appearance_channels, p.dir_freqs, p.color_hidden) \
            if (p.refine_steps and p.appearance_res) else None
        self.register_buffer("appearance_on", torch.zeros((), dtype=torch.bool))

    # -- planes ----------------------------------------------------------------------------------
    def fused_planes(self) -> torch.Tensor | None:
        """[3, C + Cw, R, R]: [F; Z] (+ U-Net residual). Call once per step (it is differentiable)."""
        if self.planes is None:
            return None
        fz = torch.cat([self.planes, self.wavelet_planes], 1)
        if self.unet is not None:
            fz = fz + self.unet(fz)
        return fz

    def feature_parts(self, fused: torch.Tensor | None, x: torch.Tensor) -> list[torch.Tensor]:
        """x [N, 3] -> the decoder's feature parts [N, *], in order: the fused triplane's three planes (C + Cw
        each), each fine level's (C_fine each, or one product), the fine splat (3 (Cw + 1)), the pixel lookup
        (Cw + 1); the decoder concatenates them once with the encoding."""
        parts = []
        if fused is not None:
            parts += plane_parts(fused, x)
        if self.fine.levels:
            parts += self.fine.parts(x, self.level_weights)
        if self.wavelet_fine.shape[1] > 0:
            parts.append(sample_planes(self.wavelet_fine, x))
        if self.pixel.out_dim > 0:
            parts.append(self.pixel(x))
        return parts

    def sdf_and_feature(self, fused: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] unit frame -> [N, 1 + feature_dim]."""
        return self.sdf(x, self.feature_parts(fused, x))

    def sdf_only(self, fused: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] -> sdf [N] (unit-frame distance)."""
        return self.sdf.sdf(x, self.feature_parts(fused, x))

    def radiance(self, x: torch.Tensor, d: torch.Tensor, n: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """Colour [N, 3] in (0, 1) at x [N, 3] seen along d [N, 3] with normal n [N, 3] and SDF feature
        f [N, feature_dim]: the colour head, plus the appearance planes once the refinement has switched them on."""
        h = self.color.logits(x, d, n, f)
        if self.appearance is not None and bool(self.appearance_on):
            h = h + self.appearance(x, d, n)
        return torch.sigmoid(h)

    def texture_on(self) -> None:
        """Switch on what only the colour refinement trains: the appearance planes and the background's
        texture planes (both start silent, so no render changes at the switch)."""
        self.appearance_on.fill_(True)
        if self.background is not None and self.background.planes is not None:
            self.background.planes_on.fill_(True)

    def inv_s(self) -> torch.Tensor:
        """NeuS sharpness s = exp(10 * variance), clamped to [1, 1e4]."""
        return torch.exp(self.variance * 10.0).clamp(1.0, 1e4)

    def geometry_parameters(self) -> list[nn.Parameter]:
        """Everything but the colour head, the appearance planes and the background: the SDF, its planes and U-Net, and s."""
        colour = {id(t) for m in (self.color, self.background, self.appearance) if m is not None for t in m.parameters()}
        return [t for t in self.parameters() if id(t) not in colour and t is not self.bg_color]

    def param_groups(self, p: Params) -> list[dict]:
        """Adam groups: the SDF MLP/U-Net/s at lr_mlp, the triplane at lr_planes, the fine levels at
        lr_fine (these three are ``geometry``), the colour head and background at lr_mlp."""
        coarse = [self.planes] if self.planes is not None else []
        fine = list(self.fine.parameters())
        geo = {id(t) for t in self.geometry_parameters()}
        ids = {id(t) for t in coarse + fine}
        other = [t for t in self.parameters() if id(t) not in ids and id(t) in geo]
        app = [self.appearance.planes] if self.appearance is not None else []
        if self.background is not None and self.background.planes is not None:
            app.append(self.background.planes)         # the background's texture planes: the appearance planes' lr
        colour = [t for t in self.parameters() if id(t) not in geo and not any(t is a for a in app)]
        groups = [{"params": other, "lr": p.lr_mlp, "base_lr": p.lr_mlp, "name": "mlp", "geometry": True},
                  {"params": colour, "lr": p.lr_mlp, "base_lr": p.lr_mlp, "name": "color", "geometry": False}]
        if app:
            groups.append({"params": app, "lr": p.lr_appearance, "base_lr": p.lr_appearance, "name": "appearance",
                           "geometry": False})
        if coarse:
            groups.append({"params": coarse, "lr": p.lr_planes, "base_lr": p.lr_planes, "name": "planes", "geometry": True})
        if fine:
            groups.append({"params": fine, "lr": p.lr_fine, "base_lr": p.lr_fine, "name": "fine", "geometry": True})
        return groups


class _FrozenPlanes(nn.Module):
    """One fine level of the export: planes [3, C, R, R] as a buffer."""

    def __init__(self, planes: torch.Tensor):
        super().__init__()
        self.register_buffer("planes", planes.detach().clone())


class ExportedSDF(nn.Module):
    """Self-contained SDF field for the mesh stage (TorchScript): fused and fine planes baked in.

    forward(x [N, 3] unit frame) -> sdf [N] in unit-frame distance. Lookups by ``grid_sample``, the
    same bilinear rule as the training gathers.
    """

    def __init__(self, net: SDFNetwork):
        super().__init__()
        with torch.no_grad():
            fused = net.fused_planes()
        self.has_planes = fused is not None
        self.register_buffer("fused", fused.detach().clone() if fused is not None else torch.zeros(3, 1, 1, 1))
        self.fine = nn.ModuleList([_FrozenPlanes(pl) for pl in net.fine.level_planes()])
        self.register_buffer("level_weights", net.level_weights.detach().clone())
        self.product = net.fine.product
        self.channels = net.fine.channels
        self.register_buffer("wavelet_fine", net.wavelet_fine.detach().clone())
        self.pixel = net.pixel
        self.has_pixel = net.pixel.out_dim > 0
        self.decoder = net.sdf

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats: list[torch.Tensor] = []
        if self.has_planes:
            feats += plane_parts(self.fused, x)
        i = 0
        for lvl in self.fine:
            f = plane_parts(lvl.planes, x)
            if self.product:
                f = [f[0] * f[1] * f[2] - 1.0]
            feats += [g * self.level_weights[i] for g in f]
            i += 1
        if self.wavelet_fine.shape[1] > 0:
            feats.append(sample_planes(self.wavelet_fine, x))
        if self.has_pixel:
            feats.append(self.pixel(x))
        return self.decoder.sdf(x, feats)
