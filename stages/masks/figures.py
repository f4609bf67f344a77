"""Overlay figures for the report: detections, final masks, before/after inpainting."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.io import write_json, write_rgb

from .detect import Detection

TILE_W, TILE_H = 360, 300


def _fit(rgb: np.ndarray) -> tuple[np.ndarray, float]:
    """Resize to fit a TILE_W x TILE_H box (mixed portrait / landscape photos share one grid)."""
    import cv2
    s = min(TILE_W / rgb.shape[1], TILE_H / rgb.shape[0])
    size = (max(1, round(rgb.shape[1] * s)), max(1, round(rgb.shape[0] * s)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR), s


def _label(im: np.ndarray, text: str) -> np.ndarray:
    import cv2
    im = im.copy()
    cv2.rectangle(im, (0, 0), (min(im.shape[1], 12 + 8 * len(text)), 24), (0, 0, 0), -1)
    cv2.putText(im, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return im


def _grid(tiles: list[np.ndarray], cols: int) -> np.ndarray:
    h, w = TILE_H, TILE_W
    cols = max(1, min(cols, len(tiles)))
    rows = [tiles[i:i + cols] for i in range(0, len(tiles), cols)]
    canvas = np.full((len(rows) * (h + 4), cols * (w + 4), 3), 255, np.uint8)
    for r, row in enumerate(rows):
        for c, t in enumerate(row):
            canvas[r * (h + 4):r * (h + 4) + t.shape[0], c * (w + 4):c * (w + 4) + t.shape[1]] = t
    return canvas


def detection_tile(rgb: np.ndarray, dets: list[Detection], distractor: np.ndarray, title: str) -> np.ndarray:
    import cv2
    im = rgb.copy()
    im[distractor] = (0.45 * im[distractor] + 0.55 * np.array([255, 0, 0])).astype(np.uint8)
    tile, s = _fit(im)
    for d in dets:
        x0, y0, x1, y1 = (round(v * s) for v in d.box)
        cv2.rectangle(tile, (x0, y0), (x1, y1), (0, 255, 0), 2)
        cv2.putText(tile, f"{d.label} {d.score:.2f}", (x0, max(10, y0 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 255, 0), 1, cv2.LINE_AA)
    return _label(tile, f"{title}: {len(dets)} det")


def mask_tile(rgb: np.ndarray, fg: np.ndarray, background: np.ndarray, distractor: np.ndarray, title: str) -> np.ndarray:
    im = rgb.astype(np.float32)
    out = im * 0.35
    keep = fg >= 128
    out[keep] = im[keep]
    out[background & ~keep] = 0.35 * im[background & ~keep] + 0.65 * np.array([40, 90, 255])
    out[distractor] = 0.35 * im[distractor] + 0.65 * np.array([255, 40, 40])
    return _label(_fit(out.astype(np.uint8))[0], f"{title}: fg {keep.mean():.0%}")


def write_figures(folder: Path, det_tiles: list[np.ndarray], mask_tiles: list[np.ndarray],
                  inpaint_pairs: list[tuple[np.ndarray, np.ndarray, str]], background_mode: str) -> None:
    """Write the three overview PNGs plus the figures index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figs = []
    if det_tiles:
        write_rgb(folder / "detections.png", _grid(det_tiles, 3))
        figs.append({"file": "detections.png", "title": "Distractor detections",
                     "caption": "Green boxes: detector hits after NMS; red: segmented distractor pixels (dilated)."})
    if mask_tiles:
        write_rgb(folder / "masks.png", _grid(mask_tiles, 3))
        figs.append({"file": "masks.png", "title": "Foreground masks",
                     "caption": f"Kept (object) pixels in full colour; blue = background ({background_mode}); "
                                "red = distractors; dark = other removed pixels."})
    if inpaint_pairs:
        tiles = []
        for before, after, name in inpaint_pairs:
            tiles += [_label(_fit(before)[0], f"{name} before"), _label(_fit(after)[0], f"{name} inpainted")]
        write_rgb(folder / "inpaint.png", _grid(tiles, 2))
        figs.append({"file": "inpaint.png", "title": "Inpainting of distractor pixels",
                     "caption": "Left: undistorted input; right: the image the colour loss sees."})
    write_json(folder / "index.json", {"schema": "figures", "figures": figs})
