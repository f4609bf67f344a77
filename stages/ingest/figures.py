"""Figures of the ingest stage: a contact sheet of the inputs and, for synthetic scenes, a GT sheet."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stages.common.io import write_rgb

CELL = 128  # thumbnail cell, pixels


def thumbnail(rgb: np.ndarray, cell: int = CELL) -> np.ndarray:
    """[h, w, 3] uint8 fitting a cell x cell box (aspect kept)."""
    h, w = rgb.shape[:2]
    s = cell / max(h, w)
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _grid(tiles: list[np.ndarray], labels: list[str], cols: int, cell: int = CELL) -> np.ndarray:
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * (cell + 14), cols * cell, 3), 32, np.uint8)
    for k, (t, lab) in enumerate(zip(tiles, labels)):
        r, c = divmod(k, cols)
        y, x = r * (cell + 14), c * cell
        t = thumbnail(t, cell) if max(t.shape[:2]) != cell else t
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
        cv2.putText(sheet, lab[:18], (x + 2, y + cell + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1,
                    cv2.LINE_AA)
    return sheet


def contact_sheet(out: Path, ids: list[str], images: list[np.ndarray], most: int) -> dict:
    """Write ``contact_sheet.png`` with up to ``most`` evenly picked inputs; returns its figure entry."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pick = np.unique(np.linspace(0, len(ids) - 1, min(most, len(ids))).round().astype(int)) if ids else []
    sheet = _grid([images[k] for k in pick], [ids[k] for k in pick], cols=min(8, max(1, len(pick))))
    write_rgb(out / "contact_sheet.png", sheet)
    return {"file": "contact_sheet.png", "title": "Input images",
            "caption": f"{len(pick)} of {len(ids)} images after orientation, colour conversion and downscaling"}


def gt_sheet(out: Path, ids: list[str], images: np.ndarray, depth: np.ndarray, masks: np.ndarray,
             distractors: np.ndarray, views: int = 4) -> dict:
    """Write ``gt_sheet.png``: per view image | GT depth (turbo) | object mask | distractor mask."""
    pick = np.unique(np.linspace(0, len(ids) - 1, min(views, len(ids))).round().astype(int))
    tiles, labels = [], []
    for k in pick:
        d = depth[k]
        lo, hi = (d[d > 0].min(), d[d > 0].max()) if (d > 0).any() else (0.0, 1.0)
        dn = np.where(d > 0, 255 * (1 - (d - lo) / max(hi - lo, 1e-9)), 0).astype(np.uint8)
        dc = cv2.cvtColor(cv2.applyColorMap(dn, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB) * (d > 0)[..., None]
        tiles += [images[k], dc.astype(np.uint8), np.repeat(masks[k][..., None] * 255, 3, -1).astype(np.uint8),
                  np.repeat(distractors[k][..., None] * 255, 3, -1).astype(np.uint8)]
        labels += [ids[k], "GT depth", "object mask", "distractors"]
    write_rgb(Path(out) / "gt_sheet.png", _grid(tiles, labels, cols=4))
    return {"file": "gt_sheet.png", "title": "Synthetic ground truth",
            "caption": "image, z-depth (near = red), object mask and distractor mask for a few views"}
