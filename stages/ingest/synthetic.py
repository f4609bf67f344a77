"""Built-in synthetic scenes: procedural objects with fine relief, rendered with exact GT.

Usage (other stages' tests may import this; it needs only numpy/torch/cv2/scipy/skimage, and
Open3D for ``mesh`` scenes)::

    from stages.ingest.synthetic import render_synthetic, OBJECTS
    sc = render_synthetic("vase", views=8, resolution=96, seed=0)      # ~1-2 s on 2 cores
    sc.images            # [N, H, W, 3] uint8 sRGB RGB          sc.ids: ["view_000", ...]
    sc.K                 # [3, 3] pixels, pixel centres at +0.5 (shared by all views)
    sc.cam_from_world    # [N, 4, 4] rigid, OpenCV axes (x right, y down, z forward)
    sc.depth             # [N, H, W] float32 z-depth along the camera axis at pixel centres, 0 = background
    sc.masks             # [N, H, W] bool object at the pixel centre (== depth > 0; ignores distractors)
    sc.normals           # [N, H, W, 3] float32 world unit normals (0 on background)
    sc.coverage          # [N, H, W] float32 share of the 2x2 colour sub-samples that hit the object
    sc.distractor_masks  # [N, H, W] bool distractor alpha >= 0.5 (all False without distractors)
    sc.vertices, sc.faces  # GT mesh (world), watertight (a mesh scene: the mesh as given); sc.center, sc.radius
    sc.implicit(pts)     # [M] f(x): 0 on the surface, > 0 outside, |f| <= lipschitz * distance
    sc.sdf(pts)          # [M] first-order signed distance f / |grad f| (exact to ~1e-4 near the surface)
    render_synthetic(obj, views, resolution, seed, distractors=False, background="black",
                     mesh=None, up="y", elevation=(-5, 55), gt_resolution=None, sphere=False)
    background: "black" (DTU-like) | "white" | "sky" (a sky/ground backdrop at infinity) | "room" (the
    object standing on a wooden table inside a textured room: room.py; cameras must be above the table).
    sc.table_z           # room: world z of the table top (the object's lowest point); else None
    sc.gt_mesh()         # the evaluation GT mesh: the object's, or (room) the object plus the table top
                         # around it inside sc.eval_sphere (room.table_gt_mesh)
    sc.eval_sphere       # room: (center, radius) the evaluator crops to (the object's sphere); else None
    mesh: a MeshFile (meshfile.py) to render instead of a built-in object (``obj`` then only names
    it and picks its photo tiles); up: its up axis; elevation: the camera orbit's range, degrees.
    sphere: views spread evenly by area over the whole sphere (a Fibonacci spiral; ``elevation`` is
    then ignored) instead of evenly in elevation.

Three kinds of surface (surface.py): the radius-map objects (objects.py, field.py: solids of
revolution and a head, with carved relief), the thin-part objects (csg_objects.py, csg.py: CSG of
exact SDF primitives) and any triangle mesh (mesh_field.py, ray-cast with Open3D). All are
sphere-traced or ray-cast to float32 precision, so depth is exact. Colour: albedo (photo textures,
texture.py) x (ambient + Lambert with a fixed world light) in linear light, 2x2 supersampled;
depth/mask/normals come from an extra ray through each pixel centre. World: z up, object within a
sphere of radius ~1 about the origin, cameras at 2.6-3.0 on a golden-angle orbit with elevations
rising through ``elevation`` (default -5..55 degrees). Everything is deterministic given (object,
views, resolution, seed, elevation).
"""
from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from stages.common.cameras import look_at, pixel_rays

from .csg import GT_RESOLUTION, CSGField
from .csg_objects import build_csg_object
from .field import Field
from .meshfile import MeshFile
from .objects import BUILTIN_OBJECTS, THIN_OBJECTS, build_object
from .room import Room
from .surface import SurfaceField
from .texture import add_distractors, linear_to_srgb, sky_colour

__all__ = ["BACKGROUNDS", "OBJECTS", "SyntheticScene", "render_synthetic", "orbit_cameras", "object_mesh", "scene_cameras",
           "make_field", "view_ids"]
OBJECTS = BUILTIN_OBJECTS
DEFAULT_ELEVATION = (-5.0, 55.0)
BACKGROUNDS = ("black", "white", "sky", "room")
LIGHT = np.array([0.55, -0.35, 0.76]) / np.linalg.norm([0.55, -0.35, 0.76])  # world, towards the light
AMBIENT = 0.3


@dataclass
class SyntheticScene:
    object: str
    ids: list[str]
    images: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    depth: np.ndarray
    masks: np.ndarray
    normals: np.ndarray
    coverage: np.ndarray
    distractor_masks: np.ndarray
    distractor_alpha: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    center: np.ndarray
    radius: float
    background: str = "black"
    field: SurfaceField | None = field(default=None, repr=False)
    table_z: float | None = None
    _gt_mesh: tuple | None = dataclasses.field(default=None, repr=False)

    @property
    def eval_sphere(self) -> tuple[np.ndarray, float] | None:
        """(center, radius) the evaluator crops to: the object's sphere when the GT surface holds more
        than the object (the room's table top), else None."""
        return (np.asarray(self.center, float), float(self.radius)) if self.background == "room" else None

    def gt_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The evaluation GT mesh (vertices, faces): the object mesh, or with the room background the
        object without its bottom faces plus the table-top disc inside ``eval_sphere`` (room.py)."""
        if self.background != "room":
            return self.vertices, self.faces
        if self._gt_mesh is None:
            from .room import table_gt_mesh
            self._gt_mesh = table_gt_mesh(self.vertices, self.faces, self.implicit, self.center, self.radius,
                                          self.table_z)
        return self._gt_mesh

    def implicit(self, pts: np.ndarray) -> np.ndarray:
        return self.field.f_np(pts)

    def sdf(self, pts: np.ndarray) -> np.ndarray:
        return self.field.sdf_np(pts)


def orbit_cameras(n: int, seed: int, dist: float = 2.8, elev_deg: tuple = DEFAULT_ELEVATION,
                  even_area: bool = False) -> np.ndarray:
    """[n, 4, 4] cam_from_world on a golden-angle orbit with rising elevation, looking at ~origin;
    ``even_area``: elevations evenly spaced in sin(elevation), i.e. by area (a Fibonacci spiral)."""
    rng = np.random.default_rng([seed, 1])
    golden = np.pi * (3 - np.sqrt(5))
    az0 = rng.uniform(0, 2 * np.pi)
    out = np.zeros((n, 4, 4))
    for i in range(n):
        step = i + 0.5 + rng.uniform(-0.3, 0.3)
        if even_area:
            lo, hi = np.sin(np.deg2rad(elev_deg))
            el = np.arcsin(lo + (hi - lo) * step / n)
        else:
            el = np.deg2rad(elev_deg[0] + (elev_deg[1] - elev_deg[0]) * step / n)
        az = az0 + i * golden
        d = dist * (1 + rng.uniform(-0.07, 0.07))
        c = d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        out[i] = look_at(c, rng.normal(0, 0.02, 3))
    return out


def _intrinsics(res: int) -> np.ndarray:
    f = 1.15 * res
    return np.array([[f, 0, res / 2], [0, f, res / 2], [0, 0, 1.0]])


def view_ids(views: int) -> list[str]:
    """Image ids of a rendered scene: view_000, view_001, ..."""
    return [f"view_{i:03d}" for i in range(views)]


def scene_cameras(views: int, resolution: int, seed: int, elevation: tuple = DEFAULT_ELEVATION,
                  sphere: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The renderer's cameras: K [3, 3] (pixels, shared by all views) and cam_from_world [views, 4, 4];
    ``sphere``: spread evenly by area over the whole sphere (``elevation`` ignored)."""
    if sphere:
        return _intrinsics(resolution), orbit_cameras(views, seed, elev_deg=(-90.0, 90.0), even_area=True)
    return _intrinsics(resolution), orbit_cameras(views, seed, elev_deg=tuple(elevation))


def make_field(object: str, seed: int = 0, mesh: MeshFile | None = None, up: str = "y",
               gt_resolution: int | None = None) -> SurfaceField:
    """The surface of a built-in ``object`` (one of OBJECTS), or of ``mesh`` (then named ``object``);
    ``gt_resolution``: marching-cubes cells per axis of a thin object's GT mesh (None: 768)."""
    if mesh is not None:
        from .mesh_field import MeshField
        return MeshField(mesh, up, name=object)
    if object in THIN_OBJECTS:
        return CSGField(build_csg_object(object, seed), gt_resolution or GT_RESOLUTION)
    return Field(build_object(object, seed))


def _render_views(fld: SurfaceField, tex: torch.Tensor, K: np.ndarray, Ms: np.ndarray, res: int,
                  background: str, seed: int, room: Room | None = None):
    """A batch of views (one trace call, so per-op overhead is shared): lists of rgb linear
    [H,W,3], depth [H,W], normal [H,W,3], coverage [H,W]."""
    K2 = K.copy()
    K2[:2] *= 2                                                   # 2x2 sub-samples at +0.25/+0.75
    npx = res * res
    per = 5 * npx                                                 # centre ray + 4 sub-samples per pixel
    Os, Ds = [], []
    for M in Ms:
        o, d = pixel_rays(K, M, res, res)
        o2, d2 = pixel_rays(K2, M, 2 * res, 2 * res)
        Os += [o, o2]
        Ds += [d, d2]
    O = torch.from_numpy(np.concatenate(Os)).float()
    D = torch.from_numpy(np.concatenate(Ds)).float()
    t, hit, uv = fld.trace(O, D)
    P = O + t[:, None] * D
    n = torch.zeros_like(P)
    n[hit] = fld.normal(P[hit])
    col = torch.zeros_like(P)
    shade = AMBIENT + (1 - AMBIENT) * torch.clamp(n[hit] @ torch.from_numpy(LIGHT).float(), min=0)
    col[hit] = fld.albedo(tex, uv[hit], P[hit], n[hit]) * shade[:, None]
    miss = ~hit
    if background == "sky":
        col[miss] = torch.from_numpy(sky_colour(D[miss].numpy(), seed))
    elif background == "white":
        col[miss] = 1.0
    elif background == "room":
        col[miss] = room.colour(O[miss], D[miss], LIGHT, AMBIENT)
    out = []
    for k, M in enumerate(Ms):
        s0 = k * per
        R = torch.from_numpy(M[:3, :3]).float()
        zc = (D[s0:s0 + npx] @ R[2]) * t[s0:s0 + npx]             # z-depth = t * (d . z_cam)
        depth = torch.where(hit[s0:s0 + npx], zc, torch.zeros_like(zc)).reshape(res, res)
        sub = col[s0 + npx:s0 + per].reshape(res, 2, res, 2, 3).mean((1, 3))
        cov = hit[s0 + npx:s0 + per].float().reshape(res, 2, res, 2).mean((1, 3))
        out.append((sub.numpy(), depth.numpy(), n[s0:s0 + npx].reshape(res, res, 3).numpy(), cov.numpy()))
    return out


def object_mesh(obj: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """GT mesh (vertices [V, 3] float64 world, faces [F, 3] int64) of a built-in object."""
    return make_field(obj, seed).mesh()


def render_synthetic(object: str, views: int, resolution: int, seed: int = 0, distractors: bool = False,
                     background: str = "black", threads: int | None = None, mesh: MeshFile | None = None,
                     up: str = "y", elevation: tuple = DEFAULT_ELEVATION, gt_resolution: int | None = None,
                     sphere: bool = False) -> SyntheticScene:
    """Render ``views`` images of ``object`` (one of OBJECTS, or the name of ``mesh``) at
    ``resolution`` px square, with GT (``gt_resolution``: see make_field; ``sphere``: see scene_cameras)."""
    if background not in BACKGROUNDS:
        raise ValueError(f"background {background!r}: choose {', '.join(BACKGROUNDS)}")
    if views < 1 or resolution < 8:
        raise ValueError("views must be >= 1 and resolution >= 8")
    workers = max(1, threads or min(2, os.cpu_count() or 1))
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # one intra-op thread per worker: OpenMP spinning on shared cores is ~15x slower
    try:
        fld = make_field(object, seed, mesh, up, gt_resolution)
        tex = fld.texture(resolution)
        K, Ms = scene_cameras(views, resolution, seed, elevation, sphere)
        V, F = fld.mesh()                          # a CSG solid's marching cubes: torch, one thread too
        room = None
        if background == "room":                   # the table top at the object's lowest point
            room = Room(float(V[:, 2].min()), seed)
            room.check_cameras(np.array([-M[:3, :3].T @ M[:3, 3] for M in Ms]))
            room.wood(), room.faces()              # build the (cached) textures once, before the workers
        batch = int(np.clip(1_200_000 // (5 * resolution * resolution), 1, max(1, -(-views // workers))))
        starts = list(range(0, views, batch))
        job = lambda b0: _render_views(fld, tex, K, Ms[b0:b0 + batch], resolution, background, seed, room)  # noqa: E731
        with ThreadPoolExecutor(workers) as ex:   # torch ops release the GIL
            results = [r for rs in ex.map(job, starts) for r in rs]
    finally:
        torch.set_num_threads(old)
    imgs, deps, nors, covs = (list(x) for x in zip(*results))
    lin = np.stack(imgs)
    dalpha = np.zeros(lin.shape[:3], np.float32)
    if distractors:
        lin, dalpha = add_distractors(lin, np.stack(covs), seed)
    images = np.round(linear_to_srgb(lin) * 255).astype(np.uint8)
    lo, hi = V.min(0), V.max(0)
    center = (lo + hi) / 2
    depth = np.stack(deps).astype(np.float32)
    return SyntheticScene(
        object=object, ids=view_ids(views), images=images, K=K, cam_from_world=Ms,
        depth=depth, masks=depth > 0, normals=np.stack(nors).astype(np.float32),
        coverage=np.stack(covs).astype(np.float32), distractor_masks=dalpha >= 0.5, distractor_alpha=dalpha,
        vertices=V, faces=F, center=center, radius=float(np.linalg.norm(V - center, axis=1).max()),
        background=background, field=fld, table_z=None if room is None else room.table_z)
