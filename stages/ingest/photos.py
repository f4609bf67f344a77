"""User photos -> 8-bit sRGB RGB images with stable ids.

Reading: OpenCV ``IMREAD_UNCHANGED`` (keeps 16-bit, alpha, grayscale; CMYK JPEGs come back as BGR),
OpenImageIO as a fallback for what OpenCV cannot decode. EXIF orientation (tag 0x0112, read with
Pillow) is applied explicitly. Conversion: 16-bit -> round(v / 257); float -> treated as linear,
sRGB-encoded; grayscale replicated; alpha composited over black (the DTU convention the masks stage
expects). Downscaling with INTER_AREA to ``max_size`` on the longest side. Ids: the file stem with
odd characters replaced (``camera_formats.id_from_name``, the same rule SfM imports use), sorted by
file name; a clash (``a.jpg`` + ``a.png``) keeps the first and suffixes the others with the extension.
Skipped (one log line each, listed in the index): empty, unreadable, truncated (a PNG without IEND, a JPEG
whose data ends early, which OpenCV would grey-fill) and too-small files.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stages.common.camera_formats import id_from_name

EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


@dataclass
class Photo:
    id: str
    name: str           # file name in images/
    rgb: np.ndarray     # [H, W, 3] uint8 sRGB after orientation and downscaling
    orig_size: tuple    # (width, height) after orientation, before downscaling
    scale: tuple        # (sx, sy) new / original size


def _exif_orientation(path: Path) -> int:
    try:
        from PIL import Image
        with Image.open(path) as im:
            return int(im.getexif().get(0x0112, 1) or 1)
    except Exception:
        return 1


def apply_orientation(a: np.ndarray, orientation: int) -> np.ndarray:
    """Rotate/flip [H, W, ...] as EXIF orientation 1..8 asks, giving the upright image."""
    ops = {2: lambda x: x[:, ::-1], 3: lambda x: x[::-1, ::-1], 4: lambda x: x[::-1],
           5: lambda x: np.swapaxes(x, 0, 1), 6: lambda x: np.rot90(x, -1),
           7: lambda x: np.swapaxes(x, 0, 1)[::-1, ::-1], 8: lambda x: np.rot90(x, 1)}
    return np.ascontiguousarray(ops[orientation](a)) if orientation in ops else a


def _truncated(path: Path, decoded: bool) -> bool:
    """A PNG without its IEND chunk (checked before decoding, which libpng would refuse noisily) or a
    decodable JPEG whose entropy-coded data ends early (OpenCV fills the rest with grey, only warning)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, path.stat().st_size - 4096))
            tail = f.read()
    except OSError:
        return False
    if head.startswith(b"\x89PNG") and not decoded:
        return b"IEND" not in tail
    if head.startswith(b"\xff\xd8") and decoded:
        try:
            from PIL import Image
            with Image.open(path) as im:
                im.draft("RGB", (max(1, im.size[0] // 8), max(1, im.size[1] // 8)))  # DCT-scaled: cheap
                im.load()
        except OSError as e:  # "image file is truncated (N bytes not processed)"
            return "truncat" in str(e).lower()
        except Exception:  # noqa: BLE001 - anything else is OpenCV's call
            return False
    return False


def _read_raw(path: Path) -> np.ndarray | None:
    """Pixels as stored ([H, W] or [H, W, C], BGR(A) order), or None when nothing can decode it."""
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if a is not None and a.size:
        return a
    try:
        import OpenImageIO as oiio
        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            oiio.geterror()  # clear the pending message
            return None
        try:
            px = inp.read_image()
        finally:
            inp.close()
        if px is None:
            oiio.geterror()
            return None
        px = np.asarray(px)
        if px.ndim == 3 and px.shape[2] >= 3:  # OIIO gives RGB(A): reorder to OpenCV's BGR(A)
            px = np.concatenate([px[..., 2::-1], px[..., 3:]], -1)
        return px
    except Exception:
        return None


def to_srgb8(a: np.ndarray) -> np.ndarray:
    """Any decoded image ([H, W] / [H, W, 1..4], BGR(A), uint8/uint16/float) -> [H, W, 3] uint8 RGB."""
    if a.ndim == 2:
        a = a[..., None]
    if a.dtype == np.uint8:
        f = a.astype(np.float32) / 255.0
    elif a.dtype == np.uint16:
        f = a.astype(np.float32) / 65535.0
    elif np.issubdtype(a.dtype, np.floating):
        lin = np.clip(np.nan_to_num(a.astype(np.float32)), 0, 1)
        f = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    else:
        f = a.astype(np.float32) / max(1.0, float(np.iinfo(a.dtype).max))
    c = f.shape[2]
    alpha = None
    if c in (2, 4):
        alpha = f[..., -1:]
        f = f[..., :-1]
        if float(alpha.max()) <= 0:  # an all-transparent alpha carries no information: ignore it
            alpha = None
    if f.shape[2] == 1:
        f = np.repeat(f, 3, axis=2)
    rgb = f[..., 2::-1] if f.shape[2] == 3 else f[..., :3]
    if alpha is not None:
        rgb = rgb * alpha
    return np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)


def downscale(rgb: np.ndarray, max_size: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    if max(h, w) <= max_size:
        return rgb
    s = max_size / max(h, w)
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def list_images(folder: Path) -> list[Path]:
    """Image files (by extension, case-insensitive) in ``folder``, sorted by name; hidden files ignored."""
    return sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                   and p.suffix.lower() in EXTENSIONS), key=lambda p: p.name)


def assign_ids(names: list[str]) -> list[str]:
    """Stable unique ids for sorted file names (see module docstring)."""
    ids, seen = [], set()
    for n in names:
        i = id_from_name(n)
        if i in seen:
            i = f"{i}_{Path(n).suffix.lstrip('.').lower() or 'x'}"
            k = 2
            while i in seen:
                i, k = f"{id_from_name(n)}_{k}", k + 1
        seen.add(i)
        ids.append(i)
    return ids


def read_photos(folder: Path, max_size: int, min_size: int, log: logging.Logger):
    """Yield (Photo | None, name, problem | None) per image file; one log line per skipped file."""
    files = list_images(folder)
    for p, pid in zip(files, assign_ids([p.name for p in files])):
        if p.stat().st_size == 0:
            problem = "empty file"
        elif _truncated(p, decoded=False):
            problem = "truncated (incomplete file)"
        else:
            raw = _read_raw(p)
            if raw is None:
                problem = "unreadable (corrupt or not an image)"
            elif _truncated(p, decoded=True):
                problem = "truncated (incomplete file)"
            elif min(raw.shape[:2]) < min_size:
                problem = f"too small ({raw.shape[1]}x{raw.shape[0]} px, need >= {min_size})"
            else:
                problem = None
        if problem:
            log.warning("skipping %s: %s", p.name, problem)
            yield None, p.name, problem
            continue
        rgb = to_srgb8(apply_orientation(raw, _exif_orientation(p)))
        h, w = rgb.shape[:2]
        small = downscale(rgb, max_size)
        yield Photo(pid, p.name, small, (w, h), (small.shape[1] / w, small.shape[0] / h)), p.name, None
