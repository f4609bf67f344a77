"""Report assets: input thumbnails, copied stage figures and normal-shaded mesh renders.

Each helper writes under ``assets`` and returns paths relative to the page (``assets/...``)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from stages.common.cameras import read_camera_set
from stages.common.io import GtIndex, ImageSet, read_index, read_rgb, write_rgb
from stages.common.render import orbit_views, render_normals, up_from_cameras

from .view3d import read_mesh


def thumbnails(images_dir: Path, assets: Path, max_count: int, size: int) -> list[dict]:
    """Downscaled copies of up to ``max_count`` input images (evenly picked) -> [{file, id}]."""
    import cv2
    iset = ImageSet.read(images_dir)
    ims = iset.images
    pick = np.unique(np.linspace(0, len(ims) - 1, min(max_count, len(ims))).round().astype(int)) if ims else []
    out = []
    (assets / "inputs").mkdir(parents=True, exist_ok=True)
    for i in pick:
        e = ims[i]
        rgb = read_rgb(iset.path(e))
        s = size / max(rgb.shape[:2])
        if s < 1:
            rgb = cv2.resize(rgb, (max(1, round(rgb.shape[1] * s)), max(1, round(rgb.shape[0] * s))),
                             interpolation=cv2.INTER_AREA)
        name = f"inputs/{e.id}.png"
        write_rgb(assets / name, rgb)
        out.append({"file": f"assets/{name}", "id": e.id})
    return out


def copy_figures(stage: str, fig_dir: Path, assets: Path) -> list[dict]:
    """Copy a figures artifact's PNGs into assets/<stage>/ -> [{file, title, caption}]; files the
    index lists but that are missing are skipped (a broken image never reaches the page)."""
    idx = read_index(fig_dir)
    out = []
    for i, e in enumerate(idx.get("figures", [])):
        src = Path(fig_dir) / e["file"]
        if not src.is_file() or src.suffix.lower() not in (".png", ".jpg", ".jpeg", ".svg"):
            continue
        name = f"{stage}/{i:02d}_{Path(e['file']).name}"
        (assets / stage).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, assets / name)
        out.append({"file": f"assets/{name}", "title": e.get("title", ""), "caption": e.get("caption", "")})
    return out


def mesh_renders(assets: Path, mesh_dir: Path | None, gt_dir: Path | None, gt_from_rec: np.ndarray | None,
                 n_views: int, size: int, mode: str, cameras_dir: Path | None = None) -> list[dict]:
    """Render the reconstruction (mapped into the GT frame when ``gt_from_rec`` is known) and the
    GT mesh from the same ``n_views`` orbit views -> [{"file", "gt_file"|None, "view"}]. 'Up' comes
    from the GT cameras, else from a camera_set (``cameras_dir``), else +z."""
    rec = read_mesh(mesh_dir) if mesh_dir is not None else None
    gt = None
    up = None
    if cameras_dir is not None:
        up = up_from_cameras([c.cam_from_world for c in read_camera_set(cameras_dir)[0]])
    if gt_dir is not None:
        gi = GtIndex.read(gt_dir)
        if gi.available and gi.mesh:
            gt = read_mesh(gt_dir, gi.mesh)
        if gi.available and gi.cameras:
            up = up_from_cameras([c.cam_from_world for c in read_camera_set(gt_dir, gi.cameras)[0]])
    if rec is None and gt is None:
        return []
    if rec is not None and gt is not None and gt_from_rec is not None:
        M = np.asarray(gt_from_rec, dtype=np.float64)
        rec = (rec[0] @ M[:3, :3].T + M[:3, 3], rec[1])
    elif rec is not None and gt is not None:
        gt = None                                  # frames unknown to agree: no side-by-side
    ref = gt[0] if gt is not None else rec[0]
    lo, hi = ref.min(0), ref.max(0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(ref - center, axis=1).max())
    views = orbit_views(center, radius, n_views, width=size, height=size, up=up)
    (assets / "renders").mkdir(parents=True, exist_ok=True)
    out = []
    for k, v in enumerate(views):
        item = {"view": k, "file": None, "gt_file": None}
        for key, mesh, tag in (("file", rec, "mesh"), ("gt_file", gt, "gt")):
            if mesh is not None:
                name = f"renders/{tag}_{k}.png"
                write_rgb(assets / name, render_normals(mesh[0], mesh[1], v.K, v.cam_from_world,
                                                        v.width, v.height, mode=mode))
                item[key] = f"assets/{name}"
        out.append(item)
    return out

