"""Multi-view plane sweep for one reference view, in torch (CPU here, CUDA when present).

Per reference: K source views chosen by viewing angle around the scene centre (a skewed Gaussian
preferring ~10 degrees, like MVSNet's view score); fronto-parallel planes uniform in inverse depth
between the sparse points' depth range; each source is warped per plane (ray-linear homography:
x_s ~ z a(p) + b), 5x5 NCC from box means, the best k source costs averaged, the slice smoothed by a
grey-guided filter, and winner-take-all kept as a running minimum over chunks of planes (with the
neighbouring costs for a parabolic sub-plane fit), so memory never holds the whole volume.
Then a surface-following refinement beats the fronto-parallel floor: the sources are re-warped
with the current (median-smoothed) depth map itself shifted by small inverse-depth offsets, so each
NCC window follows the local slant and curvature, and the best offset is fitted by a parabola again.
With a mask only its bounding box (plus the filter support) is swept. Defaults: 32 planes suffice
because the refinement recovers sub-plane precision (measured: same error as 64 planes, half the time).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from stages.common.cameras import camera_rays

from .ops import GuidedFilter, box_mean, mean_of_smallest, median3
from .params import MAX_ELEMS, Params
from .views import View


def select_sources(views: list[View], ref: int, k: int, center: np.ndarray,
                   theta0: float = 10.0, sigma_lo: float = 5.0, sigma_hi: float = 15.0) -> list[int]:
    """Indices of the k best source views for ``ref``: angle at ``center`` [3] between the camera
    centres near theta0 degrees (skewed Gaussian); views looking away or with no baseline are skipped."""
    r = views[ref]
    dr = r.center - center
    scores = []
    for j, v in enumerate(views):
        if j == ref:
            continue
        ds = v.center - center
        cosang = float(dr @ ds / (np.linalg.norm(dr) * np.linalg.norm(ds) + 1e-12))
        th = float(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
        if th < 0.5 or th > 75.0 or float(r.pose[2, :3] @ v.pose[2, :3]) <= 0:
            continue
        sig = sigma_lo if th < theta0 else sigma_hi
        scores.append((np.exp(-((th - theta0) ** 2) / (2 * sig ** 2)), j))
    scores.sort(reverse=True)
    return [j for _, j in scores[:k]]


def depth_bounds(view: View, z_points: np.ndarray, margin: float, min_points: int = 20) -> tuple[float, float]:
    """(near, far) z-depth: robust range of the view's sparse points widened by ``margin`` (relative),
    or the unit sphere's extent along the camera axis when too few points are seen."""
    if len(z_points) >= min_points:
        lo, hi = np.percentile(z_points, [1, 99])
        return float(lo / (1 + margin)), float(hi * (1 + margin))
    dist = float(np.linalg.norm(view.center))
    return max(dist - 1.0, 0.05 * dist, 1e-3), dist + 1.0


def _gray(img: np.ndarray, device: str) -> torch.Tensor:
    g = torch.from_numpy(img).to(device=device, dtype=torch.float32) / 255.0
    return (g @ torch.tensor([0.299, 0.587, 0.114], device=device))[None, None]  # [1, 1, H, W]


class SweepProblem:
    """Reference + sources prepared once: rays through the reference pixels mapped to every source."""

    def __init__(self, ref: View, sources: list[View], cfg: Params, device: str):
        self.cfg, self.device = cfg, device
        h, w = ref.hw
        self.h, self.w = h, w
        self.ref = _gray(ref.image, device)
        self.src = [_gray(s.image, device) for s in sources]
        r = cfg.ncc_radius
        self.mr = box_mean(self.ref, r)
        self.vr = (box_mean(self.ref ** 2, r) - self.mr ** 2).clamp_min(0)
        self.gf = GuidedFilter(self.ref, cfg.aggregation_radius, cfg.aggregation_eps)
        rays = camera_rays(ref.K, w, h).T  # [3, HW], z = 1
        inv_ref = np.linalg.inv(ref.pose)
        self.ab = []
        for s in sources:
            rel = s.pose @ inv_ref  # src_from_ref
            a = (s.K @ rel[:3, :3] @ rays).reshape(3, 1, h, w)
            b = (s.K @ rel[:3, 3]).reshape(3, 1, 1, 1)
            hs, ws = s.hw
            norm = np.array([2.0 / ws, 2.0 / hs, 1.0]).reshape(3, 1, 1, 1)  # pixels -> grid_sample units
            self.ab.append((torch.tensor(a * norm, dtype=torch.float32, device=device),
                            torch.tensor(b * norm, dtype=torch.float32, device=device)))

    def cost(self, inv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Aggregated matching cost [B, H, W] (1 - NCC, best k sources averaged, guided-filtered) and
        the raw best-k NCC [B, H, W] for inverse-depth maps inv [B, H, W] (unit frame)."""
        cfg, r = self.cfg, self.cfg.ncc_radius
        z = (1.0 / inv.clamp_min(1e-8))[:, None]  # [B, 1, H, W]
        bsz = inv.shape[0]
        costs = []
        grid = torch.empty((bsz, self.h, self.w, 2), device=self.device)
        for (a, b), img in zip(self.ab, self.src):
            zs = torch.addcmul(b[2], z, a[2])                      # source z (x ~ z a + b, ray-linear)
            ok = zs > 1e-6
            rz = zs.clamp_min_(1e-6).reciprocal_()
            for c in range(2):
                grid[..., c] = (torch.addcmul(b[c], z, a[c]) * rz - 1)[:, 0]
            ok &= (grid.abs().amax(-1) <= 1)[:, None]
            warped = F.grid_sample(img, grid.reshape(1, bsz * self.h, self.w, 2), mode="bilinear",
                                   padding_mode="border", align_corners=False).reshape(bsz, 1, self.h, self.w)
            ms = box_mean(warped, r)
            vs = (box_mean(warped * warped, r) - ms * ms).clamp_min_(0)
            cov = box_mean(warped * self.ref, r) - ms * self.mr
            cost = 1 - cov * torch.rsqrt(vs * self.vr + 1e-6)
            costs.append(cost.masked_fill_(~ok, 2.0))
        best = mean_of_smallest(costs, cfg.best_k)  # [B, 1, H, W]
        return self.gf(best)[:, 0], 1 - best[:, 0]

    def chunk_size(self) -> int:
        per = max(1, len(self.src)) * self.h * self.w * 4
        return max(1, min(self.cfg.plane_chunk, MAX_ELEMS // per))

    def wta(self, inv_of, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Winner-take-all over n hypotheses (inv_of(i0, i1) -> [i1-i0, H, W], evenly spaced in index),
        chunked with a running minimum. Returns (sub-hypothesis index [H, W] float, its raw NCC, valid)."""
        h, w, dev = self.h, self.w, self.device
        best = torch.full((h, w), float("inf"), device=dev)
        idx = torch.zeros((h, w), dtype=torch.long, device=dev)
        c_prev = torch.full((h, w), float("nan"), device=dev)
        c_next = torch.full((h, w), float("nan"), device=dev)
        ncc_best = torch.zeros((h, w), device=dev)
        last = torch.full((h, w), float("nan"), device=dev)
        step = self.chunk_size()
        for i0 in range(0, n, step):
            i1 = min(n, i0 + step)
            c, ncc = self.cost(inv_of(i0, i1))
            c_next = torch.where(idx == i0 - 1, c[0], c_next)
            m, j = c.min(0)
            upd = m < best
            ext = torch.cat([last[None], c, torch.full_like(last, float("nan"))[None]], 0)
            jj = j[None]
            best = torch.where(upd, m, best)
            idx = torch.where(upd, j + i0, idx)
            c_prev = torch.where(upd, ext.gather(0, jj)[0], c_prev)
            c_next = torch.where(upd, ext.gather(0, jj + 2)[0], c_next)
            ncc_best = torch.where(upd, ncc.gather(0, jj)[0], ncc_best)
            last = c[-1]
        den = c_prev - 2 * best + c_next
        off = torch.where(torch.isfinite(den) & (den > 1e-9), 0.5 * (c_prev - c_next) / den.clamp_min(1e-9),
                          torch.zeros_like(den)).clamp(-0.5, 0.5)
        return idx.float() + off, ncc_best, best < 1.999


def crop_to_mask(view: View, margin: int) -> tuple[View, tuple[int, int, int, int]]:
    """The view cropped to its mask's bounding box grown by ``margin`` px (K shifted), and the box
    (y0, y1, x0, x1); the whole view when it has no mask."""
    h, w = view.hw
    if view.mask is None or not view.mask.any():
        return view, (0, h, 0, w)
    ys, xs = np.nonzero(view.mask)
    y0, y1 = max(0, ys.min() - margin), min(h, ys.max() + 1 + margin)
    x0, x1 = max(0, xs.min() - margin), min(w, xs.max() + 1 + margin)
    K = view.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return View(view.id, np.ascontiguousarray(view.image[y0:y1, x0:x1]), K, view.pose,
                view.mask[y0:y1, x0:x1]), (y0, y1, x0, x1)


def sweep_view(ref: View, sources: list[View], near: float, far: float, cfg: Params,
               device: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depth [H, W] (unit frame z, 0 where invalid), best-k NCC [H, W], valid [H, W] for one view;
    only the mask's bounding box (plus the filter support) is swept when the view has a mask."""
    full_hw = ref.hw
    ref, (y0, y1, x0, x1) = crop_to_mask(ref, 2 * (cfg.ncc_radius + cfg.aggregation_radius) + 2)
    d, n, v = _sweep(ref, sources, near, far, cfg, device)
    if ref.hw == full_hw:
        return d, n, v
    out = [torch.zeros(full_hw, device=device, dtype=x.dtype) for x in (d, n, v)]
    for o, x in zip(out, (d, n, v)):
        o[y0:y1, x0:x1] = x
    return out[0], out[1], out[2]


def _sweep(ref: View, sources: list[View], near: float, far: float, cfg: Params,
           device: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    prob = SweepProblem(ref, sources, cfg, device)
    h, w = ref.hw
    n = max(2, cfg.num_planes)
    inv_near, inv_far = 1.0 / near, 1.0 / far
    step = (inv_far - inv_near) / (n - 1)

    def planes(i0: int, i1: int) -> torch.Tensor:
        vals = inv_near + step * torch.arange(i0, i1, device=device, dtype=torch.float32)
        return vals[:, None, None].expand(i1 - i0, h, w)

    fidx, ncc, valid = prob.wta(planes, n)
    inv = inv_near + step * fidx
    span = abs(step)
    m = max(3, cfg.refine_hypotheses | 1)
    for it in range(cfg.refine_iters):
        base = median3(inv, valid)
        half = span * 0.5 ** it
        offs = torch.linspace(-half, half, m, device=device)

        def shifted(i0: int, i1: int, base=base, offs=offs) -> torch.Tensor:
            return (base[None] + offs[i0:i1, None, None]).clamp_min(1e-6)

        fi, ncc_r, valid_r = prob.wta(shifted, m)
        inv = torch.where(valid_r, base + offs[0] + (offs[1] - offs[0]) * fi, inv)
        ncc = torch.where(valid_r, ncc_r, ncc)
        valid = valid & valid_r
    lo, hi = min(inv_near, inv_far), max(inv_near, inv_far)
    valid = valid & (inv > lo * 0.98) & (inv < hi * 1.02)
    depth = torch.where(valid, 1.0 / inv.clamp_min(1e-8), torch.zeros_like(inv))
    return depth, ncc, valid
