"""The background model outside the bounding sphere (NeRF++'s inverted sphere, as NeuS w/o mask uses).

A ray that leaves the unit sphere (or passes it by) keeps going through the room, the sky or the
street. ``BackgroundNeRF`` is a small NeRF over the inverted-sphere coordinates of a point x with
|x| >= 1, (x / |x|, 1 / |x|) in the unit ball x [0, 1]: everything out to infinity maps into a bounded
4-D box, so a fixed number of samples, evenly spaced in 1 / |x|, covers it. Along each ray the SDF's
colour is composited in front of the background's: C = C_sdf + (1 - opacity_sdf) C_bg, with C_bg the
NeRF's own alpha composite, closed by the learned constant colour where its transmittance is left.

With ``plane_res`` the trunk also reads, in the colour refinement, a triplane over the contracted
coordinates (mip-NeRF 360's contraction, halved: |x| = 1 lands at radius 0.5, infinity at 1), as
K-Planes and TensoRF model an unbounded scene: a 6-frequency encoding blurs a wallpaper or a brick
wall, which 512^2 planes hold at about a texel per two pixels of a 512 px photo for the part of the
room just behind the sphere.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .planes import sample_planes


def inverted_sphere(x: torch.Tensor) -> torch.Tensor:
    """x [N, 3] (|x| >= 1, unit frame) -> [N, 4]: (x / |x|, 1 / |x|); points inside are clamped to |x| = 1."""
    r = x.norm(dim=-1, keepdim=True).clamp_min(1.0)
    return torch.cat([x / r, 1.0 / r], -1)


def contract(x: torch.Tensor) -> torch.Tensor:
    """x [N, 3] (unit frame) -> [N, 3] in the unit ball: (1 - 1 / (2 |x|)) x / |x| for |x| >= 1 (the
    sphere at radius 0.5, infinity at 1); points inside (never sampled) map to x / 2."""
    r = x.norm(dim=-1, keepdim=True).clamp_min(1.0)
    return x / r * (1.0 - 0.5 / r)


def _encode(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """[N, D] -> [N, D (1 + 2 freqs)]: x, sin(2^k pi x), cos(2^k pi x)."""
    out = [x]
    for k in range(freqs):
        out += [torch.sin(x * (math.pi * 2.0 ** k)), torch.cos(x * (math.pi * 2.0 ** k))]
    return torch.cat(out, -1)


class BackgroundNeRF(nn.Module):
    """density + colour over inverted-sphere coordinates: sigma(PE(x', 1/r)), rgb(feature, PE(dir)).

    With ``plane_res`` > 0, texture planes over the contracted coordinates add to the trunk's first
    pre-activation through a layer that starts at 0. They are read only once ``planes_on`` is set (the
    colour refinement switches them on with the object's appearance planes), so the fit's geometry
    phases are the same computation with or without them, and switching them on changes no render."""

    def __init__(self, hidden: int, layers: int, pos_freqs: int = 6, dir_freqs: int = 4, plane_res: int = 0,
                 plane_channels: int = 8):
        super().__init__()
        self.pos_freqs, self.dir_freqs = pos_freqs, dir_freqs
        dims = [4 * (1 + 2 * pos_freqs)] + [hidden] * layers
        self.trunk = nn.ModuleList([nn.Linear(dims[i], dims[i + 1]) for i in range(layers)])
        self.sigma = nn.Linear(hidden, 1)
        self.rgb = nn.Sequential(nn.Linear(hidden + 3 * (1 + 2 * dir_freqs), hidden // 2), nn.ReLU(),
                                 nn.Linear(hidden // 2, 3))
        # built last, so the MLP draws the same init with or without them
        self.planes = self.plane_in = None
        if plane_res:
            self.planes = nn.Parameter(torch.randn(3, plane_channels, plane_res, plane_res) * 0.1)
            self.plane_in = nn.Linear(3 * plane_channels, hidden)
            nn.init.zeros_(self.plane_in.weight)
            nn.init.zeros_(self.plane_in.bias)
            self.register_buffer("planes_on", torch.zeros((), dtype=torch.bool))

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, 3] unit frame (outside the sphere), d [N, 3] unit -> sigma [N] (>= 0), rgb [N, 3] in (0, 1)."""
        h = _encode(inverted_sphere(x), self.pos_freqs)
        for i, lin in enumerate(self.trunk):
            h = lin(h)
            if i == 0 and self.planes is not None and bool(self.planes_on):
                h = h + self.plane_in(sample_planes(self.planes, contract(x)))
            h = F.relu(h)
        sigma = F.softplus(self.sigma(h)[:, 0] - 1.0)
        rgb = torch.sigmoid(self.rgb(torch.cat([h, _encode(d, self.dir_freqs)], -1)))
        return sigma, rgb


def start_distance(o: torch.Tensor, d: torch.Tensor, far: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """[N] where the background starts along each ray: the sphere's exit, or for a ray that passes the
    sphere by, its closest approach to the centre (never behind the camera)."""
    closest = (-(o * d).sum(-1)).clamp_min(0.0)
    return torch.where(hit, far, closest)


def sample_inverse(t0: torch.Tensor, o: torch.Tensor, d: torch.Tensor, n: int, gen: torch.Generator | None,
                   deterministic: bool) -> torch.Tensor:
    """[N, n] distances beyond t0 [N], evenly spaced in 1 / |x| from the start point's out to 1 / |x| = 0:
    |x(t)| grows with t past the start (it is the exit or the closest approach), so the samples run outward."""
    r0 = (o + d * t0[:, None]).norm(dim=-1).clamp_min(1.0)                     # [N]
    j = torch.full((t0.shape[0], n), 0.5, dtype=t0.dtype, device=t0.device) if deterministic else \
        torch.rand(t0.shape[0], n, generator=gen, dtype=t0.dtype).to(t0.device)
    u = (torch.arange(n, dtype=t0.dtype, device=t0.device) + j) / n           # (0, 1), increasing
    inv_r = (1.0 - u) / r0[:, None]                                             # 1/|x| from 1/r0 down to ~0
    r = 1.0 / inv_r.clamp_min(1e-3)                                            # |x| out to 1000
    # |o + t d| = r  ->  t = -b + sqrt(b^2 - |o|^2 + r^2), the root past the start
    b = (o * d).sum(-1, keepdim=True)
    c = (o * o).sum(-1, keepdim=True)
    t = -b + torch.sqrt((b * b - c + r * r).clamp_min(0.0))
    return torch.maximum(t, t0[:, None])


def render_background(bg: BackgroundNeRF, o: torch.Tensor, d: torch.Tensor, t0: torch.Tensor, n: int,
                      const_rgb: torch.Tensor, gen: torch.Generator | None, deterministic: bool) -> torch.Tensor:
    """Colour [N, 3] of the background along rays o, d [N, 3] beyond t0 [N] (``n`` samples per ray),
    closed by ``const_rgb`` [3] where the NeRF leaves transmittance."""
    N = o.shape[0]
    t = sample_inverse(t0, o, d, n, gen, deterministic)                         # [N, n]
    x = (o[:, None] + d[:, None] * t[..., None]).reshape(-1, 3)
    sigma, rgb = bg(x, d[:, None].expand(N, n, 3).reshape(-1, 3))
    sigma, rgb = sigma.float().reshape(N, n), rgb.float().reshape(N, n, 3)
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], 1e3)], -1)
    alpha = 1.0 - torch.exp(-sigma * delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-7], -1), -1)
    w = alpha * trans[:, :-1]
    return (w[..., None] * rgb).sum(1) + trans[:, -1:] * const_rgb
