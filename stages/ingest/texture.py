"""Appearance for the synthetic scenes: photo textures, sky backdrop and distractor sprites.

Albedo comes from scikit-image's bundled sample photos (no download): for radius maps two photos
side by side around the object (no mirrored repeats, so SfM features stay unique); for CSG solids
and untextured meshes six tiles (three photos, each cut in two) projected along +-x, +-y, +-z and
blended by the normal (``hexaplanar_albedo``), so every face, thin parts included, carries texture
and no two sides repeat the same photo. Colours are handled in linear
light: ``srgb_to_linear`` / ``linear_to_srgb`` (IEC 61966-2-1).
Distractors are people-like (ellipses + limbs) and animal-like (scikit-image's horse silhouette)
sprites with their own photo texture, drawn at 2x and area-downsampled into a soft alpha;
``add_distractors`` pastes 1-3 of them per view (random per view, seeded by (seed, view)) at a place
overlapping the object's silhouette, so they partly occlude it, like passers-by in tourist photos.
"""
from __future__ import annotations

import functools

import cv2
import numpy as np
import torch
from scipy.ndimage import gaussian_filter

# object -> (left photo, right photo); all bundled with scikit-image
_PHOTOS = {"vase": ("astronaut", "coffee"), "column": ("rocket", "immunohistochemistry"),
           "bust": ("chelsea", "astronaut"), "totem": ("coffee", "rocket"), "urn": ("immunohistochemistry", "chelsea")}
# object -> three photos for the six hexaplanar tiles (+x, -x, +y, -y, +z, -z)
_TILE_PHOTOS = {"chair": ("coffee", "astronaut", "rocket"), "creature": ("chelsea", "immunohistochemistry", "coffee"),
                "tower": ("rocket", "chelsea", "astronaut")}
_SPRITE_PHOTOS = ("cat", "coffee", "rocket", "immunohistochemistry", "astronaut")


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, np.float32), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


@functools.lru_cache(maxsize=16)
def _photo(name: str) -> np.ndarray:
    import skimage.data
    im = getattr(skimage.data, name)()
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, -1)
    return np.ascontiguousarray(im[..., :3])


def albedo_map(obj: str, width: int) -> np.ndarray:
    """[width // 2, width, 3] float32 linear albedo over (v, u) of the object's parameter grid."""
    a, b = _PHOTOS.get(obj, ("astronaut", "coffee"))
    h = width // 2
    halves = [cv2.resize(_photo(n), (width // 2, h), interpolation=cv2.INTER_AREA) for n in (a, b)]
    tex = np.concatenate(halves, 1)[::-1]  # row 0 = bottom (cyl v grows with z)
    return albedo_from_srgb8(tex)


def albedo_from_srgb8(img: np.ndarray) -> np.ndarray:
    """[..., 3] uint8 sRGB -> float32 linear albedo in [0.12, 0.95] (never pure black, so shading
    stays visible)."""
    lin = srgb_to_linear(img.astype(np.float32) / 255.0)
    return (0.12 + 0.83 * lin).astype(np.float32)


def hexaplanar_tiles(obj: str, size: int) -> np.ndarray:
    """[6, size, size, 3] float32 linear albedo tiles for the +x, -x, +y, -y, +z, -z projections."""
    names = _TILE_PHOTOS.get(obj, ("astronaut", "coffee", "rocket"))
    tiles = []
    for n in names:
        im = cv2.resize(_photo(n), (2 * size, size), interpolation=cv2.INTER_AREA)
        tiles += [im[:, :size], im[:, size:]]
    return albedo_from_srgb8(np.stack(tiles))


def bilinear(tex: torch.Tensor, x: torch.Tensor, y: torch.Tensor, wrap_x: bool = False) -> torch.Tensor:
    """Sample tex [Tv, Tu, C] at texel coordinates x (columns) and y (rows) [M], texel centres at
    integers -> [M, C]. Rows are clamped to the edge; columns wrap (periodic maps) or are clamped."""
    tv, tu = tex.shape[:2]
    if wrap_x:
        x0 = torch.floor(x)
        a = (x - x0)[:, None]
        xi0, xi1 = x0.long() % tu, (x0.long() + 1) % tu
    else:
        x0 = torch.clamp(torch.floor(x), 0, tu - 2)
        a = torch.clamp(x - x0, 0, 1)[:, None]
        xi0 = x0.long()
        xi1 = xi0 + 1
    y0 = torch.clamp(torch.floor(y), 0, tv - 2)
    b = torch.clamp(y - y0, 0, 1)[:, None]
    yi0 = y0.long()
    return ((1 - a) * (1 - b) * tex[yi0, xi0] + a * (1 - b) * tex[yi0, xi1]
            + (1 - a) * b * tex[yi0 + 1, xi0] + a * b * tex[yi0 + 1, xi1])


# per tile: the world axes along the tile's columns and rows (each seen upright-ish from its side)
_TILE_AXES = ((1, 2, 1.0), (1, 2, -1.0), (0, 2, -1.0), (0, 2, 1.0), (0, 1, 1.0), (0, 1, -1.0))


def hexaplanar_albedo(tiles: torch.Tensor, P: torch.Tensor, n: torch.Tensor, extent: float,
                      sharpness: float = 4.0) -> torch.Tensor:
    """Albedo [M, 3] at points P [M, 3] with unit normals n [M, 3] from tiles [6, S, S, 3] (see
    ``hexaplanar_tiles``): tile k is projected along axis k // 2 (sign + for even k), covers world
    coordinates [-extent, extent] on both of its axes, and weighs max(0, +-n_axis)^sharpness."""
    size = tiles.shape[1]
    out = torch.zeros(len(P), 3, dtype=tiles.dtype)
    wsum = torch.zeros(len(P), dtype=tiles.dtype)
    scale = (size - 1) / (2 * extent)
    for k, (cu, cv, flip) in enumerate(_TILE_AXES):
        w = torch.clamp(n[:, k // 2] * (1.0 if k % 2 == 0 else -1.0), min=0) ** sharpness
        sel = torch.nonzero(w > 1e-4).squeeze(1)
        if len(sel) == 0:
            continue
        x = (flip * P[sel, cu] + extent) * scale
        y = (extent - P[sel, cv]) * scale                  # world up = image up
        out[sel] += w[sel, None].to(tiles.dtype) * bilinear(tiles[k], x.to(tiles.dtype), y.to(tiles.dtype))
        wsum[sel] += w[sel].to(tiles.dtype)
    return out / torch.clamp(wsum, min=1e-12)[:, None]


@functools.lru_cache(maxsize=4)
def _cloud_map(seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 77])
    n = sum(gaussian_filter(rng.standard_normal((128, 512)), s, mode="wrap") * w for s, w in ((12, 1.0), (4, 0.4)))
    n = (n - n.mean()) / n.std()
    return np.clip(n - 0.3, 0, None).astype(np.float32)


def sky_colour(dirs: np.ndarray, seed: int = 0) -> np.ndarray:
    """[M, 3] linear colour of a sky/ground backdrop at infinity for world ray directions [M, 3]."""
    el = np.arcsin(np.clip(dirs[:, 2], -1, 1))
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    t = np.clip(el / (np.pi / 2), 0, 1)[:, None]
    sky = (1 - t) * np.array([0.75, 0.82, 0.95]) + t * np.array([0.15, 0.3, 0.75])
    clouds = _cloud_map(seed)
    iy = np.clip((el / (np.pi / 2) * 127).astype(int), 0, 127)
    ix = ((az + np.pi) / (2 * np.pi) * 512).astype(int) % 512
    c = np.clip(clouds[iy, ix], 0, 1)[:, None] * (el > 0)[:, None]
    sky = sky * (1 - c) + c * np.array([0.95, 0.95, 0.95])
    g = np.clip(-el / 0.3, 0, 1)[:, None]
    ground = np.array([0.25, 0.22, 0.16])
    return ((1 - g) * sky + g * ground).astype(np.float32)


def _person(canvas: np.ndarray, rng: np.random.Generator) -> None:
    h, w = canvas.shape
    cx = w // 2
    u = h / 8.0
    cv2.circle(canvas, (cx, int(u)), int(0.75 * u), 255, -1, cv2.LINE_AA)                       # head
    cv2.ellipse(canvas, (cx, int(3.1 * u)), (int(1.1 * u), int(1.6 * u)), 0, 0, 360, 255, -1, cv2.LINE_AA)
    sw = rng.uniform(-0.6, 0.6)
    for s in (-1, 1):
        hand = (int(cx + s * 1.9 * u), int((3.6 + s * sw) * u))
        cv2.line(canvas, (int(cx + s * 0.9 * u), int(2.0 * u)), hand, 255, max(2, int(0.45 * u)), cv2.LINE_AA)
        foot = (int(cx + s * rng.uniform(0.4, 1.4) * u), int(7.8 * u))
        cv2.line(canvas, (int(cx + s * 0.5 * u), int(4.4 * u)), foot, 255, max(2, int(0.55 * u)), cv2.LINE_AA)


def sprite(kind: str, height: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A textured distractor: (linear rgb [h, w, 3] float32, alpha [h, w] float32), drawn at 2x."""
    H = 2 * height
    if kind == "person":
        canvas = np.zeros((H, H * 5 // 8), np.uint8)
        _person(canvas, rng)
    else:
        import skimage.data
        horse = ~skimage.data.horse()  # True on the horse
        W = int(H * horse.shape[1] / horse.shape[0])
        canvas = cv2.resize(horse.astype(np.uint8) * 255, (W, H), interpolation=cv2.INTER_LINEAR)
        if rng.random() < 0.5:
            canvas = canvas[:, ::-1]
    alpha = cv2.resize(canvas.astype(np.float32) / 255, (canvas.shape[1] // 2, height), interpolation=cv2.INTER_AREA)
    photo = _photo(_SPRITE_PHOTOS[int(rng.integers(len(_SPRITE_PHOTOS)))])
    ph, pw = alpha.shape
    y0 = int(rng.integers(0, max(1, photo.shape[0] - ph))) if photo.shape[0] > ph else 0
    x0 = int(rng.integers(0, max(1, photo.shape[1] - pw))) if photo.shape[1] > pw else 0
    crop = photo[y0:y0 + ph, x0:x0 + pw]
    crop = cv2.resize(crop, (pw, ph)) if crop.shape[:2] != (ph, pw) else crop
    tint = rng.uniform(0.6, 1.0, 3)
    rgb = srgb_to_linear(crop.astype(np.float32) / 255.0) * tint
    return rgb.astype(np.float32), np.clip(alpha, 0, 1).astype(np.float32)


def add_distractors(lin: np.ndarray, coverage: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """lin [N, H, W, 3] linear colour, coverage [N, H, W] object coverage ->
    (composited colour [N, H, W, 3], distractor alpha [N, H, W] in [0, 1])."""
    n, h, w = coverage.shape
    out = lin.copy()
    alpha_all = np.zeros((n, h, w), np.float32)
    for i in range(n):
        rng = np.random.default_rng([seed, 2, i])
        ys, xs = np.nonzero(coverage[i] > 0)
        if len(ys) == 0:
            ys, xs = np.array([h // 2]), np.array([w // 2])
        for _ in range(int(rng.integers(1, 4))):
            kind = "person" if rng.random() < 0.55 else "horse"
            sh = int(h * rng.uniform(0.3, 0.6)) if kind == "person" else int(h * rng.uniform(0.2, 0.4))
            rgb, a = sprite(kind, max(sh, 8), rng)
            ph, pw = a.shape
            k = int(rng.integers(len(ys)))             # anchor on an object pixel, offset sideways
            cy = int(ys[k] + rng.uniform(-0.3, 0.3) * ph)
            cx = int(xs[k] + rng.choice([-1, 1]) * rng.uniform(0.2, 0.5) * pw)
            y0, x0 = cy - ph // 2, cx - pw // 2
            sy0, sx0 = max(0, -y0), max(0, -x0)
            dy0, dx0 = max(0, y0), max(0, x0)
            dy1, dx1 = min(h, y0 + ph), min(w, x0 + pw)
            if dy1 <= dy0 or dx1 <= dx0:
                continue
            sa = a[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
            sc = rgb[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
            reg = out[i, dy0:dy1, dx0:dx1]
            out[i, dy0:dy1, dx0:dx1] = reg * (1 - sa[..., None]) + sc * sa[..., None]
            A = alpha_all[i, dy0:dy1, dx0:dx1]
            alpha_all[i, dy0:dy1, dx0:dx1] = 1 - (1 - A) * (1 - sa)
    return out, alpha_all
