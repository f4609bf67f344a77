"""LiteVAE-style wavelet autoencoder for depth maps.

Encoder: three scale-specific ResNet encoders Phi_1..3 read W1 [B,4,H/2,W/2], W2 [B,4,H/4,W/4],
W3 [B,4,H/8,W/8] (Haar bands of the map at H, H/2, H/4). As in the paper (features "extracted at
256, 128, 64", the two larger ones downsampled by 1/4 and 1/2, a 64x64x4 map for 256 px input),
all three land on the smallest scale's image grid [H/4, W/4]: Phi_1 resamples by a learned
stride-2 conv, Phi_2 is already there, Phi_3 upsamples x2 (nearest + conv). Each outputs
(mu, logvar) with 4 + 4 channels and the three are summed (Eq. 4). Z_wave = mu, 4 channels at 1/4
of the finest scale. Decoder: fully convolutional, SMC residual blocks (self-modulated
convolution: StyleGAN2 weight modulation/demodulation whose per-input-channel style is computed
from the feature map itself, LiteVAE's replacement for GroupNorm), one nearest x2 upsampling and a
head predicting the 4 Haar sub-bands at [H/2, W/2]; the inverse DWT gives the depth [B,1,H,W].

Global residual paths (``skip=True``, VDSR-style; our choice to make CPU training converge in
minutes): Phi_2's mu adds its own input W2 (the Haar bands of the 1/2-scale map, already on the
latent grid), and the decoder adds DWT(bicubic_x2(IDWT(z))) to its predicted bands. At init the
AE therefore reproduces bicubic up-sampling of the 1/2-scale depth (the same count of numbers as
Z_wave) and Z_wave's channels read as LL / LH / HL / HH of it (the paper's Figure 9); everything
training adds is detail on top of that.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .haar import dwt, idwt, multiscale_dwt

LATENT = 4  # C of Z_wave (LL, LH, HL, HH in the paper's wording)


class ResBlock(nn.Module):
    """conv3-SiLU-conv3 residual block (last conv zero-initialised: the block starts as identity)."""

    def __init__(self, ch: int):
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=1)
        nn.init.zeros_(self.c2.weight)
        nn.init.zeros_(self.c2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, ch, h, w]
        return x + self.c2(F.silu(self.c1(F.silu(x))))


class ScaleEncoder(nn.Module):
    """Phi_k: stem, ResBlocks, resampling ``resample`` (+1: stride-2 down, 0: none, -1: x2 up),
    ResBlocks, head -> 2*LATENT channels (zero-initialised)."""

    def __init__(self, width: int, blocks: int, resample: int):
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(4, width, 3, padding=1)]
        layers += [ResBlock(width) for _ in range(blocks)]
        ch = width
        if resample == 1:
            layers += [nn.SiLU(), nn.Conv2d(ch, ch * 2, 3, stride=2, padding=1)]
            ch *= 2
        elif resample == -1:
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(ch, ch // 2, 3, padding=1)]
            ch //= 2
        if resample:
            layers += [ResBlock(ch) for _ in range(blocks)]
        layers += [nn.SiLU(), nn.Conv2d(ch, 2 * LATENT, 3, padding=1)]
        nn.init.zeros_(layers[-1].weight)
        nn.init.zeros_(layers[-1].bias)
        self.net = nn.Sequential(*layers)

    def forward(self, w: torch.Tensor) -> torch.Tensor:  # [B, 4, h, w] -> [B, 8, h/2^r, w/2^r]
        return self.net(w)


class SMConv(nn.Module):
    """Self-modulated 3x3 conv: style s = 1 + A(mean_hw x) per input channel, weights w*s,
    demodulated per output channel (implemented as modulating x, which is equivalent)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(cout, cin, 3, 3) / (cin * 9) ** 0.5)
        self.bias = nn.Parameter(torch.zeros(cout))
        self.style = nn.Linear(cin, cin)
        nn.init.zeros_(self.style.weight)
        nn.init.zeros_(self.style.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, cin, h, w] -> [B, cout, h, w]
        s = 1.0 + self.style(x.mean(dim=(2, 3)))  # [B, cin]
        w2 = self.weight.pow(2).sum(dim=(2, 3))   # [cout, cin]
        demod = torch.rsqrt(s.pow(2) @ w2.t() + 1e-8)  # [B, cout]
        y = F.conv2d(x * s[:, :, None, None], self.weight, padding=1)
        return y * demod[:, :, None, None] + self.bias[None, :, None, None]


class SMCBlock(nn.Module):
    """Residual block of two SMC convolutions (learned residual gain starting at 0)."""

    def __init__(self, ch: int):
        super().__init__()
        self.c1, self.c2 = SMConv(ch, ch), SMConv(ch, ch)
        self.gain = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, ch, h, w]
        return x + self.gain * self.c2(F.silu(self.c1(F.silu(x))))


class Decoder(nn.Module):
    """z [B, 4, h, w] -> Haar sub-bands [B, 4, 2h, 2w] (-> depth [B, 1, 4h, 4w] by idwt)."""

    def __init__(self, width: int, blocks: int):
        super().__init__()
        chs = [width * 2, width]
        layers: list[nn.Module] = [nn.Conv2d(LATENT, chs[0], 3, padding=1)]
        for i, ch in enumerate(chs):
            layers += [SMCBlock(ch) for _ in range(blocks)]
            if i < 1:
                layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(ch, chs[i + 1], 3, padding=1)]
        layers += [nn.SiLU(), nn.Conv2d(chs[-1], 4, 3, padding=1)]
        nn.init.zeros_(layers[-1].weight)
        nn.init.zeros_(layers[-1].bias)
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


def bicubic_bands(z: torch.Tensor) -> torch.Tensor:
    """The decoder's fixed path: z read as Haar bands of the 1/2-scale map, [B, 4, h, w] ->
    DWT(bicubic x2 of IDWT(z)) [B, 4, 2h, 2w]."""
    up = F.interpolate(idwt(z), scale_factor=2, mode="bicubic", align_corners=False)  # [B, 1, 4h, 4w]
    return dwt(up)


class WaveletAE(nn.Module):
    """The whole autoencoder; ``config()`` round-trips through ``WaveletAE(**config)``."""

    def __init__(self, width: int = 16, enc_blocks: int = 1, dec_blocks: int = 1, skip: bool = True):
        super().__init__()
        self.cfg = dict(width=width, enc_blocks=enc_blocks, dec_blocks=dec_blocks, skip=skip)
        self.skip = skip
        self.phi = nn.ModuleList([ScaleEncoder(width, enc_blocks, 1), ScaleEncoder(width * 2, enc_blocks, 0),
                                  ScaleEncoder(width * 4, enc_blocks, -1)])
        self.decoder = Decoder(width, dec_blocks)

    def config(self) -> dict:
        return dict(self.cfg)

    def encode_parts(self, depth: torch.Tensor) -> list[torch.Tensor]:
        """depth [B, 1, H, W] (H, W multiples of 8) -> [Phi_k(W_k)] each [B, 8, H/4, W/4]."""
        ws = multiscale_dwt(depth, 3)
        parts = [phi(w) for phi, w in zip(self.phi, ws)]
        if self.skip:
            parts[1] = parts[1] + F.pad(ws[1], (0, 0, 0, 0, 0, LATENT))  # identity W2 into mu_2
        return parts

    def encode(self, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """depth [B, 1, H, W] -> (mu = Z_wave [B, 4, H/4, W/4], logvar [B, 4, H/4, W/4]) (Eq. 4)."""
        s = sum(self.encode_parts(depth))
        return s[:, :LATENT], (s[:, LATENT:] - 8.0).clamp(-16.0, 4.0)  # start with sigma ~ 0.02

    def decode_bands(self, z: torch.Tensor) -> torch.Tensor:  # [B, 4, h, w] -> [B, 4, 2h, 2w]
        out = self.decoder(z)
        return out + bicubic_bands(z) if self.skip else out

    def decode(self, z: torch.Tensor) -> torch.Tensor:  # [B, 4, h, w] -> [B, 1, 4h, 4w]
        return idwt(self.decode_bands(z))

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """Deterministic reconstruction from Z_wave: [B, 1, H, W] -> [B, 1, H, W]."""
        return self.decode(self.encode(depth)[0])


__all__ = ["WaveletAE", "LATENT", "dwt", "idwt"]
