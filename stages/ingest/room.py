"""The ``room`` backdrop of the synthetic scenes: a wooden table under the object inside a textured room.

Geometry (world z up, object within radius ~1 of the origin): a round table top (a slab of radius
``TABLE_RADIUS``, ``TABLE_THICKNESS`` thick, on one central leg) whose upper face lies at the
object's lowest z, so the object stands on it; the floor ``TABLE_HEIGHT`` below the table top; an
axis-aligned box room (x, y in [-ROOM_HALF, ROOM_HALF], ceiling ``ROOM_HEIGHT`` above the floor)
around everything. Cameras must be above the table top: then no ray from a camera to the object
(which lies at z >= the table top) can cross the table, and the object's depth, masks and normals
are the same as with any other background (``Room.check_cameras``).

Appearance: a procedural wood albedo on the table (planks with grain, knots and seams, seeded), one
scikit-image photo per room face (no repeats, so SfM features stay unique), each with a seeded fine
noise layer so the big faces keep texture at close range. Everything is shaded like the object:
albedo x (ambient + Lambert with the same world light), no shadows.

GT (``table_gt_mesh``): the surface the evaluator should score inside the object's sphere is the
object plus the part of the table top around it: the object mesh without its bottom faces (they lie
on the table and cannot be seen) plus the table-top disc clipped to the sphere, minus the object's
footprint, triangulated finely (edges <= 0.5 % of the sphere's radius).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from scipy.ndimage import gaussian_filter

from .texture import _photo, albedo_from_srgb8, bilinear

TABLE_RADIUS = 2.0
TABLE_THICKNESS = 0.08
LEG_RADIUS = 0.22
TABLE_HEIGHT = 1.4          # table top above the floor
ROOM_HALF = 6.0             # half-size of the room in x and y
ROOM_HEIGHT = 7.0           # floor to ceiling
TEXELS_PER_UNIT = 64        # room faces
WOOD_TEXELS = 768           # the table texture, over [-TABLE_RADIUS, TABLE_RADIUS]^2
# room faces: (name, photo, tint for grey photos or None); order: floor, ceiling, +x, -x, +y, -y walls
_FACES = (("floor", "gravel", (0.80, 0.72, 0.62)), ("ceiling", "grass", (0.95, 0.93, 0.85)),
          ("wall+x", "brick", (0.95, 0.62, 0.48)), ("wall-x", "rocket", None),
          ("wall+y", "chelsea", None), ("wall-y", "camera", (0.70, 0.80, 0.95)))


@dataclass(frozen=True)
class Room:
    table_z: float
    """World z of the table top (the object's lowest point)."""
    seed: int = 0

    @property
    def floor_z(self) -> float:
        return self.table_z - TABLE_HEIGHT

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The room's (lower, upper) corners."""
        return (np.array([-ROOM_HALF, -ROOM_HALF, self.floor_z]),
                np.array([ROOM_HALF, ROOM_HALF, self.floor_z + ROOM_HEIGHT]))

    def check_cameras(self, centers: np.ndarray) -> None:
        """ValueError unless every camera centre [N, 3] is inside the room and above the table top."""
        lo, hi = self.box
        if (centers[:, 2] <= self.table_z + 1e-3).any():
            raise ValueError(f"background room: cameras at z <= the table top ({self.table_z:.3f}) would see the "
                             "object through the table; use an elevation range above the table (e.g. [-5, 55])")
        if ((centers <= lo) | (centers >= hi)).any():
            raise ValueError("background room: a camera lies outside the room")

    def colour(self, O: torch.Tensor, D: torch.Tensor, light: np.ndarray, ambient: float) -> torch.Tensor:
        """Shaded linear colour [M, 3] of the table/room seen along rays O + t D (O, D [M, 3], D unit)."""
        t, n, alb = self.hit(O, D)
        shade = ambient + (1 - ambient) * torch.clamp(n @ torch.from_numpy(np.asarray(light)).to(n.dtype), min=0)
        return alb * shade[:, None]

    def hit(self, O: torch.Tensor, D: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """First hit of the table or the room: t [M], unit normal [M, 3] (towards the ray) and albedo [M, 3]."""
        O, D = O.double(), D.double()
        M = len(O)
        inf = torch.full((M,), float("inf"), dtype=O.dtype)
        z_top, z_bot = self.table_z, self.table_z - TABLE_THICKNESS
        cands = []   # (t [M], kind)
        for z, kind in ((z_top, 0), (z_bot, 1)):                      # table top / underside
            tz = (z - O[:, 2]) / torch.where(D[:, 2].abs() < 1e-12, torch.full_like(D[:, 2], 1e-12), D[:, 2])
            P = O + tz[:, None] * D
            ok = (tz > 1e-6) & ((P[:, :2] ** 2).sum(1) <= TABLE_RADIUS ** 2)
            ok &= (O[:, 2] > z) if kind == 0 else (O[:, 2] < z)
            cands.append((torch.where(ok, tz, inf), kind))
        for R, zlo, zhi, kind in ((TABLE_RADIUS, z_bot, z_top, 2), (LEG_RADIUS, self.floor_z, z_bot, 3)):
            cands.append((_cylinder(O, D, R, zlo, zhi, inf), kind))
        lo, hi = (torch.from_numpy(x) for x in self.box)
        Dsafe = torch.where(D.abs() < 1e-12, torch.full_like(D, 1e-12), D)
        texit = torch.where(D > 0, (hi - O) / Dsafe, (lo - O) / Dsafe)
        texit = torch.where(D.abs() < 1e-12, torch.full_like(texit, float("inf")), texit)
        tbox, axis = texit.min(1)
        T = torch.stack([c for c, _ in cands] + [tbox], 1)
        t, which = T.min(1)
        P = O + t[:, None] * D
        n = torch.zeros_like(P)
        alb = torch.zeros_like(P)
        wood = self.wood()
        kinds = {0: "top", 1: "bottom", 2: "side", 3: "leg"}
        for k, name in kinds.items():
            s = which == k
            if not bool(s.any()):
                continue
            p = P[s]
            if name in ("top", "bottom"):
                n[s] = torch.tensor([0.0, 0.0, 1.0 if name == "top" else -1.0], dtype=P.dtype)
                u, v = p[:, 0], p[:, 1]
                dim = 1.0 if name == "top" else 0.55
            elif name == "side":
                n[s] = torch.cat([p[:, :2] / TABLE_RADIUS, torch.zeros_like(p[:, :1])], 1)
                u, v = p[:, 0] * 0.999, p[:, 1] * 0.999        # the grain at the rim, stretched down the edge
                dim = 0.8
            else:
                n[s] = torch.cat([p[:, :2] / LEG_RADIUS, torch.zeros_like(p[:, :1])], 1)
                u = torch.atan2(p[:, 1], p[:, 0]) / np.pi * 1.5
                v = (p[:, 2] - self.floor_z) / TABLE_HEIGHT * 3.0 - 1.5
                dim = 0.6
            alb[s] = dim * _sample_square(wood, u, v, TABLE_RADIUS)
        sb = which == len(cands)
        if bool(sb.any()):
            faces = self.faces()
            p, ax, d = P[sb], axis[sb], D[sb]
            up = d.gather(1, ax[:, None]).squeeze(1) > 0
            fid = torch.where(ax == 2, torch.where(up, 1, 0), torch.where(ax == 0, torch.where(up, 2, 3),
                                                                         torch.where(up, 4, 5)))
            nb = torch.zeros_like(p)
            nb[torch.arange(len(p)), ax] = torch.where(up, -1.0, 1.0).to(p.dtype)   # inward
            n[sb] = nb
            ab = torch.zeros_like(p)
            for f in range(6):
                sel = fid == f
                if bool(sel.any()):
                    ab[sel] = _face_albedo(faces[f], f, p[sel], self.floor_z)
            alb[sb] = ab
        return t.float(), n.float(), alb.float()

    def wood(self) -> torch.Tensor:
        return _wood_texture(self.seed)

    def faces(self) -> list[torch.Tensor]:
        return _room_textures(self.seed)


def _cylinder(O: torch.Tensor, D: torch.Tensor, R: float, zlo: float, zhi: float, inf: torch.Tensor) -> torch.Tensor:
    """Nearest t > 0 [M] where rays meet the vertical cylinder x^2 + y^2 = R^2 with zlo <= z <= zhi."""
    a = (D[:, :2] ** 2).sum(1)
    b = 2 * (O[:, :2] * D[:, :2]).sum(1)
    c = (O[:, :2] ** 2).sum(1) - R * R
    disc = b * b - 4 * a * c
    sq = torch.sqrt(torch.clamp(disc, min=0))
    a2 = torch.clamp(2 * a, min=1e-18)
    best = inf.clone()
    for t in ((-b - sq) / a2, (-b + sq) / a2):
        z = O[:, 2] + t * D[:, 2]
        ok = (disc > 0) & (a > 1e-12) & (t > 1e-6) & (z >= zlo) & (z <= zhi)
        best = torch.where(ok & (t < best), t, best)
    return best


def _sample_square(tex: torch.Tensor, u: torch.Tensor, v: torch.Tensor, extent: float) -> torch.Tensor:
    """Albedo [M, 3] of tex [S, S, 3] covering [-extent, extent]^2 at world (u, v) (v grows up the rows' reverse)."""
    s = tex.shape[0]
    scale = (s - 1) / (2 * extent)
    x = ((u + extent) * scale).float()
    y = ((extent - v) * scale).float()
    return bilinear(tex, x, y).double()


def _face_albedo(tex: torch.Tensor, f: int, p: torch.Tensor, floor_z: float) -> torch.Tensor:
    """Albedo [M, 3] on room face f at points p: the photo spans the whole face, upright on walls."""
    th, tw = tex.shape[:2]
    if f in (0, 1):                                   # floor / ceiling: columns along x, rows along y
        cu, cv = p[:, 0] + ROOM_HALF, ROOM_HALF - p[:, 1]
        wu, wv = 2 * ROOM_HALF, 2 * ROOM_HALF
    else:
        along = p[:, 1] if f in (2, 3) else p[:, 0]
        sign = 1.0 if f in (3, 4) else -1.0           # read left to right from inside the room
        cu = sign * along + ROOM_HALF
        cv = floor_z + ROOM_HEIGHT - p[:, 2]
        wu, wv = 2 * ROOM_HALF, ROOM_HEIGHT
    x = (cu / wu * (tw - 1)).float()
    y = (cv / wv * (th - 1)).float()
    return bilinear(tex, x, y).double()


def _blur(x: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Gaussian blur of a 2-D float array, sx along columns and sy along rows (reflected edges)."""
    return cv2.GaussianBlur(x.astype(np.float32), (0, 0), sigmaX=sx, sigmaY=sy, borderType=cv2.BORDER_REFLECT)


def _fine_noise(shape: tuple, rng: np.random.Generator, amp: float) -> np.ndarray:
    n = _blur(rng.standard_normal(shape), 0.8, 0.8) + 0.5 * _blur(rng.standard_normal(shape), 3.0, 3.0)
    return (1 + amp * n / n.std()).astype(np.float32)


@functools.lru_cache(maxsize=2)
def _room_textures(seed: int) -> list[torch.Tensor]:
    """Six linear albedo textures [h, w, 3] (floor, ceiling, +x, -x, +y, -y walls)."""
    rng = np.random.default_rng([seed, 31])
    out = []
    for k, (_, name, tint) in enumerate(_FACES):
        w = int(2 * ROOM_HALF * TEXELS_PER_UNIT)
        h = w if k < 2 else int(ROOM_HEIGHT * TEXELS_PER_UNIT)
        im = cv2.resize(_photo(name), (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float32)
        if tint is not None:
            im = im * np.asarray(tint, np.float32)
        im = np.clip(im * _fine_noise((h, w), rng, 0.12)[..., None], 0, 255).astype(np.uint8)
        out.append(torch.from_numpy(albedo_from_srgb8(im)))
    return out


@functools.lru_cache(maxsize=2)
def _wood_texture(seed: int) -> torch.Tensor:
    """[S, S, 3] linear albedo of a plank table top over [-TABLE_RADIUS, TABLE_RADIUS]^2: planks along
    x with wavy grain, per-plank tone, dark seams and a few knots; seeded."""
    s = WOOD_TEXELS
    rng = np.random.default_rng([seed, 41])
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float64) / (s - 1) * 2 * TABLE_RADIUS - TABLE_RADIUS
    ys = -ys                                               # row 0 = +y
    plank_w = 0.42
    plank = np.floor((ys + TABLE_RADIUS) / plank_w).astype(int)
    n_planks = plank.max() + 1
    shift = rng.uniform(-3, 3, n_planks)[plank]
    tone = rng.uniform(0.8, 1.15, n_planks)[plank]
    warp = cv2.resize(gaussian_filter(rng.standard_normal((64, 64)), 2.5, mode="wrap"), (s, s),
                      interpolation=cv2.INTER_CUBIC).astype(np.float64)
    warp = warp / warp.std()
    x = xs + shift
    # grain: rings of a log cut far away, seen as wavy stripes along x
    r = np.sqrt(((ys - plank * plank_w) * 9.0) ** 2 + (0.35 * np.sin(1.3 * x + plank)) ** 2) + 0.25 * warp
    grain = np.abs(np.sin(2 * np.pi * 2.0 * r)) ** 3
    streak = _blur(rng.standard_normal((s, s)), 12.0, 0.6).astype(np.float64)
    streak = streak / streak.std()
    light = np.array([0.72, 0.48, 0.27])
    dark = np.array([0.33, 0.18, 0.08])
    a = np.clip(1.0 - 0.7 * grain + 0.15 * streak, 0, 1)[..., None]
    col = (dark + (light - dark) * a) * tone[..., None]
    texel = 2 * TABLE_RADIUS / (s - 1)
    for _ in range(30):                                     # knots: dark ellipses with rings
        cx, cy = rng.uniform(-TABLE_RADIUS, TABLE_RADIUS, 2)
        rx, ry = rng.uniform(0.05, 0.12), rng.uniform(0.02, 0.05)
        c0, r0 = int((cx + TABLE_RADIUS) / texel), int((TABLE_RADIUS - cy) / texel)
        w = int(1.4 * rx / texel) + 2
        win = (slice(max(0, r0 - w), r0 + w), slice(max(0, c0 - w), c0 + w))
        q = np.sqrt(((xs[win] - cx) / rx) ** 2 + ((ys[win] - cy) / ry) ** 2)
        k = np.clip(1.3 - q, 0, 1) * (0.6 + 0.4 * np.cos(6 * q))
        col[win] = col[win] * (1 - 0.6 * k[..., None])
    frac = ((ys + TABLE_RADIUS) / plank_w) % 1.0
    seam = np.minimum(frac, 1 - frac) * plank_w < 0.004
    col[seam] *= 0.35
    col *= _fine_noise((s, s), rng, 0.06)[..., None]
    srgb8 = np.clip(col * 255, 0, 255).astype(np.uint8)
    return torch.from_numpy(albedo_from_srgb8(srgb8))


def table_gt_mesh(V: np.ndarray, F: np.ndarray, implicit, center: np.ndarray, radius: float, table_z: float,
                  edge_rel: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """GT mesh of the object standing on the table, inside the sphere (center, radius): the object
    mesh (V [V, 3], F [F, 3]) without the faces that lie on the table top, plus the table-top disc
    clipped to the sphere (every grid triangle with a vertex inside it) minus the object's footprint
    (triangles whose centroid, lifted by 1e-4 radius, has ``implicit`` < 0), with edges <=
    ``edge_rel`` x radius."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    tri = V[F]
    nz = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    on_table = (np.abs(tri[:, :, 2] - table_z) < 1e-5 * radius).all(1) & (nz < 0)
    F_obj = F[~on_table]
    h = float(table_z - center[2])
    rho = np.sqrt(max(radius * radius - h * h, 0.0))
    if rho <= 0:
        return V, F_obj
    step = edge_rel * radius / np.sqrt(2)                  # the grid's diagonal edges are step * sqrt(2)
    m = int(np.ceil(rho / step)) + 1
    g = np.arange(-m, m + 1) * step
    gx, gy = np.meshgrid(center[0] + g, center[1] + g, indexing="xy")
    n = len(g)
    P = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, table_z)], 1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="xy")
    a = (j * n + i).ravel()
    b, c, d = a + 1, a + n, a + n + 1
    T = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])       # upward normals (+z)
    inside = ((P[:, :2] - center[:2]) ** 2).sum(1) <= rho * rho
    inside_xy = ((P[:, :2]) ** 2).sum(1) <= TABLE_RADIUS ** 2
    T = T[inside[T].any(1) & inside_xy[T].all(1)]
    lifted = P[T].mean(1) + [0.0, 0.0, 1e-4 * radius]
    T = T[implicit(lifted) >= 0]
    used, inv = np.unique(T, return_inverse=True)
    Vd, Td = P[used], inv.reshape(-1, 3) + len(V)
    return np.concatenate([V, Vd]), np.concatenate([F_obj, Td])
