"""Marching cubes of the SDF (sparse, chunked), pymeshlab cleanup, back to the input's world frame.

The sdf stage exports a self-contained TorchScript SDF (``sdf_function`` in the sdf_model
index, fused planes baked in), so this stage never imports stages.sdf. Extraction runs in the unit
frame inside the bounding cube [-bound, bound]^3 with f limited to the bounding sphere
(max(f, |x| - bound)), and the faces of that clip's own spherical cap (where a table top or the
ground runs out of the sphere, the inside region under it is closed by the sphere) are dropped
again, so such a mesh ends open at the sphere as sdfstudio's or Neuralangelo's do; an object that
lies inside the sphere is unchanged (``open_at_bound``). Coarse pass + exact values only near the surface, chunk by chunk
(extract.py). For an object fit against its masks, what no camera observes at a usable angle and bulges
out of its rim's plane (the closure of a bottom no camera saw, which the fit draws down to the visual
hull's lowest point) is replaced by a flat closure over the rim (``fill_unobserved``; cavities stay). Cleanup (cleanup.py): remove small components by diameter or keep the largest,
optional hole closing, quadric decimation to a face budget and Taubin smoothing; culling of the
faces that the masks of several views see as background (on by default for an object fit against
its masks: webs across gaps and the fattened side of thin parts; with one view and a dilation it is
the DTU/IDR rule), and visibility culling of the faces no camera sees, on by default where the sdf stage modelled a background beyond the sphere (the scene
goes on: what lies behind its walls is no reconstruction). Vertices go to the world frame with
world_from_unit (orientation kept outward, flipped if the map reflects).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from runner.context import StageContext, StageInputError
from stages.common.cameras import cam_from_unit, read_camera_set
from stages.common.io import FileIndex, MaskSet, read_mask, write_json, write_ply

from .cleanup import (cleanup, cull_by_masks, cull_unseen, drop_bound_cap, fill_unobserved, mesh_stats,
                      normal_figures)
from .extract import bounded, sparse_marching_cubes

__all__ = ["Params", "run", "make_mesh", "load_sdf"]


@dataclass(frozen=True)
class Params:
    resolution: int = 512
    """Marching-cubes cells per axis over the bounding cube (the sdf stage's finest plane level; 1024 fits by chunking)."""
    coarse_resolution: int = 64
    """Cells per axis of the coarse pass that finds where the surface may be."""
    chunk: int = 16
    """Coarse cells per chunk edge (memory ~ (resolution/coarse*chunk+1)^3 floats)."""
    bound: float = 1.0
    """Half-size of the cube and radius of the bounding sphere, unit frame."""
    clip_sphere: bool = True
    """Limit f to the bounding sphere: max(f, |x| - bound)."""
    open_at_bound: bool = True
    """Drop the cap the sphere clip adds where the scene leaves the sphere (a table, the ground): faces with every vertex within a cell of |x| = bound. False keeps the mesh closed."""
    keep_largest: bool = False
    """Keep only the largest connected component."""
    min_component_diameter: float = 0.05
    """Remove components with a bbox diagonal below this share of the mesh's (0 = off)."""
    close_holes: int = 0
    """Close holes up to this many boundary edges (0 = off)."""
    target_faces: int = 0
    """Quadric decimation to this many faces (0 = off)."""
    taubin_steps: int = 0
    """Taubin smoothing iterations (0 = off)."""
    cull_masks: Literal["auto", "on", "off"] = "auto"
    """Drop faces that project outside the (dilated) masks of cull_share of the views; auto: on where the sdf stage fit the object alone against its masks, off where it modelled a background."""
    cull_share: float = 0.15
    """Share of the views with a mask (at least one) whose masks must see a vertex as background; 0 with a dilation is the DTU/IDR rule."""
    cull_dilate: int = 0
    """Mask dilation in pixels before culling (DTU/IDR use about 12 at 1600 px)."""
    cull_unseen: Literal["auto", "on", "off"] = "auto"
    """Drop faces no camera sees (rendered into every view); auto: on where the sdf stage modelled a background (photos without outlining masks), off for masked objects."""
    fill_unobserved: Literal["auto", "on", "off"] = "auto"
    """Replace the regions no camera observes (the closure of an unseen bottom, which the fit draws down to the visual hull's lowest point) by a flat closure over their rim (bulges only, not cavities); auto: on for an object fit against its masks, off without masks or where the sdf stage modelled a background."""
    observed_cos: float = 0.3
    """A vertex counts as observed when some camera sees it (z-buffer) at cos(normal, view direction) >= this (0.3: within 72.5 degrees)."""
    unobserved_min_share: float = 0.002
    """Smallest area share of the mesh a connected unobserved region needs to be replaced (smaller ones: crevices, left alone)."""
    batch: int = 262144
    """Points per SDF evaluation batch."""
    threads: int = 0
    """torch CPU threads (0 = torch's default)."""


def run(ctx: StageContext, params: Params) -> None:
    """Unpack the context and mesh."""
    make_mesh(ctx.input("model"), ctx.input("cameras"), ctx.optional_input("masks"),
              ctx.output("mesh"), ctx.output("figures"), params, device=ctx.device, log=ctx.log.info)


def load_sdf(model_dir: Path, device: str = "cpu", batch: int = 262144) -> Callable[[np.ndarray], np.ndarray]:
    """The exported SDF of an sdf_model artifact as numpy x [N, 3] (unit frame) -> f [N]."""
    import torch
    fn = FileIndex.read(model_dir, "sdf_model", "weights").fields.get("sdf_function")
    if not fn or not (Path(model_dir) / fn).exists():
        raise StageInputError(f"{model_dir}/index.json: no 'sdf_function' TorchScript file; rerun the sdf stage")
    mod = torch.jit.load(str(Path(model_dir) / fn), map_location=device).eval()

    def f(x: np.ndarray) -> np.ndarray:
        out = np.empty(len(x), np.float32)
        with torch.no_grad():
            for i in range(0, len(x), batch):
                t = torch.from_numpy(np.ascontiguousarray(x[i:i + batch], np.float32)).to(device)
                out[i:i + batch] = mod(t).float().cpu().numpy()
        return out
    return f


def silhouettes(masks: Path) -> dict[str, np.ndarray]:
    """{id: [H, W] uint8} the object's masks for the cull, with distractor pixels set to 255: a
    distractor hides what lies behind it, so it is no evidence of background."""
    mset = MaskSet.read(masks)
    mk = {i: read_mask(p) for i, p in mset.files().items()}
    for i, p in mset.files(distractors=True).items():
        if i in mk and (d := read_mask(p)).shape == mk[i].shape:
            mk[i] = np.maximum(mk[i], d)
    return mk


def mask_cull(v: np.ndarray, f: np.ndarray, cams: list, masks: Path, params: Params, keep: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The stage's mask vote on a unit-frame mesh: faces with a vertex outside the (``cull_dilate``)
    silhouettes of ``cull_share`` of the views with a mask go -> (v, f, faces dropped, votes needed).
    keep [F] bool: faces exempt from the vote. cams: [(id, K, cam_from_unit, W, H)]."""
    mk = silhouettes(masks)
    votes = max(1, int(round(params.cull_share * sum(c[0] in mk for c in cams))))
    return (*cull_by_masks(v, f, cams, mk, params.cull_dilate, votes, keep), votes)


def to_world(v: np.ndarray, f: np.ndarray, world_from_unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-frame mesh -> world frame (faces flipped if the similarity reflects)."""
    A = np.asarray(world_from_unit, np.float64)
    vw = v @ A[:3, :3].T + A[:3, 3]
    return vw, (f[:, [0, 2, 1]] if np.linalg.det(A[:3, :3]) < 0 else f)


def make_mesh(model: Path, cameras: Path, masks: Path | None, out_mesh: Path, out_figures: Path,
              params: Params, device: str = "cpu", log=print) -> dict:
    """Extract, clean, cull, transform and write the mesh artifact (+ figures). Returns the mesh index."""
    import torch
    if params.threads > 0:
        torch.set_num_threads(params.threads)
    t0 = time.perf_counter()
    cams, wfu_cams, _ = read_camera_set(cameras)
    fitted = FileIndex.read(model, "sdf_model", "weights").fields
    wfu = np.array(fitted.get("world_from_unit", wfu_cams), np.float64)
    background = ((fitted.get("config") or {}).get("params") or {}).get("background", "constant")
    sdf = bounded(load_sdf(model, device, params.batch), params.bound if params.clip_sphere else None)
    v, f, ext = sparse_marching_cubes(sdf, params.resolution, params.coarse_resolution, params.bound,
                                      params.chunk, log=log)
    t_mc = time.perf_counter() - t0
    raw = {"vertices": int(len(v)), "faces": int(len(f))}
    cap = 0
    if params.clip_sphere and params.open_at_bound and len(f):
        v, f, cap = drop_bound_cap(v, f, params.bound, 2.0 * params.bound / params.resolution)
        if cap:
            log(f"mesh: dropped {cap} faces of the bounding sphere's cap (the scene leaves the sphere)")
    culled = unseen = 0
    filled = (0, 0)
    cu = [(c.id, c.K, cam_from_unit(c.cam_from_world, wfu), c.width, c.height) for c in cams]   # unit frame
    if (params.fill_unobserved == "on" or (params.fill_unobserved == "auto" and background != "nerf"
                                           and masks is not None)) and len(f):
        t = time.perf_counter()
        v, f, *filled = fill_unobserved(v, f, cu, params.observed_cos, params.unobserved_min_share)
        log(f"mesh: replaced {filled[0]} faces no camera observes by {filled[1]} over their rim "
            f"({time.perf_counter() - t:.1f} s)")
    if (params.cull_masks == "on" or (params.cull_masks == "auto" and background != "nerf")) and masks is not None and len(f):
        fill = np.arange(len(f)) >= len(f) - filled[1]     # the fill is a guess inside the hull: no vote on it
        v, f, culled, votes = mask_cull(v, f, cu, masks, params, fill)
        log(f"mesh: dropped {culled} faces outside the masks of >= {votes} views")
    if (params.cull_unseen == "on" or (params.cull_unseen == "auto" and background == "nerf")) and len(f):
        t = time.perf_counter()
        v, f, unseen = cull_unseen(v, f, cu)
        log(f"mesh: dropped {unseen} faces no camera sees ({len(cu)} views, {time.perf_counter() - t:.1f} s)")
    v, f = cleanup(v, f, params.keep_largest, params.min_component_diameter, params.close_holes,
                   params.target_faces, params.taubin_steps)
    vw, fw = to_world(v, f, wfu)
    out_mesh = Path(out_mesh); out_figures = Path(out_figures)
    out_mesh.mkdir(parents=True, exist_ok=True); out_figures.mkdir(parents=True, exist_ok=True)
    write_ply(out_mesh / "mesh.ply", vw, fw)
    st = mesh_stats(vw, fw)
    figs = normal_figures(vw, fw, [(c.id, c.K, c.cam_from_world, c.width, c.height) for c in cams], out_figures)
    write_json(out_figures / "index.json", {"schema": "figures", "figures": figs})
    idx = {"schema": "mesh", "file": "mesh.ply", "frame": "world", **st,
           "extraction": {**ext, "raw": raw, "bound_cap_faces": cap, "culled_faces": culled, "unseen_faces": unseen,
                          "unobserved_faces": filled[0], "fill_faces": filled[1]}}  # timings: the log
    write_json(out_mesh / "index.json", idx)
    log(f"mesh: {st['vertices']} vertices, {st['faces']} faces, {st['components']} components, "
        f"watertight {st['watertight']}; marching cubes {t_mc:.1f}s ({ext['evaluated_points']} SDF points), "
        f"{time.perf_counter() - t0:.1f}s in all")
    return idx
