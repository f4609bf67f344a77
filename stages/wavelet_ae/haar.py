"""Batched, differentiable single-level 2D Haar fast wavelet transform (forward and inverse).

Convention (identical to ``pywt.dwt2(x, "haar")`` -> ``cA, (cH, cV, cD)``): for each 2x2 block
``[[a, b], [c, d]]`` (rows = y, columns = x)

    LL = (a + b + c + d) / 2      (pywt cA, approximation)
    LH = (a + b - c - d) / 2      (pywt cH, horizontal detail: a change along y)
    HL = (a - b + c - d) / 2      (pywt cV, vertical detail: a change along x)
    HH = (a - b - c + d) / 2      (pywt cD, diagonal detail)

The four sub-bands are stacked as channels in the order LL, LH, HL, HH. The transform is
orthonormal, so ``idwt(dwt(x)) == x`` and ``||dwt(x)|| == ||x||``. Even H and W are required
(the stage resizes maps to multiples of 8, so no padding convention is needed).
"""
from __future__ import annotations

import torch

BANDS = ("LL", "LH", "HL", "HH")


def dwt(x: torch.Tensor) -> torch.Tensor:
    """x [B, C, H, W] -> [B, 4*C, H/2, W/2]; channel 4*c + k is band BANDS[k] of input channel c."""
    if x.dim() != 4 or x.shape[-1] % 2 or x.shape[-2] % 2:
        raise ValueError(f"dwt needs [B, C, H, W] with even H, W; got {tuple(x.shape)}")
    a = x[..., 0::2, 0::2]  # [B, C, H/2, W/2]
    b = x[..., 0::2, 1::2]
    c = x[..., 1::2, 0::2]
    d = x[..., 1::2, 1::2]
    ll = (a + b + c + d) * 0.5
    lh = (a + b - c - d) * 0.5
    hl = (a - b + c - d) * 0.5
    hh = (a - b - c + d) * 0.5
    out = torch.stack([ll, lh, hl, hh], dim=2)  # [B, C, 4, H/2, W/2]
    return out.flatten(1, 2)


def idwt(y: torch.Tensor) -> torch.Tensor:
    """Inverse of ``dwt``: y [B, 4*C, h, w] -> [B, C, 2h, 2w]."""
    if y.dim() != 4 or y.shape[1] % 4:
        raise ValueError(f"idwt needs [B, 4*C, h, w]; got {tuple(y.shape)}")
    B, C4, h, w = y.shape
    y = y.view(B, C4 // 4, 4, h, w)
    ll, lh, hl, hh = y.unbind(2)  # each [B, C, h, w]
    a = (ll + lh + hl + hh) * 0.5
    b = (ll + lh - hl - hh) * 0.5
    c = (ll - lh + hl - hh) * 0.5
    d = (ll - lh - hl + hh) * 0.5
    out = y.new_empty(B, C4 // 4, 2 * h, 2 * w)
    out[..., 0::2, 0::2] = a
    out[..., 0::2, 1::2] = b
    out[..., 1::2, 0::2] = c
    out[..., 1::2, 1::2] = d
    return out


def multiscale_dwt(x: torch.Tensor, levels: int = 3) -> list[torch.Tensor]:
    """The paper's W1..W3: x [B, 1, H, W] resized (2x2 area average) to H, H/2, H/4, one
    single-level DWT each -> [[B, 4, H/2, W/2], [B, 4, H/4, W/4], [B, 4, H/8, W/8]]."""
    out = []
    for k in range(levels):
        if k:
            x = torch.nn.functional.avg_pool2d(x, 2)  # exact INTER_AREA for a factor of 2
        out.append(dwt(x))
    return out
