"""Training data as flat per-pixel tensors in the unit frame, the one pixel-ray rule, the ray pools.

Pixels are stored view after view (``offsets[v]:offsets[v + 1]`` are view v's, row-major), so a
view's pixels are a slice, never a search. Every ray of the stage (training batches, held-out
renders, the wavelet splat, the TSDF) comes from ``rays_through_pixels``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from runner.context import StageInputError
from stages.common.cameras import cam_from_unit, pixel_centers, read_camera_set
from stages.common.evaluation import heldout_views
from stages.common.io import DepthSet, Entry, ImageSet, MaskSet, read_exr, read_mask, read_rgb


@dataclass
class RayData:
    """All pixels of all views, flat. Unit frame. P = total pixels, V = views."""
    ids: list[str]
    sizes: list[tuple[int, int]]          # (H, W) per view
    offsets: list[int]                    # [V + 1] first pixel of each view
    K: torch.Tensor                       # [V, 3, 3] pixels
    cam: torch.Tensor                     # [V, 4, 4] cam_from_unit (rigid)
    view: torch.Tensor                    # [P] int64 view index
    uv: torch.Tensor                      # [P, 2] pixel centres
    rgb: torch.Tensor                     # [P, 3] in [0, 1] (inpainted colour where given)
    mask: torch.Tensor | None             # [P] {0, 1, -1 = distractor: ignored} or None
    depth: torch.Tensor | None            # [P] z-depth prior, unit frame, 0 = unknown
    conf: torch.Tensor | None             # [P] in [0, 1]
    train_views: list[int]
    heldout_views: list[int]
    fg_pool: torch.Tensor = field(default=None)   # [Pf] pixel indices: training rays (mask & hit)
    bg_pool: torch.Tensor = field(default=None)   # [Pb] training background rays inside the sphere
    out_pool: torch.Tensor = field(default=None)  # [Po] training rays that pass the sphere by (with ``beyond``)


def view_pixels(data: RayData, v: int) -> slice:
    """The pixels of view v (row-major [H * W])."""
    return slice(data.offsets[v], data.offsets[v + 1])


def rays_through_pixels(K: torch.Tensor, cam: torch.Tensor, uv: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixels uv [B, 2] of cameras K [B, 3, 3] / cam_from_unit [B, 4, 4] (or one [3, 3] / [4, 4] for
    all) -> origins [B, 3], unit directions [B, 3] (unit frame), camera z per unit of ray length [B]."""
    if K.dim() == 2:
        K, cam = K.expand(uv.shape[0], 3, 3), cam.expand(uv.shape[0], 4, 4)
    x = (uv[:, 0] - K[:, 0, 2]) / K[:, 0, 0]
    y = (uv[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    dc = torch.stack([x, y, torch.ones_like(x)], -1)
    dc = dc / dc.norm(dim=-1, keepdim=True)
    Rt = cam[:, :3, :3].transpose(1, 2)
    d = (Rt @ dc[..., None])[..., 0]
    o = -(Rt @ cam[:, :3, 3:])[..., 0]
    return o, d, dc[:, 2]


def rays_for(data: RayData, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel indices [B] -> origins [B, 3], unit directions [B, 3] (unit frame), cam-z per unit t [B]."""
    v = data.view[idx]
    return rays_through_pixels(data.K[v], data.cam[v], data.uv[idx])


def _resized(a: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if a.shape[:2] == hw:
        return a
    import cv2
    return cv2.resize(a, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)


def _view_mask(masks: MaskSet, vid: str, hw: tuple[int, int], distractors_only: bool = False) -> np.ndarray:
    """[H*W] float: 1 foreground, 0 background, -1 distractor pixels outside the foreground;
    ``distractors_only``: 1 everywhere but the distractors, -1 (the background is rendered, not masked)."""
    files, distractors = masks.files(), masks.files(distractors=True)
    if vid not in files:
        raise StageInputError(f"{masks.folder}/index.json: no mask for image {vid}")
    if distractors_only:
        mv = np.ones(hw[0] * hw[1], np.float32)
    else:
        mv = (_resized(read_mask(files[vid]), hw).reshape(-1) > 127).astype(np.float32)
    if vid in distractors:
        dm = _resized(read_mask(distractors[vid]), hw).reshape(-1) > 127
        mv[dm & ((mv < 0.5) | distractors_only)] = -1.0
    return mv


def _view_depth(depth: DepthSet, entry: Entry | None, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[H*W] z-depth (0 = unknown) and confidence in [0, 1] of one view's depth_set entry."""
    n = hw[0] * hw[1]
    if entry is None:
        return np.zeros(n, np.float32), np.zeros(n, np.float32)
    z = read_exr(depth.depth_path(entry))
    cpath = depth.confidence_path(entry)
    cf = read_exr(cpath) if cpath else np.ones_like(z)
    z = np.nan_to_num(_resized(z, hw), nan=0.0, posinf=0.0, neginf=0.0)
    cf = np.clip(np.nan_to_num(_resized(cf, hw)), 0, 1)
    return np.where(z > 0, z, 0).reshape(-1).astype(np.float32), cf.reshape(-1).astype(np.float32)


def load_inputs(images: Path, cameras: Path, depth: Path | None, masks: Path | None,
                inpainted: Path | None, holdout_every: int, distractors_only: bool = False) -> tuple[RayData, np.ndarray]:
    """Read the artifacts into flat per-pixel tensors in the unit frame -> (RayData, world_from_unit);
    ``distractors_only``: of the masks, only the distractor pixels count (see ``_view_mask``)."""
    cams, world_from_unit, _ = read_camera_set(cameras)
    cam_by_id = {c.id: c for c in cams}
    imgs = ImageSet.read(images)
    entries = [e for e in imgs.images if e.id in cam_by_id]
    if not entries:
        raise StageInputError(f"{images}/index.json: no image has a camera in {cameras}; run sfm first")
    painted = ImageSet.read(inpainted) if inpainted else None
    paint = {e.id: painted.path(e) for e in painted.images} if painted else {}
    mset = MaskSet.read(masks) if masks else None
    dset = DepthSet.read(depth) if depth else None
    dep = {e.id: e for e in dset.depths} if dset else {}
    K, C, uvs, rgbs, ms, ds, cs, sizes, offsets = [], [], [], [], [], [], [], [], [0]
    for e in entries:
        cam = cam_by_id[e.id]
        im = read_rgb(paint.get(e.id, imgs.path(e)))
        h, w = im.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise StageInputError(f"{imgs.path(e)}: image is {w}x{h} but camera {e.id} is "
                                  f"{cam.width}x{cam.height}; use sfm's undistorted images")
        sizes.append((h, w))
        offsets.append(offsets[-1] + h * w)
        K.append(cam.K)
        C.append(cam_from_unit(cam.cam_from_world, world_from_unit))
        uvs.append(pixel_centers(w, h))
        rgbs.append(im.reshape(-1, 3).astype(np.float32) / 255.0)
        if mset is not None:
            ms.append(_view_mask(mset, e.id, (h, w), distractors_only))
        if dset is not None:
            z, cf = _view_depth(dset, dep.get(e.id), (h, w))
            ds.append(z)
            cs.append(cf)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(np.concatenate(a)))  # noqa: E731
    n = len(entries)
    ho = heldout_views(n, holdout_every)
    view = torch.cat([torch.full((offsets[i + 1] - offsets[i],), i, dtype=torch.long) for i in range(n)])
    data = RayData(ids=[e.id for e in entries], sizes=sizes, offsets=offsets,
                   K=torch.tensor(np.stack(K), dtype=torch.float32), cam=torch.tensor(np.stack(C), dtype=torch.float32),
                   view=view, uv=t(uvs).float(), rgb=t(rgbs).float(), mask=t(ms).float() if ms else None,
                   depth=t(ds).float() if ds else None, conf=t(cs).float() if cs else None,
                   train_views=[i for i in range(n) if i not in ho], heldout_views=ho)
    return data, world_from_unit


def near_far_sphere(o: torch.Tensor, d: torch.Tensor, radius: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ray-sphere intersection. o, d [N, 3] (d unit) -> near [N], far [N], hit [N] bool."""
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - radius ** 2
    disc = b * b - c
    hit = disc > 0
    sq = torch.sqrt(disc.clamp_min(0))
    near = (-b - sq).clamp_min(0.0)
    far = -b + sq
    far = torch.where(hit, far, near + 1e-3)
    return near, far, hit & (far > near)


def build_pools(data: RayData, radius: float, beyond: bool = False) -> None:
    """Training pools: foreground (mask, or every sphere-hitting pixel) and background-in-sphere.
    ``beyond`` (a background model outside the sphere): rays that pass the sphere by are kept too."""
    train = torch.zeros(len(data.ids), dtype=torch.bool)
    train[data.train_views] = True
    keep = train[data.view]
    hit = torch.zeros_like(keep)
    for s in range(0, data.view.shape[0], 1 << 18):
        idx = torch.arange(s, min(s + (1 << 18), data.view.shape[0]))
        o, d, _ = rays_for(data, idx)
        hit[idx] = near_far_sphere(o, d, radius)[2]
    seen = torch.ones_like(hit) if beyond else hit
    usable = keep if data.mask is None else keep & (data.mask >= 0)
    data.out_pool = torch.nonzero(usable & ~hit)[:, 0] if beyond else torch.zeros(0, dtype=torch.long)
    if data.mask is not None:
        data.fg_pool = torch.nonzero(keep & seen & (data.mask > 0.5))[:, 0]
        data.bg_pool = torch.nonzero(keep & seen & (data.mask <= 0.5) & (data.mask >= 0))[:, 0]  # -1: distractor
    else:
        data.fg_pool = torch.nonzero(keep & seen)[:, 0]
        data.bg_pool = torch.zeros(0, dtype=torch.long)
