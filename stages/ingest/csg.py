"""Solids built from exact SDF primitives (CSG), for objects with thin parts; sphere-traced.

An object is a list of parts (``Shape`` trees); its implicit f is the union (min) of the parts'.
A part combines exact primitives (capsules, tapered capsules, rounded boxes, tori, spheres) by min,
max or the polynomial smooth-min, plus displacement reliefs (grooves, bumps, letters) of bounded
slope. Smooth-min's gradient is a convex mix of its arguments', so every node is ``lipschitz``-
Lipschitz (1 for the primitives, + the slope bound of each relief), and
``f(x) >= |x - center| - radius`` (the reliefs' amplitude and smooth-min's k / 4 are in ``radius``).

``CSGField`` evaluates a part only where its bound ``|x - center| - radius`` is below ``NEAR`` and
lets the bound stand in elsewhere: the value is a lower bound of f everywhere and exact wherever
it is below ``NEAR`` (a part left out has f >= its bound >= NEAR), so sphere-tracing steps f / L
are safe and surface points, normals and GT-mesh nodes near the surface all see the exact f.
Units: world units; points p [M, 3] tensors, values [M].
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from stages.common.marching import sparse_marching_cubes

from .surface import central_gradient, sphere_sections, sphere_trace
from .texture import bilinear, hexaplanar_albedo, hexaplanar_tiles

NEAR = 0.1            # world units: parts further away than this are represented by their bound
MIN_STEP = 2e-4       # world units; far below the thinnest part (0.016) and the relief (>= 0.004)
MAX_ITERS = 600
GT_RESOLUTION = 768   # GT mesh: marching-cubes cells per axis over [-bound, bound]


def _vec(v) -> np.ndarray:
    return np.asarray(v, np.float64).reshape(3)


class Shape(ABC):
    """A node of a CSG tree: ``shape(p [M, 3]) -> f [M]`` with ``center`` [3], ``radius`` (bound:
    f(x) >= |x - center| - radius) and ``lipschitz`` (bound of |grad f|)."""
    center: np.ndarray
    radius: float
    lipschitz: float = 1.0

    @abstractmethod
    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        """Signed distance bound f [M] at points p [M, 3] (each primitive and operator defines it)."""

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """An axis-aligned box (lo [3], hi [3]) holding the surface (tighter than the sphere)."""
        return self.center - self.radius, self.center + self.radius


def _const(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(a, dtype=like.dtype)


@dataclass
class Sphere(Shape):
    c: Sequence[float]
    r: float

    def __post_init__(self):
        self.center, self.radius = _vec(self.c), float(self.r)

    def __call__(self, p):
        return (p - _const(self.center, p)).norm(dim=1) - self.r


@dataclass
class Capsule(Shape):
    """Segment a-b thickened by r."""
    a: Sequence[float]
    b: Sequence[float]
    r: float

    def __post_init__(self):
        a, b = _vec(self.a), _vec(self.b)
        self.center = (a + b) / 2
        self.radius = float(np.linalg.norm(b - a) / 2 + self.r)

    def __call__(self, p):
        a, ba = _const(_vec(self.a), p), _const(_vec(self.b) - _vec(self.a), p)
        pa = p - a
        h = torch.clamp(pa @ ba / float(ba @ ba), 0, 1)
        return (pa - h[:, None] * ba).norm(dim=1) - self.r

    def box(self):
        a, b = _vec(self.a), _vec(self.b)
        return np.minimum(a, b) - self.r, np.maximum(a, b) + self.r


@dataclass
class Capsules(Shape):
    """The union (min) of many capsules, evaluated at once: segments [K, 2, 3], radii [K]."""
    segments: np.ndarray
    radii: np.ndarray
    CHUNK = 65536

    def __post_init__(self):
        seg = np.asarray(self.segments, np.float64).reshape(-1, 2, 3)
        self.segments, self.radii = seg, np.broadcast_to(np.asarray(self.radii, np.float64), (len(seg),)).copy()
        self.center, self.radius = _enclosing([((a + b) / 2, float(np.linalg.norm(b - a) / 2 + r))
                                               for (a, b), r in zip(self.segments, self.radii)])

    def box(self):
        r = self.radii[:, None]
        return (np.minimum(self.segments[:, 0], self.segments[:, 1]) - r).min(0), \
            (np.maximum(self.segments[:, 0], self.segments[:, 1]) + r).max(0)

    def __call__(self, p):
        # |q - a - h ba|^2 expanded into [m, K] dot products (two matmuls instead of [m, K, 3] arrays),
        # about the capsules' common centre: the cancellation costs ~eps * |q - centre|^2 / r, ~5e-7
        # of distance in float32 for parts 0.3 across
        a = self.segments[:, 0] - self.center
        ba = self.segments[:, 1] - self.segments[:, 0]
        A, BA = _const(a.T, p), _const(ba.T, p)                                # [3, K]
        bb, aba, aa = (_const(v, p) for v in ((ba * ba).sum(1), (a * ba).sum(1), (a * a).sum(1)))
        r = _const(self.radii, p)
        out = []
        c = _const(self.center, p)
        for q in p.split(self.CHUNK):
            q = q - c
            t = q @ BA - aba                                                   # (q - a) . ba  [m, K]
            h = torch.clamp(t / bb, 0, 1)
            d2 = (q * q).sum(1, keepdim=True) - 2 * (q @ A) + aa - h * (2 * t - h * bb)
            out.append((torch.sqrt(torch.clamp(d2, min=0)) - r).min(1).values)
        return torch.cat(out) if out else p.new_zeros(0)


@dataclass
class RoundCone(Shape):
    """Spheres of radius ra at a and rb at b joined by their common tangent cone (exact distance,
    after I. Quilez's sdRoundCone)."""
    a: Sequence[float]
    b: Sequence[float]
    ra: float
    rb: float

    def __post_init__(self):
        a, b = _vec(self.a), _vec(self.b)
        self.center = (a + b) / 2
        self.radius = float(np.linalg.norm(b - a) / 2 + max(self.ra, self.rb))
        if np.linalg.norm(b - a) <= abs(self.ra - self.rb):
            raise ValueError("RoundCone: one end sphere contains the other; use a Sphere")

    def box(self):
        a, b = _vec(self.a), _vec(self.b)
        return np.minimum(a - self.ra, b - self.rb), np.maximum(a + self.ra, b + self.rb)

    def __call__(self, p):
        a, ba = _const(_vec(self.a), p), _const(_vec(self.b) - _vec(self.a), p)
        l2 = float(ba @ ba)
        rr = self.ra - self.rb
        a2 = l2 - rr * rr
        pa = p - a
        y = pa @ ba
        z = y - l2
        x2 = ((pa * l2 - y[:, None] * ba) ** 2).sum(1)
        y2, z2 = y * y * l2, z * z * l2
        k = math.copysign(rr * rr, rr) * x2
        cap_b = torch.sign(z) * a2 * z2 > k
        cap_a = torch.sign(y) * a2 * y2 < k
        side = (torch.sqrt(torch.clamp(x2 * a2 / l2, min=0)) + y * rr) / l2 - self.ra
        return torch.where(cap_b, torch.sqrt(x2 + z2) / l2 - self.rb,
                           torch.where(cap_a, torch.sqrt(x2 + y2) / l2 - self.ra, side))


@dataclass
class Box(Shape):
    """Box of half extents ``half`` about ``c`` with edges rounded by ``round`` (inside the half
    extents), axes the columns of ``axes`` (world_from_local rotation; identity by default)."""
    c: Sequence[float]
    half: Sequence[float]
    round: float = 0.0
    axes: np.ndarray | None = None

    def __post_init__(self):
        self.center = _vec(self.c)
        self.radius = float(np.linalg.norm(self.half))
        self._R = np.eye(3) if self.axes is None else np.asarray(self.axes, np.float64)

    def box(self):
        ext = np.abs(self._R) @ _vec(self.half)
        return self.center - ext, self.center + ext

    def __call__(self, p):
        q = ((p - _const(self.center, p)) @ _const(self._R, p)).abs() - _const(_vec(self.half) - self.round, p)
        outside = torch.clamp(q, min=0).norm(dim=1)
        inside = torch.clamp(q.max(1).values, max=0)
        return outside + inside - self.round


@dataclass
class Torus(Shape):
    """Ring of major radius R (centre line) and tube radius r about ``c``, in the plane normal to ``axis``."""
    c: Sequence[float]
    R: float
    r: float
    axis: Sequence[float] = (0.0, 0.0, 1.0)

    def __post_init__(self):
        self.center = _vec(self.c)
        self.radius = float(self.R + self.r)

    def __call__(self, p):
        n = _vec(self.axis) / np.linalg.norm(self.axis)
        q = p - _const(self.center, p)
        h = q @ _const(n, p)
        rho = (q - h[:, None] * _const(n, p)).norm(dim=1)
        return torch.sqrt((rho - self.R) ** 2 + h * h) - self.r


def smooth_min(a: torch.Tensor, b: torch.Tensor, k: float) -> torch.Tensor:
    """Polynomial smooth minimum (k = blend width; min(a, b) - k/4 <= result <= min(a, b))."""
    if k <= 0:
        return torch.minimum(a, b)
    h = torch.clamp(0.5 + 0.5 * (b - a) / k, 0, 1)
    return b + h * (a - b) - k * h * (1 - h)


@dataclass
class Union(Shape):
    """min over ``parts`` (smooth with blend width k > 0)."""
    parts: Sequence[Shape]
    k: float = 0.0

    def __post_init__(self):
        self.center, self.radius = _enclosing([(s.center, s.radius) for s in self.parts])
        self.radius += self.k / 4
        self.lipschitz = max(s.lipschitz for s in self.parts)

    def box(self):
        lo, hi = zip(*(s.box() for s in self.parts))
        return np.min(lo, 0) - self.k / 4, np.max(hi, 0) + self.k / 4

    def __call__(self, p):
        out = self.parts[0](p)
        for s in self.parts[1:]:
            out = smooth_min(out, s(p), self.k)
        return out


@dataclass
class Intersect(Shape):
    """max(a, b): the part of ``a`` inside ``b``."""
    a: Shape
    b: Shape

    def __post_init__(self):
        self.center, self.radius = self.a.center, self.a.radius
        self.lipschitz = max(self.a.lipschitz, self.b.lipschitz)

    def box(self):
        return self.a.box()

    def __call__(self, p):
        return torch.maximum(self.a(p), self.b(p))


@dataclass
class Relief(Shape):
    """``shape`` displaced inwards by ``depth * g(p)``, g in [-1, 1] with |grad g| <= ``slope`` / depth
    (g > 0 carves, g < 0 raises)."""
    shape: Shape
    g: Callable[[torch.Tensor], torch.Tensor]
    depth: float
    slope: float

    def __post_init__(self):
        self.center, self.radius = self.shape.center, self.shape.radius + abs(self.depth)
        self.lipschitz = self.shape.lipschitz + self.slope

    def box(self):
        lo, hi = self.shape.box()
        return lo - abs(self.depth), hi + abs(self.depth)

    def __call__(self, p):
        return self.shape(p) + self.depth * self.g(p)


@dataclass
class Moved(Shape):
    """``shape`` translated by ``offset``."""
    shape: Shape
    offset: Sequence[float]

    def __post_init__(self):
        self.center = self.shape.center + _vec(self.offset)
        self.radius, self.lipschitz = self.shape.radius, self.shape.lipschitz

    def box(self):
        lo, hi = self.shape.box()
        return lo + _vec(self.offset), hi + _vec(self.offset)

    def __call__(self, p):
        return self.shape(p - _const(_vec(self.offset), p))


def _enclosing(spheres: list[tuple[np.ndarray, float]]) -> tuple[np.ndarray, float]:
    """A sphere holding every (centre, radius) sphere (centre: the bounding box's)."""
    lo = np.min([c - r for c, r in spheres], 0)
    hi = np.max([c + r for c, r in spheres], 0)
    c = (lo + hi) / 2
    return c, float(max(np.linalg.norm(ci - c) + r for ci, r in spheres))


# -- reliefs: g(p) in [-1, 1] and the slope of g (per world unit) -------------------------------
def grooves(origin, direction, period: float, width: float, phase: float = 0.0):
    """Parallel grooves across ``direction`` every ``period``, each a raised cosine of half-width
    ``width``: (g, slope of g)."""
    o, u = _vec(origin), _vec(direction) / np.linalg.norm(direction)

    def g(p):
        s = (p - _const(o, p)) @ _const(u, p) / period + phase
        d = (s - torch.round(s)).abs() * period            # distance to the nearest groove centre
        return torch.where(d < width, 0.5 * (1 + torch.cos(math.pi * d / width)), torch.zeros_like(d))
    return g, math.pi / (2 * width)


def hammered(wavelength: float, seed: int):
    """Bumps: a product of three sines along random orthogonal axes: (g, slope of g)."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    ph = rng.uniform(0, 2 * np.pi, 3)
    k = 2 * np.pi / wavelength

    def g(p):
        x = p @ _const(Q, p) * k + _const(ph, p)
        return -torch.sin(x[:, 0]) * torch.sin(x[:, 1]) * torch.sin(x[:, 2])
    return g, k * math.sqrt(3)


def letters(raster: np.ndarray, origin, right, up, texel: float, reach: float):
    """Carved letters: raster [h, w] in [0, 1] (row 0 at the top) laid on the plane through
    ``origin`` (the raster's centre) spanned by unit vectors ``right`` and ``up``, ``texel`` world
    units per raster pixel, fading out linearly within ``reach`` of the plane: (g, slope of g)."""
    o, r, u = _vec(origin), _vec(right), _vec(up)
    nrm = np.cross(r, u)
    h, w = raster.shape
    tex = torch.from_numpy(np.ascontiguousarray(raster, np.float32))[..., None]
    r64 = raster.astype(np.float64)
    dx, dy = np.abs(np.diff(r64, axis=1)).max(), np.abs(np.diff(r64, axis=0)).max()
    slope = float(np.hypot(dx, dy) / texel + 1.0 / reach)     # bilinear slopes <= neighbour steps

    def g(p):
        q = p - _const(o, p)
        x = q @ _const(r, p) / texel + (w - 1) / 2
        y = (h - 1) / 2 - q @ _const(u, p) / texel
        val = bilinear(tex, x.float(), y.float())[:, 0].to(p.dtype)
        inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        fade = torch.clamp(1 - (q @ _const(nrm, p)).abs() / reach, min=0)
        return torch.where(inside, val, torch.zeros_like(val)) * fade
    return g, slope


# -- the field -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ThinFeature:
    """A thin part, for tests: the part's medial ``point``, a unit direction ``across`` it, and its
    full ``width`` along that direction (world units)."""
    name: str
    point: tuple[float, float, float]
    across: tuple[float, float, float]
    width: float


@dataclass
class CSGObject:
    name: str
    parts: list[Shape]
    thin: list[ThinFeature] = field(default_factory=list)


class CSGField:
    """The union of a CSG object's parts as a sphere-traced surface (see ``SurfaceField``)."""

    def __init__(self, obj: CSGObject, mesh_resolution: int = GT_RESOLUTION):
        self.obj = obj
        self.mesh_resolution = int(mesh_resolution)
        self.parts = obj.parts
        self._centers = torch.from_numpy(np.stack([p.center for p in self.parts]))
        self._radii = torch.tensor([p.radius for p in self.parts], dtype=torch.float64)
        boxes = [p.box() for p in self.parts]
        corners = np.array([c for lo, hi in boxes for c in (lo, hi)])
        # the GT mesh grid's half-width (the boxes hold the surface) and the tracer's bounding sphere
        self.cube = float(np.abs(corners).max()) * 1.01 + 1e-3
        self.bound = float(max(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))) for lo, hi in boxes)) * 1.01 + 1e-3

    def _eval(self, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(f [M], safe step [M]) at P [M, 3] (P's dtype); f exact below NEAR, a lower bound above;
        the step is the smallest over parts of f_part / lipschitz_part (a left-out part: its bound)."""
        bnd = torch.cdist(P, self._centers.to(P.dtype), compute_mode="donot_use_mm_for_euclid_dist") \
            - self._radii.to(P.dtype)
        near = bnd < NEAR
        out = torch.where(near, torch.full_like(bnd, float("inf")), bnd).min(1).values
        step = out.clone()
        for k, part in enumerate(self.parts):
            sel = torch.nonzero(near[:, k]).squeeze(1)
            if len(sel):
                v = part(P.index_select(0, sel))
                out[sel] = torch.minimum(out[sel], v)
                step[sel] = torch.minimum(step[sel], v / part.lipschitz)
        return out, step

    def f(self, P: torch.Tensor) -> torch.Tensor:
        """Implicit [M] at P [M, 3]: exact below NEAR, a lower bound above."""
        return self._eval(P)[0]

    def f_np(self, pts: np.ndarray, chunk: int = 262144) -> np.ndarray:
        """f [M] (float64) at points [M, 3], in chunks (bounded memory for the GT mesh's grids)."""
        P = torch.as_tensor(np.asarray(pts, np.float64))
        return torch.cat([self.f(q) for q in P.split(chunk)]).numpy() if len(P) else np.zeros(0)

    def sdf_np(self, pts: np.ndarray, h: float = 2e-4) -> np.ndarray:
        P = torch.as_tensor(np.asarray(pts, np.float64))
        return (self.f(P) / torch.clamp(central_gradient(self.f, P, h).norm(dim=1), min=1e-6)).numpy()

    def normal(self, P: torch.Tensor, h: float = 2e-4) -> torch.Tensor:
        g = central_gradient(self.f, P.double(), h)
        return (g / torch.clamp(g.norm(dim=1, keepdim=True), min=1e-12)).to(torch.float32)

    def _march(self, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fv, step = self._eval(P)
        return fv, torch.clamp(step, min=MIN_STEP)

    def trace(self, O: torch.Tensor, D: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        tn, tf = sphere_sections(O, D, self.bound)
        # march in the rays' dtype; refine the crossing with f in float64 (exact to the last bit the
        # float32 t can hold, where Capsules' expanded form would leave ~1e-6)
        t, hit = sphere_trace(O, D, tn, tf, self._march, lambda P: self.f(P.double()).to(P.dtype), MAX_ITERS)
        return t, hit, torch.zeros(len(O), 0, dtype=O.dtype)

    def texture(self, resolution: int) -> torch.Tensor:
        """Six photo tiles, ~1.3 texels per pixel of the render across the object."""
        return torch.from_numpy(hexaplanar_tiles(self.obj.name, int(np.clip(1.3 * resolution, 256, 1024))))

    def albedo(self, tex: torch.Tensor, uv: torch.Tensor, P: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        return hexaplanar_albedo(tex, P, n, self.bound)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """GT mesh by sparse marching cubes of f over [-cube, cube]^3, ``mesh_resolution`` cells per
        axis (768: cells of ~2.4e-3 for the built-in objects); the coarse pass uses cells 4 (or 2, 1) times
        larger, small enough that every node it marks near the surface sees the exact f (< NEAR)."""
        res = self.mesh_resolution
        for r in (4, 2, 1):
            if res % r == 0 and 1.5 * math.sqrt(3) * 2 * self.cube * r / res < NEAR:
                break
        else:
            raise ValueError(f"CSGField.mesh: {res} cells per axis is too coarse for NEAR = {NEAR}")
        V, F, _ = sparse_marching_cubes(self.f_np, resolution=res, coarse=res // r, bound=self.cube)
        return V, F
