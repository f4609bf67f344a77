"""Figures of the sdf stage: loss curves, held-out views (photo | RGB | normals | depth) with PSNR."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stages.common.cameras import pixel_centers
from stages.common.evaluation import psnr

from .params import Params
from .rays import RayData, rays_through_pixels, view_pixels
from .render import OccupancyGrid, render_image


def loss_figure(curve: list[dict], path: Path) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    keys = [k for k in ("loss", "tsdf", "background", "color", "mask", "eikonal", "depth", "patch", "curvature", "tsdf_hinge") if any(k in c for c in curve)]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    steps = [c["step"] for c in curve]
    for k in keys:
        ax[0].semilogy([c["step"] for c in curve if k in c], [max(c[k], 1e-8) for c in curve if k in c], label=k)
    ax[0].legend(); ax[0].set_xlabel("step"); ax[0].set_title("losses")
    ax[1].plot(steps, [c["psnr"] for c in curve], label="train PSNR (dB)")
    ax2 = ax[1].twinx()
    ax2.semilogy(steps, [c["s"] for c in curve], "r", label="NeuS s")
    ax[1].set_xlabel("step"); ax[1].set_title("train PSNR (blue), s (red)")
    fig.tight_layout(); fig.savefig(path, dpi=90); plt.close(fig)
    return {"file": Path(path).name, "title": "SDF training curves",
            "caption": "Loss terms (log) and training-batch PSNR; NeuS sharpness s."}


def render_view(net, data: RayData, v: int, p: Params, scale: float, occ: OccupancyGrid | None = None) -> dict:
    """Render view v at ``scale``: rgb [h, w, 3], normal (camera frame) [h, w, 3], z-depth [h, w], opacity."""
    h, w = data.sizes[v]
    hs, ws = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
    K = data.K[v].clone()
    K[0] *= ws / w
    K[1] *= hs / h
    uv = torch.tensor(pixel_centers(ws, hs), dtype=torch.float32)
    o, d, zc = rays_through_pixels(K, data.cam[v], uv)
    r = render_image(net, o, d, p, occ)
    n_cam = r["normal"] @ data.cam[v, :3, :3].T
    return {"rgb": r["color"].reshape(hs, ws, 3).numpy(), "normal": n_cam.reshape(hs, ws, 3).numpy(),
            "depth": (r["depth_t"] * zc).reshape(hs, ws).numpy(),
            "opacity": r["opacity"].reshape(hs, ws).numpy(), "size": (hs, ws)}


def heldout_figures(net, data: RayData, p: Params, occ: OccupancyGrid | None, out: Path) -> tuple[dict, list[dict]]:
    """Render the held-out views; PSNR over the mask when masks exist and nothing models the background (else the whole image)."""
    import cv2
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    scale = p.heldout_scale
    ids = [data.ids[v] for v in data.heldout_views]
    by_mask = data.mask is not None and net.background is None   # a background model renders the whole image
    res = {"ids": ids, "psnr": {}, "mean_psnr": None, "scale": scale, "region": "mask" if by_mask else "image"}
    if not ids:
        return res, []
    rows = []
    for v in data.heldout_views:
        r = render_view(net, data, v, p, scale, occ)
        h, w = data.sizes[v]
        hs, ws = r["size"]
        sel = view_pixels(data, v)
        photo = cv2.resize(data.rgb[sel].reshape(h, w, 3).numpy(), (ws, hs), interpolation=cv2.INTER_AREA)
        m = None
        if by_mask:
            m = cv2.resize(data.mask[sel].reshape(h, w).numpy(), (ws, hs), interpolation=cv2.INTER_NEAREST) > 0.5
        val = psnr(photo, np.clip(r["rgb"], 0, 1), m)
        res["psnr"][data.ids[v]] = round(val, 3)
        rows.append((data.ids[v], photo, r, val, m))
    res["mean_psnr"] = round(float(np.mean(list(res["psnr"].values()))), 3)
    fig, axes = plt.subplots(len(rows), 4, figsize=(12, 3 * len(rows)), squeeze=False)
    for i, (vid, photo, r, val, m) in enumerate(rows):
        dep = np.where(r["opacity"] > 0.5, r["depth"], np.nan)
        nrm = np.clip(0.5 - 0.5 * r["normal"] / (np.linalg.norm(r["normal"], axis=-1, keepdims=True) + 1e-8), 0, 1)
        nrm = nrm * (r["opacity"][..., None] > 0.5)
        for j, (im, title) in enumerate([(photo, f"{vid} photo"), (np.clip(r["rgb"], 0, 1), f"render PSNR {val:.2f} dB"),
                                         (nrm, "normals (camera frame)"), (dep, "z-depth (unit frame)")]):
            axes[i, j].imshow(im, cmap="viridis" if j == 3 else None)
            axes[i, j].set_title(title, fontsize=9)
            axes[i, j].axis("off")
    fig.tight_layout()
    fig.savefig(out / "heldout_views.png", dpi=80)
    plt.close(fig)
    return res, [{"file": "heldout_views.png", "title": "Held-out views",
                  "caption": f"Held-out photos beside the SDF's renders (RGB, normals, depth) at {scale:g}x; "
                             f"mean PSNR {res['mean_psnr']:.2f} dB over the {res['region']}."}]
