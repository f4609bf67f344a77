"""Procedural objects with fine relief, each one radius map over a 2D parameter grid.

Two families, both star-shaped so one radius map describes the whole closed surface:
- ``cyl``: about the z axis, rho = R(theta, z) for z in [z0, z1], flat caps at z0 and z1.
- ``sph``: about the origin, |x| = R(theta, phi) with phi the polar angle from +z.
The map ``R[v, u]`` (v rows along z or phi, u columns along theta, periodic) holds body profile plus
relief (carved letters rasterised with cv2.putText, grooves/flutes, bumps at several scales). The
surface is the *piecewise-linear* interpolation of the map on the same triangulation as the GT mesh
(cell split along the 10-01 diagonal), so the rendered surface and the GT mesh agree to ~1e-5.
Units: world units; every object fits a sphere of radius ~1 about the origin.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.ndimage import gaussian_filter

OBJECTS = ("vase", "column", "bust", "totem", "urn")
THIN_OBJECTS = ("chair", "creature", "tower")       # CSG solids with thin parts: csg_objects.py
BUILTIN_OBJECTS = OBJECTS + THIN_OBJECTS


@dataclass(frozen=True)
class ObjectMaps:
    name: str
    family: str            # "cyl" | "sph"
    R: np.ndarray          # [Nv, Nu] float32 radius map, world units
    v_range: tuple         # (z0, z1) for cyl; (0, pi) for sph
    lipschitz: float       # bound on |grad f| of the implicit f (for sphere tracing)


def carve_text(shape: tuple[int, int], text: str, row: float, height_px: int, thick: int,
               blur: float, flip: bool = True) -> np.ndarray:
    """[Nv, Nu] in [0, 1]: letters (1) rasterised along u, centred on map row ``row``. ``flip``: map
    rows grow upwards (cyl: v along +z), so draw upside down to read upright on the surface."""
    nv, nu = shape
    scale = cv2.getFontScaleFromHeight(cv2.FONT_HERSHEY_DUPLEX, height_px, thick)
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_DUPLEX, scale, thick)
    img = np.zeros((nv, max(nu, tw + 8)), np.uint8)
    y = (nv - 1 - row) if flip else row
    cv2.putText(img, text, (max(0, (nu - tw) // 2), int(y + th / 2)), cv2.FONT_HERSHEY_DUPLEX, scale, 255,
                thick, cv2.LINE_AA)
    m = img[:, :nu].astype(np.float32) / 255.0
    m = m[::-1] if flip else m
    return gaussian_filter(m, blur, mode=("nearest", "wrap"))


def _noise(rng: np.random.Generator, shape, sigma: float, region: np.ndarray | None = None) -> np.ndarray:
    """Band-limited noise with unit std, periodic along u."""
    n = gaussian_filter(rng.standard_normal(shape), sigma, mode=("nearest", "wrap"))
    n /= n.std() + 1e-12
    return n if region is None else n * region


def _band(x: np.ndarray, lo: float, hi: float, soft: float) -> np.ndarray:
    """Smooth indicator of lo <= x <= hi."""
    return 1.0 / (1 + np.exp(-(x - lo) / soft)) * 1.0 / (1 + np.exp((x - hi) / soft))


def _cyl_grid(nv: int, nu: int, z0: float, z1: float):
    th = -np.pi + 2 * np.pi * np.arange(nu) / nu
    z = np.linspace(z0, z1, nv)
    return np.meshgrid(th, z)  # TH, Z [Nv, Nu]


def _vase(rng) -> tuple[np.ndarray, tuple]:
    nv, nu, z0, z1 = 512, 768, -0.9, 0.9
    TH, Z = _cyl_grid(nv, nu, z0, z1)
    prof = PchipInterpolator([-0.9, -0.7, -0.2, 0.3, 0.55, 0.8, 0.9], [0.34, 0.45, 0.62, 0.45, 0.30, 0.38, 0.42])
    R = prof(Z)
    rows = np.linspace(z0, z1, nv)
    text_row = np.searchsorted(rows, -0.2)
    letters = carve_text((nv, nu), "FINE DETAIL  3D  VASE", text_row, 40, 5, 1.2)
    R -= 0.018 * letters
    for zc in (0.12, 0.17):  # two thin grooves
        R -= 0.010 * np.exp(-0.5 * ((Z - zc) / 0.006) ** 2)
    beads = np.cos(24 * TH) * np.exp(-0.5 * ((Z + 0.55) / 0.03) ** 2)  # a bead band
    R += 0.015 * np.clip(beads, 0, None)
    top = _band(Z, 0.3, 0.9, 0.03)
    R += top * (0.012 * _noise(rng, (nv, nu), 24) + 0.005 * _noise(rng, (nv, nu), 6) + 0.002 * _noise(rng, (nv, nu), 2))
    R += 0.0015 * _noise(rng, (nv, nu), 3)
    return R, (z0, z1)


def _column(rng) -> tuple[np.ndarray, tuple]:
    nv, nu, z0, z1 = 512, 768, -0.95, 0.95
    TH, Z = _cyl_grid(nv, nu, z0, z1)
    prof = PchipInterpolator([-0.95, -0.85, -0.75, -0.65, 0.4, 0.7, 0.8, 0.9, 0.95],
                             [0.62, 0.62, 0.50, 0.44, 0.40, 0.46, 0.60, 0.62, 0.62])
    R = prof(Z)
    shaft = _band(Z, -0.62, 0.38, 0.015)
    R -= 0.025 * shaft * np.clip(np.cos(20 * TH), 0, None) ** 2          # flutes
    rows = np.linspace(z0, z1, nv)
    letters = carve_text((nv, nu), "COLVMNA  SPQR  MMXXVI", np.searchsorted(rows, 0.56), 34, 4, 1.0)
    R -= 0.015 * letters
    for zc in (-0.8, -0.7, 0.75, 0.87):
        R += 0.012 * np.exp(-0.5 * ((Z - zc) / 0.012) ** 2)              # torus rings
    R += shaft * (0.006 * _noise(rng, (nv, nu), 16) + 0.002 * _noise(rng, (nv, nu), 3))  # weathering
    return R, (z0, z1)


def _totem(rng) -> tuple[np.ndarray, tuple]:
    nv, nu, z0, z1 = 512, 768, -0.95, 0.95
    TH, Z = _cyl_grid(nv, nu, z0, z1)
    n = 4.0
    R = 0.5 / (np.abs(np.cos(TH)) ** n + np.abs(np.sin(TH)) ** n) ** (1 / n)   # rounded square
    face_th = np.mod(TH + np.pi / 4, np.pi / 2) - np.pi / 4                     # angle from face centre
    for zc in (-0.6, 0.0, 0.6):                                                  # three tiers of faces
        for ex in (-0.28, 0.28):                                                 # eye sockets
            R -= 0.03 * np.exp(-0.5 * (((face_th - ex) / 0.09) ** 2 + ((Z - zc - 0.1) / 0.05) ** 2))
        R += 0.05 * np.exp(-0.5 * ((face_th / 0.07) ** 2 + ((Z - zc) / 0.09) ** 2))   # nose
        R -= 0.012 * np.exp(-0.5 * ((Z - zc + 0.12) / 0.01) ** 2) * (np.abs(face_th) < 0.35)  # mouth
        R -= 0.02 * np.exp(-0.5 * ((Z - zc - 0.28) / 0.012) ** 2)                  # tier groove
    rows = np.linspace(z0, z1, nv)
    R -= 0.015 * carve_text((nv, nu), "TOTEM  42  TOTEM  42", np.searchsorted(rows, -0.87), 30, 4, 1.0)
    R += 0.01 * _noise(rng, (nv, nu), 20) + 0.003 * _noise(rng, (nv, nu), 5) + 0.0015 * _noise(rng, (nv, nu), 1.5)
    return R, (z0, z1)


def _urn(rng) -> tuple[np.ndarray, tuple]:
    nv, nu, z0, z1 = 512, 768, -0.85, 0.85
    TH, Z = _cyl_grid(nv, nu, z0, z1)
    prof = PchipInterpolator([-0.85, -0.6, 0.0, 0.5, 0.7, 0.85], [0.30, 0.55, 0.66, 0.48, 0.36, 0.44])
    R = prof(Z)
    R -= 0.02 * _band(Z, -0.5, 0.45, 0.02) * np.clip(np.cos(12 * TH + 9 * Z), 0, None) ** 3   # spiral grooves
    rows = np.linspace(z0, z1, nv)
    R -= 0.014 * carve_text((nv, nu), "URN  OF  FINE  RELIEF", np.searchsorted(rows, 0.6), 30, 4, 1.0)
    R += 0.008 * _noise(rng, (nv, nu), 30) + 0.004 * _noise(rng, (nv, nu), 8) + 0.0015 * _noise(rng, (nv, nu), 2)
    return R, (z0, z1)


def _bust(rng) -> tuple[np.ndarray, tuple]:
    """A head-like blob: ellipsoid + nose, brows, eye sockets, ears, curly hair, carved letters."""
    nv, nu = 512, 1024
    th = -np.pi + 2 * np.pi * np.arange(nu) / nu
    ph = np.linspace(0, np.pi, nv)
    TH, PH = np.meshgrid(th, ph)
    d = np.stack([np.sin(PH) * np.cos(TH), np.sin(PH) * np.sin(TH), np.cos(PH)], -1)
    a = np.array([0.62, 0.55, 0.85])
    R = 1.0 / np.sqrt(((d / a) ** 2).sum(-1))
    env = np.sin(PH) ** 2                                       # relief fades at the poles
    front = np.array([1.0, 0.0, 0.0])

    def blob(direction, width):
        c = np.asarray(direction, float); c /= np.linalg.norm(c)
        return np.exp(-(1 - d @ c) / (width ** 2 / 2))
    R += 0.12 * blob([1, 0, -0.05], 0.10)                       # nose
    R += 0.035 * blob([1, 0, -0.45], 0.12)                      # chin/lips
    for s in (-1, 1):
        R -= 0.05 * blob([1, 0.38 * s, 0.18], 0.10)             # eye sockets
        R += 0.03 * blob([1, 0.36 * s, 0.33], 0.09)             # brows
        R += 0.07 * blob([0, s, 0.05], 0.11)                    # ears
    hair = np.clip(-(d @ front) + 0.35, 0, None) * (d[..., 2] > -0.2)
    R += env * gaussian_filter(hair, 6, mode=("nearest", "wrap")) * (
        0.02 * _noise(rng, (nv, nu), 10) + 0.008 * _noise(rng, (nv, nu), 3.5) + 0.003 * _noise(rng, (nv, nu), 1.5))
    text = carve_text((nv, nu), "BUST  OF  A  SYNTHETIC  MIND", nv / 2 + 20, 28, 4, 1.0, flip=False)
    R -= env * 0.015 * np.roll(text, nu // 2, axis=1)           # on the back of the head
    R += env * 0.0015 * _noise(rng, (nv, nu), 2)
    return R, (0.0, np.pi)


_BUILDERS = {"vase": _vase, "column": _column, "bust": _bust, "totem": _totem, "urn": _urn}


def _lipschitz(R: np.ndarray, family: str, v_range: tuple) -> float:
    """Upper bound of |grad f| for f = rho - R (cyl) or |x| - R (sph), from map slopes."""
    nv, nu = R.shape
    du = 2 * np.pi / nu
    dv = (v_range[1] - v_range[0]) / (nv - 1)
    gu = np.abs(np.roll(R, -1, 1) - R) / du           # dR/dtheta
    gv = np.abs(np.diff(R, axis=0, append=R[-1:])) / dv
    if family == "cyl":
        g = np.sqrt(1 + (gu / R) ** 2 + gv ** 2)
    else:
        s = np.maximum(np.sin(np.linspace(*v_range, nv)), 1e-3)[:, None]
        g = np.sqrt(1 + (gv / R) ** 2 + (gu / (R * s)) ** 2)
    return float(g.max() * 1.15)


def build_object(name: str, seed: int = 0) -> ObjectMaps:
    """The radius map of object ``name`` (see OBJECTS); relief noise drawn from ``seed``."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown synthetic object {name!r}; choose one of {', '.join(OBJECTS)}")
    rng = np.random.default_rng([seed, OBJECTS.index(name)])
    R, vr = _BUILDERS[name](rng)
    fam = "sph" if name == "bust" else "cyl"
    if fam == "sph":  # poles: one radius for the whole row so the surface closes
        R[0, :] = R[0].mean()
        R[-1, :] = R[-1].mean()
    R = R.astype(np.float32)
    return ObjectMaps(name, fam, R, vr, _lipschitz(R.astype(np.float64), fam, vr))
