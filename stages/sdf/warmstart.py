"""Geometric warm start: fit the SDF to what the confident depth maps already say, before rendering.

1. ``fuse_tsdf``: Open3D's ``UniformTSDFVolume`` (the classical peer's fusion, here over the unit
   cube [-1, 1]^3) integrates the training views' depth maps, foreground-masked and
   confidence-thresholded. Voxels carry a truncated signed distance in [-1, 1] (truncation units)
   and a weight; weight 0 means no view saw the voxel in front of, or near, a surface.
   Every voxel gets a value to regress to: the TSDF where some depth observed it; elsewhere, with
   masks that outline the object, +1 where the masks' background rays pass (a second integration of
   those rays at a depth beyond the sphere: the visual hull), else -1 (solid: behind every surface
   seen). With ``tsdf_hull_views`` the masks carve the fused band too: an observed voxel that enough
   views see on (eroded) background is free, whatever a fattened depth map said. With
   ``tsdf_open_free`` an unobserved voxel from which enough axis directions reach the masks' free
   space is free too (``open_directions``). With ``tsdf_free_views`` a voxel inside the visual hull that
   fewer views see free beyond the band counts as unobserved (an overshooting depth pixel's streak).
   With a background model (no outlining masks) a second integration of the confident depth pixels'
   rays marks what some view looks at: unobserved voxels there lie behind a seen surface (-1), while
   voxels no view looks at stay free (+1), so the field does not close into a ball at the sphere where
   no camera looks.
3. ``warm_targets``: each warm-start step draws points near the fused surface (jittered band voxels)
   and uniformly in the sphere; targets are the trilinear sign volume times the truncation.
   The loss (train.py) is L1 to the targets where |target| < truncation, a hinge beyond it
   (f >= trunc outside, f <= -trunc inside), plus the Eikonal term.
The rendering loop then refines a surface instead of discovering one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from stages.common.cameras import project
from .params import Params
from .rays import RayData, view_pixels


@dataclass
class TSDFVolume:
    """A fused volume over [-1, 1]^3 with voxel centres at -1 + (i + 0.5) * voxel, indexed [z, y, x]."""
    values: torch.Tensor          # [R, R, R] target in [-1, 1] (truncation units) everywhere
    observed: torch.Tensor        # [R, R, R] 1.0 where some depth observed the voxel, else 0.0
    band: torch.Tensor            # [M, 3] long (x, y, z) voxel indices with |TSDF| < 1, observed
    core: torch.Tensor            # [M', 3] the band voxels within ~1.5 voxels of the fused surface
    voxel: float                  # unit-frame voxel size
    trunc: float                  # unit-frame truncation distance
    views: int                    # views fused
    observed_share: float         # share of voxels with weight > 0
    floor: torch.Tensor | None = None   # [R, R, R] where a voxel is only known to be inside: how deep at least


Fusion = Literal["surface", "carve", "hull", "reach"]
"""What one integration fuses: the confident depth (surface); the masks' background pixels at a depth
beyond the sphere, so their rays mark free space (carve: the visual hull; hull: the same with the
background eroded, whose weight counts the views that carve a voxel); or the confident depth pixels at
a depth beyond the sphere, so their rays mark what some view looks at (reach)."""


def _integrate(data: RayData, res: int, trunc: float, conf_min: float, mode: Fusion, erode: int = 0
               ) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Open3D UniformTSDFVolume over [-1, 1]^3 of the training views -> (tsdf, weight) [R, R, R]
    ([z, y, x]) and the views integrated; ``mode`` says which pixels at which depth (``Fusion``)."""
    import open3d as o3d
    vol = o3d.pipelines.integration.UniformTSDFVolume(
        length=2.0, resolution=res, sdf_trunc=trunc,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=[-1.0, -1.0, -1.0])
    used = 0
    for v in data.train_views:
        z = _fusion_depth(data, v, conf_min, mode, erode)
        if z is None:
            continue
        h, w = z.shape
        K = data.K[v].double().numpy()
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.zeros((h, w, 3), np.uint8)), o3d.geometry.Image(z),
            depth_scale=1.0, depth_trunc=1e6, convert_rgb_to_intensity=False)
        # our pixel centres sit at +0.5, Open3D's at integers
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
        vol.integrate(rgbd, intr, data.cam[v].double().numpy())
        used += 1
    tw = np.asarray(vol.extract_volume_tsdf(), np.float32).reshape(res, res, res, 2)   # [x, y, z, (tsdf, w)]
    tw = np.ascontiguousarray(tw.transpose(2, 1, 0, 3))
    return torch.from_numpy(tw[..., 0].copy()), torch.from_numpy(tw[..., 1].copy()), used


def fuse_tsdf(data: RayData, p: Params) -> TSDFVolume:
    """The training views' confident, foreground depth fused into a TSDF (Open3D) -> TSDFVolume.

    Voxels no depth observed are solid (-1) unless the masks' background rays carve them (+1), or,
    with the background model, unless no confident depth ray reaches them (+1). Either runs as a
    second integration so it never biases the fused distances."""
    res = p.tsdf_voxels
    voxel = 2.0 / res
    trunc = p.tsdf_trunc_voxels * voxel
    tsdf, weight, used = _integrate(data, res, trunc, p.tsdf_conf_min, "surface")
    observed = weight > 0
    unseen = torch.full_like(tsdf, -1.0)
    if p.background == "nerf":
        _, reached, _ = _integrate(data, res, trunc, p.tsdf_conf_min, "reach")
        unseen = torch.where(reached > 0, -1.0, 1.0)
    elif data.mask is not None:
        _, carved, _ = _integrate(data, res, trunc, p.tsdf_conf_min, "carve")
        unseen = torch.where(carved > 0, 1.0, -1.0)
        if p.tsdf_free_views > 0:
            # inside the visual hull, free space beyond the band that few views saw is a depth that
            # overshot: no other view speaks there (they see it more than the truncation behind their
            # surface), so one bad pixel would hollow a streak (the cow: 331k such voxels inside its
            # body with weight < 3, against 8k outside it)
            doubt = observed & (tsdf >= 0.999) & (carved <= 0) & (weight < p.tsdf_free_views)
            observed = observed & ~doubt
        if p.tsdf_open_free > 0:
            # open: enough directions reach the masks' free space (the visual hull's outside). A direction
            # that leaves through a gap of the fused band into space the depth saw free does not count:
            # where the plane sweep failed (flat texture) the band is full of gaps, and counting those
            # hollowed the cow's body (99 % of 341k opened voxels lay inside it)
            unknown = ~observed & (unseen < 0)
            opened = open_directions(unknown, ~observed & (unseen > 0)) >= p.tsdf_open_free
            unseen = torch.where(unknown & opened, 1.0, unseen)
    values = torch.where(observed, tsdf.clamp(-1, 1), unseen)
    if p.tsdf_hull_views > 0 and data.mask is not None and p.background != "nerf":
        _, hull, _ = _integrate(data, res, trunc, p.tsdf_conf_min, "hull", p.tsdf_hull_erode_px)
        values = torch.where(observed & (hull >= p.tsdf_hull_views), 1.0, values)
    floor = None
    if 0 < p.tsdf_behind_voxels < p.tsdf_trunc_voxels:
        values, observed, floor = _refuse_behind(data, values, observed, voxel, trunc,
                                                 p.tsdf_behind_voxels * voxel, p.tsdf_conf_min)
    band_zyx = torch.nonzero(observed & (values.abs() < 1.0))
    core_zyx = torch.nonzero(observed & (values.abs() < 1.5 / p.tsdf_trunc_voxels))
    return TSDFVolume(values=values, observed=observed.float(), band=band_zyx.flip(1), core=core_zyx.flip(1),
                      voxel=voxel, trunc=trunc, views=used, observed_share=float(observed.float().mean()),
                      floor=floor)


def open_directions(unknown: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """For each voxel of a [R, R, R] grid, in how many of the six axis directions the first voxel that
    is not ``unknown`` is ``free`` or lies past the grid's edge -> int [R, R, R] (0-6). Unknown voxels
    walled in by known non-free voxels (the inside of a fused surface) count 0."""
    label = np.where(unknown.numpy(), -1, 1 + free.numpy().astype(np.int32)).astype(np.int32)  # -1 / 1 known / 2 free
    count = np.zeros(label.shape, np.int8)
    for dim in range(3):
        pos = np.arange(label.shape[dim], dtype=np.int32).reshape([-1 if i == dim else 1 for i in range(3)])
        for flip in (False, True):
            lab = np.flip(label, dim) if flip else label
            last = np.maximum.accumulate(np.where(lab < 0, -1, pos * 4 + lab), axis=dim)  # nearest known before
            hit = (last < 0) | (last % 4 == 2)                       # ... none (the edge), or a free one
            count += np.flip(hit, dim) if flip else hit
    return torch.from_numpy(count)


def _refuse_behind(data: RayData, values: torch.Tensor, observed: torch.Tensor, voxel: float, trunc: float,
                   behind: float, conf_min: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The observed band voxels fused again, each view speaking only up to ``behind`` (unit frame) behind
    its depth instead of the whole truncation: past the far side of a part thinner than the band, the
    view that sees the near side no longer says "inside" against the views that see that voxel free.
    A voxel every view sees deeper than ``behind`` is only known to be inside: it leaves the fused band
    and its floor says how deep it is at least. -> (values, observed, floor [R, R, R] unit frame)."""
    zyx = torch.nonzero(observed & (values.abs() < 1.0))                 # [M, 3] band voxels
    x = (zyx.flip(1).double().numpy() + 0.5) * voxel - 1.0               # [M, 3] centres, unit frame
    total, count = np.zeros(len(x)), np.zeros(len(x))
    for v in data.train_views:
        z = _fusion_depth(data, v, conf_min, "surface")
        if z is None:
            continue
        uv, zc = project(x, data.K[v].double().numpy(), data.cam[v].double().numpy())
        u, w = np.floor(uv).astype(np.int64).T, z.shape                  # pixel centres at +0.5
        inside = (zc > 0) & (u[0] >= 0) & (u[0] < w[1]) & (u[1] >= 0) & (u[1] < w[0])
        zp = np.zeros_like(zc)
        zp[inside] = z[u[1][inside], u[0][inside]]
        sdf = zp - zc                                                    # along the view's z, as Open3D
        speak = inside & (zp > 0) & (sdf >= -behind)
        total += np.where(speak, np.minimum(sdf / trunc, 1.0), 0.0)
        count += speak
    total, count = torch.from_numpy(total), torch.from_numpy(count)
    idx = tuple(zyx.T)
    floor = torch.zeros_like(values)
    values, observed = values.clone(), observed.clone()
    seen = count > 0
    values[idx] = torch.where(seen, total / count.clamp(min=1), -1.0).float()
    observed[idx] = seen
    floor[idx] = torch.where(seen, 0.0, behind).float()
    return values, observed, floor


def _fusion_depth(data: RayData, v: int, conf_min: float, mode: Fusion, erode: int = 0) -> np.ndarray | None:
    """[H, W] float32 z-depth to integrate for view v (0 = skipped), as ``mode`` says (``erode``: pixels
    the background shrinks by for ``hull``). None: nothing."""
    sel = view_pixels(data, v)
    h, w = data.sizes[v]
    centre = -(data.cam[v, :3, :3].T @ data.cam[v, :3, 3])
    beyond = float(centre.norm()) + 2.0          # past the unit sphere along every ray of the view
    if mode in ("carve", "hull"):
        keep = data.mask[sel] == 0
        if mode == "hull" and erode > 0:
            keep = torch.from_numpy(ndimage.binary_erosion(keep.reshape(h, w).numpy(), iterations=erode,
                                                           border_value=1).reshape(-1))
        z = torch.full_like(data.mask[sel], beyond)
    else:
        z = data.depth[sel]
        keep = z > 0
        if data.conf is not None:
            keep &= data.conf[sel] >= conf_min
        if data.mask is not None:
            keep &= data.mask[sel] > 0.5
        if mode == "reach":
            z = torch.full_like(z, beyond)
    if not bool(keep.any()):
        return None
    return torch.where(keep, z, torch.zeros_like(z)).reshape(h, w).numpy().astype(np.float32)


def sample_volume(vol: TSDFVolume, x: torch.Tensor, what: str = "values") -> torch.Tensor:
    """Trilinear ``values`` (truncation units) or ``observed`` share of the volume at x [N, 3] -> [N]."""
    g = x.view(1, -1, 1, 1, 3)
    out = F.grid_sample(getattr(vol, what)[None, None], g, mode="bilinear", padding_mode="border",
                        align_corners=False)
    return out.view(-1)


def warm_targets(vol: TSDFVolume, n: int, gen: torch.Generator, band_share: float = 0.75
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points [n, 3] (voxels near the fused surface and across the band, jittered within a voxel, and
    uniform in the unit ball), their targets [n] in unit-frame distance (TSDF x truncation, saturating
    at +-truncation) and whether the target is a fused distance [n] bool (all 8 voxels around the
    point observed) or only a sign. Two thirds of the band points come from the core voxels within
    ~1.5 voxels of the surface: the zero crossing is what the mesh keeps."""
    nb = int(n * band_share) if vol.band.shape[0] else 0
    nc = (2 * nb) // 3 if vol.core.shape[0] else 0
    pick = torch.cat([vol.core[torch.randint(0, max(vol.core.shape[0], 1), (nc,), generator=gen)],
                      vol.band[torch.randint(0, max(vol.band.shape[0], 1), (nb - nc,), generator=gen)]]).float()
    xb = (pick + torch.rand(nb, 3, generator=gen)) * vol.voxel - 1.0
    xu = torch.randn(n - nb, 3, generator=gen)
    xu = xu / xu.norm(dim=-1, keepdim=True) * torch.rand(n - nb, 1, generator=gen) ** (1 / 3)
    x = torch.cat([xb, xu], 0)
    return x, sample_volume(vol, x) * vol.trunc, sample_volume(vol, x, "observed") > 0.999


def hinge_depth(vol: TSDFVolume, x: torch.Tensor) -> torch.Tensor | None:
    """How far from zero the hinge holds f at points x [N, 3] off the fused band: the truncation, or where
    a voxel is only known to be inside (``floor``), that depth -> [N] on x's device; None without a floor
    (the truncation everywhere)."""
    if vol.floor is None:
        return None
    near = sample_volume(vol, x.cpu(), "floor")
    return torch.where(near > 0, near, vol.trunc).to(x.device)


def warm_loss(f: torch.Tensor, target: torch.Tensor, fused: torch.Tensor, trunc: float,
              hinge: torch.Tensor | float | None = None) -> torch.Tensor:
    """L1 to the fused distance inside the band, a one-sided hinge elsewhere (beyond the truncation, or
    next to unobserved voxels: f >= hinge outside, f <= -hinge inside; hinge = trunc unless given).
    f, target, hinge [N] unit-frame distances; fused [N] bool."""
    band = fused & (target.abs() < trunc * 0.999)
    err = torch.where(band, (f - target).abs(), F.relu((trunc if hinge is None else hinge) - f * torch.sign(target)))
    return err.mean()
