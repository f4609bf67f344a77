"""The implicit surface of an object's radius map, its ray tracer and its GT mesh.

f(x) = rho - R(theta, z) capped by z0 <= z <= z1 (cyl) or |x| - R(theta, phi) (sph), where R is the
piecewise-linear interpolation of the map on the mesh's own triangulation: per cell, triangles
(00, 10, 01) and (11, 01, 10). The mesh's vertices are the map samples, so mesh and rendered
surface differ only by the flat-vs-curved patch error (~R * cell_angle^2 / 8 ~ 1e-5).
"""
from __future__ import annotations

import numpy as np
import torch

from .objects import ObjectMaps
from .surface import central_gradient, sphere_sections, sphere_trace
from .texture import albedo_map, bilinear

MIN_STEP = 0.003       # world units; smaller than any relief feature
BISECT = 5
SECANT = 3
MAX_ITERS = 400


class Field:
    def __init__(self, maps: ObjectMaps):
        self.maps = maps
        self.R = torch.from_numpy(maps.R)
        R = maps.R
        R1 = np.roll(R, -1, axis=1)                      # column i+1 (periodic)
        self.C4 = torch.from_numpy(np.stack([R[:-1], R1[:-1], R[1:], R1[1:]], -1).reshape(-1, 4).copy())
        self.nv, self.nu = maps.R.shape
        self.v0, self.v1 = maps.v_range
        self.L = maps.lipschitz
        self._row_bounds()
        self.bound = float(np.sqrt(maps.R.max() ** 2 + (max(abs(self.v0), abs(self.v1)) if maps.family == "cyl"
                                                        else 0.0) ** 2)) * 1.02 + 0.01

    # -- evaluation --------------------------------------------------------------------------
    def _param(self, P: torch.Tensor):
        """(u in [0, nu), v in [0, nv-1], rho_or_r, cap) for points [M, 3]."""
        x, y, z = P[:, 0], P[:, 1], P[:, 2]
        th = torch.atan2(y, x)
        u = torch.remainder((th + np.pi) / (2 * np.pi) * self.nu, float(self.nu))
        if self.maps.family == "cyl":
            rho = torch.sqrt(x * x + y * y)
            v = (z - self.v0) / (self.v1 - self.v0) * (self.nv - 1)
            cap = torch.maximum(self.v0 - z, z - self.v1)
        else:
            rho = torch.sqrt(x * x + y * y + z * z)
            v = torch.acos(torch.clamp(z / torch.clamp(rho, min=1e-12), -1, 1)) / np.pi * (self.nv - 1)
            cap = None
        return u, torch.clamp(v, 0, self.nv - 1), rho, cap

    def _radius(self, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Piecewise-linear R at map coordinates (u periodic, v clamped), on the mesh's triangles."""
        i0f = torch.floor(u)
        j0f = torch.clamp(torch.floor(v), 0, self.nv - 2)
        a, b = u - i0f, v - j0f
        cell = (j0f * self.nu + i0f).long() % (self.nu * (self.nv - 1))
        c = self.C4.index_select(0, cell)                # [M, 4]: r00, r10, r01, r11
        r00, r10, r01, r11 = c.unbind(1)
        lower = a + b <= 1
        return torch.where(lower, r00 + a * (r10 - r00) + b * (r01 - r00),
                           r11 + (1 - a) * (r01 - r11) + (1 - b) * (r10 - r11))

    def _eval(self, P: torch.Tensor):
        u, v, rho, cap = self._param(P)
        val = rho - self._radius(u, v)
        return (val if cap is None else torch.maximum(val, cap)), v, rho

    def f(self, P: torch.Tensor) -> torch.Tensor:
        return self._eval(P)[0]

    def _row_bounds(self, W: int = 16):
        """Per map row, slopes dilated over +-W rows, so a ball of radius <= ``self.cap`` around a
        point of row j only meets cells whose slopes are bounded by row j's entry."""
        R = self.maps.R.astype(np.float64)
        nv, nu = R.shape
        du = 2 * np.pi / nu
        dv = (self.v1 - self.v0) / (nv - 1)
        gu = np.abs(np.roll(R, -1, 1) - R) / du               # |dR/dtheta| per cell edge, rows 0..nv-1
        gv = np.abs(np.diff(R, axis=0)) / dv                  # |dR/dv| per cell column, rows 0..nv-2
        cu = np.maximum(gu[:-1], gu[1:]).max(1)               # per cell row j (between rows j, j+1)
        cv = gv.max(1)
        if self.maps.family == "sph":
            ph = np.linspace(self.v0, self.v1, nv)
            smin = np.maximum(np.minimum(np.sin(ph[:-1]), np.sin(ph[1:])), 1e-6)
            cu = cu / smin                                    # R_theta / sin(phi) bound per cell row
        cu, cv = np.append(cu, cu[-1]), np.append(cv, cv[-1])
        pad = lambda a: np.pad(a, W, mode="edge")             # noqa: E731
        dil = lambda a: np.lib.stride_tricks.sliding_window_view(pad(a), 2 * W + 1).max(1)  # noqa: E731
        self.Gu = torch.from_numpy(dil(cu).astype(np.float32))
        self.Gv = torch.from_numpy(dil(cv).astype(np.float32))
        self.cap_angle = (W - 1) * dv                         # cyl: world length; sph: polar angle

    def safe_step(self, fv: torch.Tensor, v: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        """A distance along which f cannot reach 0 (local Lipschitz bound of the dilated rows)."""
        j = torch.clamp(v.long(), 0, self.nv - 1)
        gu, gv = self.Gu[j], self.Gv[j]
        if self.maps.family == "cyl":
            cap = torch.full_like(fv, self.cap_angle)
        else:
            cap = rho * float(np.sin(min(self.cap_angle, np.pi / 2)))
        r = torch.minimum(cap, fv)                            # the step is at most f (|grad f| >= 1)
        lo = torch.clamp(rho - r, min=1e-3)
        L = torch.sqrt(1 + (gu / lo) ** 2 + (gv if self.maps.family == "cyl" else gv / lo) ** 2) * 1.1
        return torch.minimum(torch.minimum(fv / L, cap), fv / 1.0)

    def f_np(self, pts: np.ndarray) -> np.ndarray:
        return self.f(torch.as_tensor(np.asarray(pts, np.float64)).double()).numpy()

    def normal(self, P: torch.Tensor, h: float = 2e-4) -> torch.Tensor:
        """World unit normals [M, 3] by central differences (float64 for accuracy)."""
        g = central_gradient(self.f, P.double(), h)
        return (g / torch.clamp(g.norm(dim=1, keepdim=True), min=1e-12)).to(torch.float32)

    def sdf_np(self, pts: np.ndarray, h: float = 2e-4) -> np.ndarray:
        P = torch.as_tensor(np.asarray(pts, np.float64)).double()
        return (self.f(P) / torch.clamp(central_gradient(self.f, P, h).norm(dim=1), min=1e-6)).numpy()

    def texture(self, resolution: int) -> torch.Tensor:
        """The object's photo albedo over its (theta, v) map, ~2.5 texels per pixel of the render."""
        return torch.from_numpy(albedo_map(self.maps.name, int(np.clip(2.5 * resolution, 256, 2048)) // 2 * 2))

    def albedo(self, tex: torch.Tensor, uv: torch.Tensor, P: torch.Tensor | None = None,
               n: torch.Tensor | None = None) -> torch.Tensor:
        """Bilinear albedo [M, 3] from texture [Tv, Tu, 3] at map coordinates uv [M, 2] (the map's own
        (theta, v) parameters, so the points P and normals n are not needed)."""
        tv, tu = tex.shape[:2]
        return bilinear(tex, uv[:, 0] / self.nu * tu - 0.5, uv[:, 1] / (self.nv - 1) * (tv - 1), wrap_x=True)

    # -- tracing ---------------------------------------------------------------------------
    def _entry_exit(self, O: torch.Tensor, D: torch.Tensor):
        """Entry/exit t [M] of each ray with the bounding volume (cylinder + slab, or sphere)."""
        if self.maps.family == "cyl":
            rb = float(self.maps.R.max()) * 1.01 + 1e-3
            a = D[:, 0] ** 2 + D[:, 1] ** 2
            b = O[:, 0] * D[:, 0] + O[:, 1] * D[:, 1]
            c = O[:, 0] ** 2 + O[:, 1] ** 2 - rb * rb
            a = torch.clamp(a, min=1e-12)
            disc = torch.clamp(b * b - a * c, min=0)
            sq = torch.sqrt(disc)
            t0, t1 = (-b - sq) / a, (-b + sq) / a
            t1 = torch.where(b * b - a * c > 0, t1, torch.full_like(t1, -1.0))
            dz = torch.where(D[:, 2].abs() < 1e-12, torch.full_like(D[:, 2], 1e-12), D[:, 2])
            za, zb = (self.v0 - 1e-3 - O[:, 2]) / dz, (self.v1 + 1e-3 - O[:, 2]) / dz
            t0 = torch.maximum(t0, torch.minimum(za, zb))
            t1 = torch.minimum(t1, torch.maximum(za, zb))
            return torch.clamp(t0, min=0), t1
        return sphere_sections(O, D, float(self.maps.R.max()) * 1.01 + 1e-3)

    def _march(self, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fv, vv, rr = self._eval(P)
        return fv, torch.clamp(self.safe_step(fv, vv, rr), min=MIN_STEP)

    def trace(self, O: torch.Tensor, D: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """First hit of rays O + t D (D unit) [M, 3]: (t [M] (0 on miss), hit [M] bool, uv [M, 2])."""
        tn, tf = self._entry_exit(O, D)
        t, hit = sphere_trace(O, D, tn, tf, self._march, self.f, MAX_ITERS, BISECT, SECANT)
        uv = torch.zeros(len(O), 2, dtype=O.dtype)
        if bool(hit.any()):
            uv[hit] = self.texcoords(O[hit] + t[hit, None] * D[hit])
        return t, hit, uv

    def texcoords(self, P: torch.Tensor) -> torch.Tensor:
        """Texture coordinates [M, 2] in map units (u in [0, nu), v in [0, nv-1]) of surface points:
        the (theta, v) parameters on the side; for cyl caps a planar (x, y) map at the side's texel
        density (so caps are textured too, not smeared radially)."""
        u, v, rho, cap = self._param(P)
        if cap is None:
            return torch.stack([u, v], 1)
        side = rho - self._radius(u, v)
        on_cap = cap > side
        su = self.nu / (2 * np.pi * 0.5)                   # texels per world unit along u (radius 0.5)
        sv = (self.nv - 1) / (self.v1 - self.v0)
        top = P[:, 2] > 0.5 * (self.v0 + self.v1)
        cu = torch.remainder(P[:, 0] * su + torch.where(top, 0.25, 0.75) * self.nu, float(self.nu))
        cv = torch.clamp(P[:, 1] * sv + 0.5 * (self.nv - 1), 0, self.nv - 1)
        return torch.stack([torch.where(on_cap, cu, u), torch.where(on_cap, cv, v)], 1)

    # -- mesh ----------------------------------------------------------------------------------
    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Watertight GT mesh on the map grid: vertices [V, 3] float64, faces [F, 3] int64 (outward)."""
        nv, nu = self.nv, self.nu
        R = self.maps.R.astype(np.float64)
        th = -np.pi + 2 * np.pi * np.arange(nu) / nu
        vv = np.linspace(self.v0, self.v1, nv)
        TH, VV = np.meshgrid(th, vv)
        ii, jj = np.meshgrid(np.arange(nu), np.arange(nv - 1))
        i1 = (ii + 1) % nu
        g = lambda j, i: j * nu + i  # noqa: E731
        quads = [np.stack([g(jj, ii), g(jj, i1), g(jj + 1, ii)], -1),
                 np.stack([g(jj + 1, i1), g(jj + 1, ii), g(jj, i1)], -1)]
        F = np.concatenate([q.reshape(-1, 3) for q in quads])
        if self.maps.family == "cyl":
            V = np.stack([R * np.cos(TH), R * np.sin(TH), VV], -1).reshape(-1, 3)
            nvert = len(V)
            V = np.concatenate([V, [[0, 0, self.v0], [0, 0, self.v1]]])
            ring = np.arange(nu)
            bot = np.stack([np.full(nu, nvert), (ring + 1) % nu, ring], 1)
            top = np.stack([np.full(nu, nvert + 1), g(nv - 1, ring), g(nv - 1, (ring + 1) % nu)], 1)
            F = np.concatenate([F, bot, top])
        else:
            V = (R[..., None] * np.stack([np.sin(VV) * np.cos(TH), np.sin(VV) * np.sin(TH), np.cos(VV)], -1)).reshape(-1, 3)
            remap = np.arange(len(V))
            remap[:nu] = 0                              # north pole row -> one vertex
            remap[(nv - 1) * nu:] = (nv - 1) * nu       # south pole row -> one vertex
            F = remap[F]
            F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
            used = np.unique(F)
            new = np.full(len(V), -1)
            new[used] = np.arange(len(used))
            V, F = V[used], new[F]
            F = F[:, ::-1].copy()                       # azimuth x polar points inwards: flip
        return V, F.astype(np.int64)
