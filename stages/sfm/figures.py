"""Figures for the report: camera frustums with the sparse points, the bounding sphere drawn over a few
photos, and the registered/failed list."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from stages.common.cameras import Camera
from stages.common.io import write_json


def frustum_figure(path: Path, cams: Sequence[Camera], points: np.ndarray, colors: np.ndarray | None,
                   center: np.ndarray, radius: float, max_points: int = 20000) -> None:
    """Matplotlib 3D view: sparse points (subsampled), each camera as a frustum, the unit sphere."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection
    fig = plt.figure(figsize=(7, 6), dpi=110)
    ax = fig.add_subplot(111, projection="3d")
    pts = np.asarray(points).reshape(-1, 3)
    if len(pts):
        sel = np.random.default_rng(0).permutation(len(pts))[:max_points]
        col = None if colors is None else np.asarray(colors)[sel] / 255.0
        ax.scatter(*pts[sel].T, s=0.5, c=col if col is not None else "0.4", depthshade=False)
    cs = np.array([c.center for c in cams])
    size = 0.07 * (np.ptp(cs, 0).max() if len(cs) > 1 else radius)
    segs = []  # one line collection for every frustum (single ax.plot calls are slow in 3D)
    for c in cams:
        R, C = c.cam_from_world[:3, :3], c.center
        w, h, f = c.width, c.height, c.K[0, 0]
        corners = [np.array([u - c.K[0, 2], v - c.K[1, 2], f]) for u, v in ((0, 0), (w, 0), (w, h), (0, h))]
        world = [C + R.T @ (q / np.linalg.norm(q)) * size for q in corners]
        segs += [(C, q) for q in world] + [(world[k], world[(k + 1) % 4]) for k in range(4)]
    ax.add_collection3d(Line3DCollection(segs, colors="tab:red", linewidths=0.6))
    u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
    sph = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], -1) * radius + center
    ax.plot_wireframe(sph[..., 0], sph[..., 1], sph[..., 2], color="tab:blue", lw=0.3, alpha=0.5)
    allp = np.concatenate([cs, sph.reshape(-1, 3)])
    mid, half = allp.mean(0), np.ptp(allp, 0).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_title(f"{len(cams)} cameras, {len(pts)} points, bounding sphere r={radius:.3g}")
    fig.savefig(path)
    plt.close(fig)


def sphere_outline(cam: Camera, center: np.ndarray, radius: float, n: int = 180) -> np.ndarray | None:
    """Pixels [n, 2] of the sphere's outline in ``cam`` (its tangent circle seen from the camera), or None
    when the camera is inside the sphere or the outline is not all in front of it."""
    C = cam.center
    axis = np.asarray(center, np.float64) - C
    d = float(np.linalg.norm(axis))
    if d <= radius:
        return None
    axis /= d
    q = 1.0 - (radius / d) ** 2
    mid, rho = C + axis * d * q, radius * np.sqrt(q)         # the circle of tangent points
    a = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    X = mid + rho * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)
    x = X @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
    if np.any(x[:, 2] <= 1e-9):
        return None
    uv = x @ cam.K.T
    return uv[:, :2] / uv[:, 2:]


def bounds_figure(path: Path, rgbs: Sequence[np.ndarray], cams: Sequence[Camera], center: np.ndarray,
                  radius: float, views: int = 4, tile: int = 320) -> int:
    """The bounding sphere's outline (blue) over ``views`` photos spread over the capture, side by side;
    returns the number of views drawn."""
    import cv2
    pick = sorted(set(np.linspace(0, len(cams) - 1, min(views, len(cams))).round().astype(int).tolist()))
    tiles = []
    for i in pick:
        im = np.ascontiguousarray(rgbs[i][..., :3]).copy()
        s = tile / max(im.shape[:2])
        im = cv2.resize(im, (max(1, round(im.shape[1] * s)), max(1, round(im.shape[0] * s))), interpolation=cv2.INTER_AREA)
        uv = sphere_outline(cams[i], center, radius)
        if uv is not None:
            cv2.polylines(im, [np.round(uv * s * 4).astype(np.int32)], True, (40, 110, 255), 2, cv2.LINE_AA, shift=2)
        cv2.putText(im, cams[i].id, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(np.pad(im, ((0, tile - im.shape[0]), (0, tile - im.shape[1] + 4), (0, 0))))
    if tiles:
        cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR))
    return len(tiles)


def registration_figure(path: Path, registered: Sequence[str], unregistered: Sequence[str]) -> None:
    """A table-like image: registered ids in green, failed ones in red."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    items = [(i, True) for i in registered] + [(i, False) for i in unregistered]
    cols = 6
    rows = max(1, int(np.ceil(len(items) / cols)))
    fig, ax = plt.subplots(figsize=(8, 0.6 + 0.22 * rows), dpi=110)
    ax.axis("off")
    for k, (name, ok) in enumerate(items):
        ax.text((k % cols) / cols, 1 - (k // cols + 1) / (rows + 1), name, fontsize=7,
                color="tab:green" if ok else "tab:red", transform=ax.transAxes)
    ax.set_title(f"registered {len(registered)} / {len(items)} (failed in red)", fontsize=9)
    fig.savefig(path)
    plt.close(fig)


def write_figures(folder: Path, cams: Sequence[Camera], points: np.ndarray, colors: np.ndarray | None,
                  center: np.ndarray, radius: float, registered: Sequence[str], unregistered: Sequence[str],
                  source: str, rgbs: Sequence[np.ndarray] = (), bounds_method: str = "") -> dict:
    """The figures plus the figures index; returns the index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frustum_figure(folder / "cameras.png", cams, points, colors, center, radius)
    registration_figure(folder / "registration.png", registered, unregistered)
    drawn = bounds_figure(folder / "bounds.png", rgbs, cams, center, radius) if len(rgbs) else 0
    sphere = [{"file": "bounds.png", "title": "Bounding sphere over the photos",
               "caption": f"The sphere the SDF and the mesh live in (r={radius:.3g}, {bounds_method or 'bounds'}), its "
                          f"outline in blue over {drawn} photos: the object should sit inside every circle; if not, "
                          "set bounds: {center: [x, y, z], radius: r} in scene.yaml."}] if drawn else []
    idx = {"schema": "figures", "figures": sphere + [
        {"file": "cameras.png", "title": "Cameras and sparse points",
         "caption": f"{len(cams)} cameras ({source}), {len(points)} points; blue: the bounding sphere (unit sphere)."},
        {"file": "registration.png", "title": "Registered images",
         "caption": f"{len(registered)} registered, {len(unregistered)} failed"
                    + (": " + ", ".join(unregistered[:20]) if unregistered else ".")}]}
    write_json(folder / "index.json", idx)
    return idx
