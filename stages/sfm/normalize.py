"""Normalisation into the unit sphere: world_from_unit from sparse points, the cameras' look-at, or the user.

``points``: keep points seen by >= ``min_track`` views, trim each axis to the [p, 100 - p] percentile
box (far outliers go), then take back every point inside the kept points' extent grown by ``GROW``
(25%) per side: sparse points sit on textured parts only, and a sparsely seen end of the object (the
vase's dark base: 1% of 920 points below z = -0.58 of [-0.9, 0.9]) would otherwise be trimmed away
and left outside the sphere (95.5% of the GT mesh inside in one SfM run of the demo; with the
take-back 100%). Centre = median of the kept points, radius = their largest distance to it, times
``margin`` (a 98th-percentile radius x 1.1 held only 79%).
``cameras``: the least-squares point closest to every optical axis, radius = ``margin`` x the largest
distance of the trimmed points from it (or half the median camera distance without points).
``world_from_unit`` maps x_unit -> centre + radius * x_unit (no rotation).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from stages.common.cameras import Camera


@dataclass(frozen=True)
class Bounds:
    center: np.ndarray         # [3] world
    radius: float              # world units
    method: str                # points | cameras | user | file
    inside_share: float        # share of sparse points (all tracks) inside the sphere; nan without points

    @property
    def world_from_unit(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] *= self.radius
        M[:3, 3] = self.center
        return M

    def report(self) -> dict:
        return {"center": [float(v) for v in self.center], "radius": float(self.radius), "method": self.method,
                "points_inside_share": None if np.isnan(self.inside_share) else float(self.inside_share)}


def look_at_point(cams: Sequence[Camera]) -> np.ndarray:
    """Point [3] minimising the squared distance to every camera's optical axis."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cams:
        d = c.cam_from_world[2, :3]  # optical axis in world = third row of R
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.center
    if np.linalg.cond(A) > 1e8:  # parallel axes (a forward-facing rig): fall back to the mean centre + 1 step
        return np.mean([c.center + c.cam_from_world[2, :3] for c in cams], 0)
    return np.linalg.solve(A, b)


GROW = 0.25   # share of the trimmed extent, per side, within which trimmed points are taken back


def _trimmed(points: np.ndarray, percentile: float) -> np.ndarray:
    """Points inside the per-axis percentile box, plus those near it (see the module docstring)."""
    lo, hi = np.percentile(points, [percentile, 100 - percentile], axis=0)
    core = points[np.all((points >= lo) & (points <= hi), axis=1)]
    if len(core) == 0:
        return points
    lo, hi = core.min(0), core.max(0)
    pad = GROW * (hi - lo)
    return points[np.all((points >= lo - pad) & (points <= hi + pad), axis=1)]


def _share_inside(points: np.ndarray, center: np.ndarray, radius: float) -> float:
    if len(points) == 0:
        return float("nan")
    return float(np.mean(np.linalg.norm(points - center, axis=1) <= radius))


def compute_bounds(cams: Sequence[Camera], points: np.ndarray | None, track: np.ndarray | None, *,
                   method: str = "points", margin: float = 1.25, percentile: float = 2.0, min_track: int = 3,
                   user: dict | None = None, fixed: np.ndarray | None = None) -> Bounds:
    """Bounds of the scene (see the module docstring). ``user``: scene.yaml ``bounds: {center, radius}``
    (wins); ``fixed``: a similarity from the camera file (cameras.npz scale_mat), used when no user bounds."""
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    trk = np.full(len(pts), min_track) if track is None else np.asarray(track).reshape(-1)
    if user is not None:
        c, r = np.asarray(user["center"], dtype=np.float64).reshape(3), float(user["radius"])
        return Bounds(c, r, "user", _share_inside(pts, c, r))
    if fixed is not None:
        s = float(np.cbrt(abs(np.linalg.det(fixed[:3, :3]))))
        c = np.asarray(fixed[:3, 3], dtype=np.float64)
        return Bounds(c, s, "file", _share_inside(pts, c, s))
    good = pts[trk >= min_track]
    if len(good) < 20:
        good = pts  # too few multi-view points: use all of them
    if method == "points" and len(good) >= 20:
        kept = _trimmed(good, percentile)
        c = np.median(kept, 0)
        r = float(np.linalg.norm(kept - c, axis=1).max()) * margin
        return Bounds(c, r, "points", _share_inside(pts, c, r))
    c = look_at_point(cams)
    if len(good) >= 20:
        r = float(np.linalg.norm(_trimmed(good, percentile) - c, axis=1).max()) * margin
    else:
        r = 0.5 * float(np.median([np.linalg.norm(cam.center - c) for cam in cams])) * margin
    return Bounds(c, r, "cameras", _share_inside(pts, c, r))


def check_user_bounds(b: object) -> dict:
    """Validate scene.yaml ``bounds:``; raises ValueError with the fix."""
    if not isinstance(b, dict) or "center" not in b or "radius" not in b:
        raise ValueError("bounds: expected {center: [x, y, z], radius: r}")
    c = np.asarray(b["center"], dtype=np.float64).reshape(-1)
    if c.size != 3 or not np.all(np.isfinite(c)):
        raise ValueError(f"bounds.center: expected three numbers, got {b['center']!r}")
    if not isinstance(b["radius"], (int, float)) or not b["radius"] > 0:
        raise ValueError(f"bounds.radius: expected a positive number, got {b['radius']!r}")
    return {"center": c.tolist(), "radius": float(b["radius"])}
