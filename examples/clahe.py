"""A drop-in custom stage: CLAHE contrast equalisation of an image_set (on the L channel of Lab).

Wire it in with a few lines of pipeline.yaml or scenes/NAME/scene.yaml (see README, "Add your own
stage"); no runner change is needed.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.common.io import read_image_set, write_image_set


@dataclass(frozen=True)
class Params:
    clip_limit: float = 2.0
    """CLAHE contrast limit (OpenCV clipLimit)."""
    tile: int = 8
    """Tiles per side of the CLAHE grid."""


def clahe_rgb(rgb: np.ndarray, clip_limit: float, tile: int) -> np.ndarray:
    """[H, W, 3] uint8 RGB -> same, with CLAHE applied to lightness only."""
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB)
    op = cv2.createCLAHE(clipLimit=clip_limit, tileGridSize=(tile, tile))
    lab[..., 0] = op.apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)


def run(ctx, params: Params) -> None:
    idx, images = read_image_set(ctx.input("images"))
    out = [clahe_rgb(im, params.clip_limit, params.tile) for im in ctx.progress(images, "CLAHE")]
    extra = {k: v for k, v in idx.items() if k not in ("schema", "images", "color")}
    new = write_image_set(ctx.output("images"), [e["id"] for e in idx["images"]], out, extra)
    for e_new, e_old in zip(new["images"], idx["images"]):   # keep known intrinsics
        if "K" in e_old:
            e_new["K"] = e_old["K"]
    from stages.common.io import write_json
    write_json(ctx.output("images") / "index.json", new)
