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
``auto``: the ``points`` sphere when it bounds an object the photos frame; when it holds the
surroundings instead (a camera inside it, or a radius over ``HOLDS_ROOM`` x the framed radius: photos
of a statue in a room, a fox on a shelf), the sphere of the object of interest: centred where the
view axes converge (``look_at_point``), with the radius that the photos frame there (the median over
views of the sphere about the centre reaching the image's long-side margin, ``frame: long``; or the mean
of the horizontal and vertical margins, ``frame: mean``, which cut the fox's ears and snout in its portrait
photos), shrunk to ``margin`` x the 95th-percentile distance of the sparse points within it where they
lie closer. Whether the points' sphere holds the room is judged with the mean margins either way.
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
    method: str                # points | object | cameras | user | file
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


HOLDS_ROOM = 1.5   # a points sphere this many times the framed radius holds the surroundings


def framed_radius(cams: Sequence[Camera], center: np.ndarray, side: str = "mean") -> float:
    """Median over views of the sphere about ``center`` [3] that the photo frames: distance x sin(angle from
    the centre's ray to the image border); 0 where it is behind or outside. ``side``: which margin, the
    mean of the horizontal and the vertical one (``mean``) or the larger (``long``: the long side's for a
    centred object, the extent a photographer fills with a tall statue in a portrait photo)."""
    out = []
    for c in cams:
        x = c.cam_from_world[:3, :3] @ center + c.cam_from_world[:3, 3]
        if x[2] <= 0:
            out.append(0.0)
            continue
        u, v = (c.K @ (x / x[2]))[:2]
        mx, my = min(u, c.width - u), min(v, c.height - v)
        margin_px = (max(mx, my) if side == "long" else 0.5 * (mx + my)) if min(mx, my) > 0 else 0.0
        if margin_px <= 0:
            out.append(0.0)
            continue
        f = 0.5 * (c.K[0, 0] + c.K[1, 1])
        ang = np.arctan2(margin_px, f)   # small-angle-exact for a centred point, close elsewhere
        out.append(float(np.linalg.norm(x)) * float(np.sin(ang)))
    return float(np.median(out)) if out else 0.0


def _object_of_interest(cams: Sequence[Camera], pts: np.ndarray, margin: float,
                        frame: str = "long") -> tuple[np.ndarray, float]:
    """Centre where the view axes converge, radius framed by the photos there (``framed_radius`` with
    ``side=frame``; see the module docstring)."""
    c = look_at_point(cams)
    r = framed_radius(cams, c, frame)
    if r <= 0:
        r = 0.5 * float(np.median([np.linalg.norm(cam.center - c) for cam in cams]))
    near = pts[np.linalg.norm(pts - c, axis=1) < r] if len(pts) else pts
    if len(near) >= 20:
        r = min(r, margin * float(np.percentile(np.linalg.norm(near - c, axis=1), 95)))
    return c, r


def compute_bounds(cams: Sequence[Camera], points: np.ndarray | None, track: np.ndarray | None, *,
                   method: str = "auto", margin: float = 1.25, percentile: float = 2.0, min_track: int = 3,
                   user: dict | None = None, fixed: np.ndarray | None = None, frame: str = "long") -> Bounds:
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
    if method in ("points", "auto") and len(good) >= 20:
        kept = _trimmed(good, percentile)
        c = np.median(kept, 0)
        r = float(np.linalg.norm(kept - c, axis=1).max()) * margin
        centres = np.array([cam.center for cam in cams])
        framed = framed_radius(cams, c)   # 0: the centre is not inside the photos (no evidence either way)
        holds = bool((np.linalg.norm(centres - c, axis=1) < r).any()) or (framed > 0 and r > HOLDS_ROOM * framed)
        if method == "points" or not holds:
            return Bounds(c, r, "points", _share_inside(pts, c, r))
    if method == "auto" and len(cams) >= 2:
        c, r = _object_of_interest(cams, good, margin, frame)
        return Bounds(c, r, "object", _share_inside(pts, c, r))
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
