"""Built-in objects with thin parts (not solids of revolution), as CSG trees of exact primitives.

- ``chair``: a seat with plank grooves, four tapered legs with ring grooves, thin stretchers
  between the legs, a back of thin spindles under a top rail with carved letters.
- ``creature``: a four-legged lizard with bumpy scales, a thin ribbed sail on its back, two horns,
  a tail that thins to a point, eyes and three thin claws per foot.
- ``tower``: a tapering lattice mast (legs, rings and X braces) on a plinth with carved letters,
  a groove and rivets, topped by a ring and an antenna.

The thinnest parts (stretchers, spindles, sail, braces, claws, horn and antenna tips) are 0.012 to
0.016 world units across, <= 2 % of each object's bounding radius (~0.95); the relief (grooves,
bumps, letter strokes) is 0.2-0.6 % of the radius deep and ~1 % wide. Every object fits a sphere
of radius ~0.95 about its bounding-box centre near the origin, z up, like the radius-map objects.
Each ``ThinFeature`` names a thin part's medial point, for tests.
"""
from __future__ import annotations

import numpy as np

from .csg import (Box, Capsule, Capsules, CSGObject, Intersect, Moved, Relief, RoundCone, Shape, Sphere,
                  ThinFeature, Torus, Union, grooves, hammered, letters)
from .objects import THIN_OBJECTS, carve_text

THIN = 0.008          # half-width of the thinnest parts, world units


def relief(shape: Shape, depth: float, g_slope) -> Relief:
    """``shape`` displaced by depth * g (depth > 0 carves, < 0 raises), g_slope = (g, slope of g)."""
    g, slope = g_slope
    return Relief(shape, g, depth, abs(depth) * slope)


def text_plate(text: str, height: float, px: int = 30, thick: int = 4, blur: float = 1.5) -> tuple[np.ndarray, float]:
    """(raster [h, w] in [0, 1] with the letters, texel size in world units) for letters ``height`` tall."""
    nu = int(0.9 * px * len(text)) + 40
    return carve_text((2 * px + 16, nu), text, px + 8, px, thick, blur, flip=False), height / px


def _chair(seed: int) -> CSGObject:
    s = 0.955
    P = lambda *v: tuple(s * x for x in v)  # noqa: E731
    seat = relief(Box(P(0, 0, -0.06), P(0.40, 0.38, 0.04), 0.012), 0.006,
                  grooves((0, 0, 0), (1, 0, 0), period=s * 0.16, width=0.01, phase=0.5))   # plank joints
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg = RoundCone(P(0.34 * sx, 0.32 * sy, -0.09), P(0.37 * sx, 0.35 * sy, -0.86), s * 0.032, s * 0.02)
            legs.append(relief(leg, 0.004, grooves((0, 0, 0), (0, 0, 1), period=s * 0.12, width=0.008)))
    z, xl, yl = s * -0.55, s * 0.358, s * 0.338                          # the legs' axes at the stretchers
    stretchers = Capsules([((-xl, -yl, z), (xl, -yl, z)), ((-xl, yl, z), (xl, yl, z)),
                           ((-xl, -yl, z + 0.05), (-xl, yl, z + 0.05)), ((xl, -yl, z + 0.05), (xl, yl, z + 0.05))], THIN)
    posts = [Capsule(P(0.34 * sx, 0.32, -0.06), P(0.36 * sx, 0.40, 0.78), s * 0.026) for sx in (-1, 1)]
    spindles = Capsules([(P(x, 0.335, -0.03), P(x, 0.385, 0.70)) for x in (-0.2, -0.1, 0.0, 0.1, 0.2)], THIN)
    raster, texel = text_plate("SIT  HERE  15", s * 0.05)
    rail = relief(Box(P(0, 0.39, 0.74), P(0.345, 0.02, 0.06), 0.008), 0.006,
                  letters(raster, P(0, 0.37, 0.745), (1, 0, 0), (0, 0, 1), texel, reach=0.012))
    thin = [ThinFeature("front stretcher", (0.1, -yl, z), (0, 0, 1), 2 * THIN),
            ThinFeature("middle spindle", P(0.0, 0.36, 0.335), (1, 0, 0), 2 * THIN)]
    return CSGObject("chair", [seat, *legs, stretchers, *posts, spindles, rail], thin)


def _creature_leg(s: float, hip, sy: int) -> Shape:
    hx, hy, hz = hip
    knee, ankle = (hx + 0.02, sy * 0.22, -0.25), (hx + 0.05, sy * 0.24, -0.50)
    limb = Union([RoundCone(tuple(s * v for v in hip), tuple(s * v for v in knee), s * 0.065, s * 0.04),
                  RoundCone(tuple(s * v for v in knee), tuple(s * v for v in ankle), s * 0.04, s * 0.03),
                  Sphere((s * ankle[0], s * ankle[1], s * (ankle[2] - 0.02)), s * 0.04)], k=0.03)
    ax, ay, az = (s * v for v in ankle)
    claws = [Capsule((ax + 0.02, ay + dy, az - 0.035), (ax + 0.085, ay + 1.6 * dy, az - 0.055), THIN * 0.875)
             for dy in (-0.025, 0.0, 0.025)]
    return Union([limb, *claws])


def _creature(seed: int) -> CSGObject:
    s = 1.13
    P = lambda *v: tuple(s * x for x in v)  # noqa: E731
    body = Union([RoundCone(P(-0.30, 0, 0.0), P(0.20, 0, 0.04), s * 0.17, s * 0.15),
                  RoundCone(P(0.20, 0, 0.05), P(0.42, 0, 0.25), s * 0.11, s * 0.07),
                  RoundCone(P(0.42, 0, 0.27), P(0.66, 0, 0.22), s * 0.085, s * 0.045),
                  RoundCone(P(-0.28, 0, 0.0), P(-0.60, 0, -0.12), s * 0.11, s * 0.05)], k=0.06)
    body = relief(body, -0.005, hammered(s * 0.07, seed))                   # scales
    tail_tip = (s * -0.90, s * 0.10, s * -0.10)
    tail = RoundCone(P(-0.60, 0, -0.12), tail_tip, s * 0.05, THIN)
    horns, eyes = [], []
    for sy in (-1, 1):
        horns.append(RoundCone(P(0.44, 0.05 * sy, 0.33), P(0.30, 0.14 * sy, 0.56), s * 0.024, 0.0075))
        eyes.append(Sphere(P(0.53, 0.062 * sy, 0.30), s * 0.022))
    fin_c = P(-0.05, 0, 0.27)
    sail = Intersect(Box(fin_c, (s * 0.30, THIN, s * 0.16), 0.004), Sphere(P(-0.05, 0, -0.10), s * 0.46))
    sail = relief(sail, -0.003, grooves(fin_c, (1, 0, 0), period=s * 0.05, width=0.008, phase=0.5))  # ribs
    legs = [_creature_leg(s, (hx, sy * 0.10, -0.04), sy) for hx in (0.12, -0.24) for sy in (-1, 1)]
    axis = np.subtract(P(0.30, 0.14, 0.56), P(0.44, 0.05, 0.33))
    across = np.cross(axis, (1.0, 0, 0))
    thin = [("sail", (fin_c[0], 0.0, s * 0.33), (0, 1, 0), 2 * THIN), ("tail tip", tail_tip, (0, 0, 1), 2 * THIN),
            ("horn tip", P(0.30, 0.14, 0.56), tuple(across / np.linalg.norm(across)), 0.015)]
    shift = np.array([0.11, 0.0, 0.0])                   # the bounding box's centre to the origin
    return CSGObject("creature", [Moved(p, shift) for p in [body, tail, *horns, *eyes, sail, *legs]],
                     [ThinFeature(n, tuple(np.add(q, shift)), a, w) for n, q, a, w in thin])


def _tower(seed: int) -> CSGObject:
    s = 0.95
    levels = np.linspace(-0.73, 0.62, 9) * s
    half = lambda zz: s * 0.20 - 0.15 * (zz / s + 0.73) / 1.35 * s  # noqa: E731 - the mast's half-width
    corners = ((1, 1), (-1, 1), (-1, -1), (1, -1))
    parts: list[Shape] = []
    for z0, z1 in zip(levels[:-1], levels[1:]):
        w0, w1 = half(z0), half(z1)
        seg, rad = [], []
        for a, b in zip(corners, corners[1:] + corners[:1]):
            seg += [((a[0] * w0, a[1] * w0, z0), (a[0] * w1, a[1] * w1, z1)),     # leg
                    ((a[0] * w0, a[1] * w0, z0), (b[0] * w0, b[1] * w0, z0)),     # ring
                    ((a[0] * w0, a[1] * w0, z0), (b[0] * w1, b[1] * w1, z1)),     # X brace
                    ((b[0] * w0, b[1] * w0, z0), (a[0] * w1, a[1] * w1, z1))]
            rad += [s * 0.016, 0.009, THIN, THIN]
        parts.append(Capsules(seg, rad))
    top = levels[-1]
    wt = half(top)
    parts.append(Capsules([((a[0] * wt, a[1] * wt, top), (b[0] * wt, b[1] * wt, top))
                           for a, b in zip(corners, corners[1:] + corners[:1])], 0.009))
    parts += [Box((0, 0, top + 0.02), (wt + 0.01, wt + 0.01, 0.018), 0.006),
              Torus((0, 0, top + 0.045), s * 0.10, 0.009),
              RoundCone((0, 0, top + 0.03), (0, 0, s * 0.95), s * 0.02, 0.006)]
    zp = s * -0.80
    raster, texel = text_plate("MAST  15", s * 0.06)
    plinth = relief(Box((0, 0, zp), (s * 0.30, s * 0.30, s * 0.07), 0.01), 0.006,
                    letters(raster, (0, -s * 0.30, zp), (1, 0, 0), (0, 0, 1), texel, reach=0.015))
    plinth = relief(plinth, 0.005, grooves((0, 0, zp + s * 0.045), (0, 0, 1), period=10.0, width=0.008))
    rivets = [Sphere((x * s * 0.25, y * s * 0.25, zp + s * 0.07), 0.008) for x in (-1, 0, 1) for y in (-1, 0, 1)
              if (x, y) != (0, 0)]
    parts += [plinth, Union(rivets)]
    z0, z1 = levels[3], levels[4]
    w0, w1 = half(z0), half(z1)
    q = (np.array((1 * w0, -1 * w0, z0)) * 0.75 + np.array((-1 * w1, -1 * w1, z1)) * 0.25)  # on a -y face brace
    thin = [ThinFeature("face brace", tuple(q), (0, 1, 0), 2 * THIN),
            ThinFeature("antenna tip", (0, 0, s * 0.95), (1, 0, 0), 0.012)]
    return CSGObject("tower", parts, thin)


_BUILDERS = {"chair": _chair, "creature": _creature, "tower": _tower}


def build_csg_object(name: str, seed: int = 0) -> CSGObject:
    """The CSG object ``name`` (one of THIN_OBJECTS); ``seed`` draws its random relief phases."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown thin object {name!r}; choose one of {', '.join(THIN_OBJECTS)}")
    return _BUILDERS[name](seed)
