"""Image operators for the depth stage, in torch so they run on CPU and CUDA alike.

Box sums are separable ``avg_pool2d`` passes with ``count_include_pad=False`` (a window clipped at
the border is averaged over the pixels it covers, like ``cv2.boxFilter`` with normalisation).
The guided filter is He et al.'s (2010) from those box means; the hole filler is an edge-aware
a-trous normalised convolution (positive weights, so it never overshoots).
"""
from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F


_COUNTS: "OrderedDict[tuple, torch.Tensor]" = OrderedDict()  # small LRU: crops differ per view


def _box_sum_1d(x: torch.Tensor, r: int, dim: int) -> torch.Tensor:
    """Sum over the 2r+1 neighbours along dim (-1 or -2), zero outside, by shifted in-place slice
    adds (no padding copies; much faster on CPU than avg_pool2d or conv2d for small windows)."""
    n = x.shape[dim]
    out = x.clone()
    for k in range(1, min(r, n - 1) + 1):
        out.narrow(dim, 0, n - k).add_(x.narrow(dim, k, n - k))
        out.narrow(dim, k, n - k).add_(x.narrow(dim, 0, n - k))
    return out


def box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean over a (2r+1)^2 window of x [B, C, H, W]; windows clipped at the border (like
    ``cv2.boxFilter`` normalised, or avg_pool2d with count_include_pad=False)."""
    if radius <= 0:
        return x
    h, w = x.shape[-2:]
    key = (h, w, radius, x.device, x.dtype)
    if key not in _COUNTS:
        ones = torch.ones((1, 1, h, w), device=x.device, dtype=x.dtype)
        _COUNTS[key] = 1.0 / _box_sum_1d(_box_sum_1d(ones, radius, -1), radius, -2)
        while len(_COUNTS) > 8:
            _COUNTS.popitem(last=False)
    _COUNTS.move_to_end(key)
    return _box_sum_1d(_box_sum_1d(x, radius, -1), radius, -2) * _COUNTS[key]


def mean_of_smallest(costs: list[torch.Tensor], k: int) -> torch.Tensor:
    """Elementwise mean of the k smallest of S same-shaped tensors (partial selection network of
    min/max pairs; ~10x faster than ``topk`` over a small dim on CPU)."""
    a = list(costs)
    k = min(k, len(a))
    for i in range(k):
        for j in range(len(a) - 1, i, -1):
            lo, hi = torch.minimum(a[j - 1], a[j]), torch.maximum(a[j - 1], a[j])
            a[j - 1], a[j] = lo, hi
    out = a[0].clone()
    for t in a[1:k]:
        out += t
    return out / k


class GuidedFilter:
    """Grey-guide guided filter with the guide's statistics computed once.

    guide [1, 1, H, W] in [0, 1]; ``__call__(p)`` filters p [B, 1, H, W] (each slice independently).
    """

    def __init__(self, guide: torch.Tensor, radius: int, eps: float):
        self.r, self.eps, self.I = radius, eps, guide
        self.mean_I = box_mean(guide, radius)
        self.var_I = box_mean(guide * guide, radius) - self.mean_I ** 2

    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        if self.r <= 0:
            return p
        mean_p = box_mean(p, self.r)
        cov_Ip = box_mean(self.I * p, self.r) - self.mean_I * mean_p
        a = cov_Ip / (self.var_I + self.eps)
        b = mean_p - a * self.mean_I
        return box_mean(a, self.r) * self.I + box_mean(b, self.r)


def median3(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """3x3 median of x [H, W] over valid [H, W] pixels (invalid neighbours ignored; invalid stays)."""
    h, w = x.shape
    v = torch.where(valid, x, torch.full_like(x, float("nan")))
    v = F.pad(v[None, None], (1, 1, 1, 1), value=float("nan"))
    patches = F.unfold(v, 3)[0]  # [9, H*W]
    med = torch.nanmedian(patches, dim=0).values.reshape(h, w)
    return torch.where(valid & ~torch.isnan(med), med, x)


def push_pull(value: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Fill pixels of value [H, W] with weight [H, W] == 0 from a weighted image pyramid (push-pull)."""
    if bool((weight > 0).all()) or min(value.shape) <= 1:
        return value
    v, w = (value * weight)[None, None], weight[None, None]
    ws = F.avg_pool2d(w, 2, ceil_mode=True)
    vs = F.avg_pool2d(v, 2, ceil_mode=True) / ws.clamp_min(1e-12)
    coarse = push_pull(vs[0, 0], ws[0, 0])
    up = F.interpolate(coarse[None, None], size=value.shape, mode="bilinear", align_corners=False)[0, 0]
    return torch.where(weight > 0, value, up)


def edge_aware_fill(value: torch.Tensor, known: torch.Tensor, guide: torch.Tensor, todo: torch.Tensor,
                    sigma_color: float = 0.1, levels: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """Fill ``todo`` pixels of value [H, W] from ``known`` [H, W] bool pixels, weighting 3x3 a-trous taps
    (dilation 1, 2, 4, 8) by colour similarity in guide [C, H, W]; what is still empty after that (large
    holes) is filled by push-pull, which has no a-trous lattice artefacts. Returns (value, filled mask)."""
    h, w = value.shape
    val = torch.where(known, value, torch.zeros_like(value))
    have = known.clone()
    out = val.clone()
    filled = torch.zeros_like(known)
    c = guide.shape[0]
    for lev in range(levels):
        need = todo & ~have
        if not bool(need.any()):
            break
        d = 2 ** lev
        taps_v = F.unfold(out[None, None], 3, dilation=d, padding=d)[0]            # [9, HW]
        taps_k = F.unfold(have[None, None].float(), 3, dilation=d, padding=d)[0]   # [9, HW]
        taps_g = F.unfold(guide[None], 3, dilation=d, padding=d)[0].reshape(c, 9, -1)
        diff = ((taps_g - guide.reshape(c, 1, -1)) ** 2).sum(0)                     # [9, HW]
        wgt = taps_k * torch.exp(-diff / (2 * sigma_color ** 2)) + 1e-12 * taps_k
        ws = wgt.sum(0)
        est = (wgt * taps_v).sum(0) / ws.clamp_min(1e-20)
        ok = (need.reshape(-1) & (taps_k.sum(0) > 0)).reshape(h, w)
        out = torch.where(ok, est.reshape(h, w), out)
        have = have | ok
        filled = filled | ok
    rest = todo & ~have
    if bool(rest.any()) and bool(have.any()):
        out = torch.where(rest, push_pull(out, have.float()), out)
        filled = filled | rest
    return out, filled
