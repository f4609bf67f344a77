"""ingest: read the scene's photos (or render the built-in synthetic scene), fix orientation, downscale, collect GT.

``source: photos`` (default) reads ``<scene>/images/`` (photos.py) and, when scene.yaml names them,
validates ``gt_mesh`` (PLY/OBJ -> PLY) and ``gt_cameras`` (transforms.json / cameras.npz / COLMAP,
via stages.common.camera_formats; K rescaled to the downscaled images). ``source: synthetic``
renders ``object`` / ``views`` / ``resolution`` / ``seed`` / ``distractors`` / ``background`` /
``elevation`` (synthetic.py) and writes its exact GT (gt.py; with ``background: room`` the GT mesh is
the object plus the table top around it, and the gt index's ``eval_sphere`` the object's sphere that
the evaluator crops to); with ``mesh: FILE`` (PLY/OBJ in the
scene folder; ``up``: its up axis, default y) it renders that mesh instead of a built-in object,
moved to the renderer's world (bounding-box centre at the origin, bounding radius 0.95, up to +z). Both give the same three artifacts: ``images``
(image_set, per-image ``K`` when known), ``gt`` and ``figures`` (contact sheet, GT sheet).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from runner.context import StageContext, StageInputError
from stages.common.cameras import Camera
from stages.common.io import write_json, write_rgb

from .gt import contact_sheet, gt_sheet, thumbnail, write_no_gt, write_photo_gt, write_synthetic_gt
from .objects import BUILTIN_OBJECTS
from .photos import read_photos

BACKGROUNDS = ("black", "white", "sky", "room")   # == synthetic.BACKGROUNDS (kept here: no torch import)
UP_AXES = ("x", "y", "z", "-x", "-y", "-z")
SYNTHETIC_KEYS = ("object", "mesh", "up", "views", "resolution", "seed", "elevation", "distractors", "background")
# scene.yaml keys the runner accepts for synthetic scenes that this renderer does not use (yet)
UNUSED_SYNTHETIC_KEYS = ("fov_deg", "distance", "texture", "light", "supersample", "n_distractors")


@dataclass(frozen=True)
class Params:
    max_size: int = 1024
    """Longest side of user photos after downscaling, pixels (synthetic renders keep their resolution)."""
    min_size: int = 32
    """Photos whose shorter side is below this many pixels are skipped as too small."""
    min_images: int = 3
    """The stage fails when fewer usable images remain."""
    thumbs: int = 48
    """Most thumbnails on the contact sheet figure."""
    render_threads: int = 2
    """Worker threads of the synthetic renderer (one torch thread each)."""


def synthetic_config(cfg: Mapping[str, Any]) -> dict:
    """Checked renderer arguments from a scene config (keys: object or mesh, views, resolution, ...);
    ``mesh`` stays the scene.yaml string (the caller resolves and reads it)."""
    if cfg.get("mesh") is not None and cfg.get("object") is not None:
        raise StageInputError("scene.yaml object and mesh: give one of them (mesh renders your own mesh file)")
    out = {"object": cfg.get("object", "vase"), "views": cfg.get("views", 40), "resolution": cfg.get("resolution", 256),
           "seed": cfg.get("seed", 0), "distractors": cfg.get("distractors", False)}
    out["background"] = cfg.get("background", "sky" if out["distractors"] else "black")
    if cfg.get("mesh") is not None:
        if not isinstance(cfg["mesh"], str) or not cfg["mesh"]:
            raise StageInputError(f"scene.yaml mesh: {cfg['mesh']!r} must be a PLY or OBJ file name inside the scene folder")
        out["mesh"], out["object"] = cfg["mesh"], Path(cfg["mesh"]).stem
        out["up"] = cfg.get("up", "y")
        if out["up"] not in UP_AXES:
            raise StageInputError(f"scene.yaml up: {out['up']!r} is not an axis; use one of {', '.join(UP_AXES)}")
    elif out["object"] not in BUILTIN_OBJECTS:
        raise StageInputError(f"scene.yaml object: {out['object']!r} is not a built-in object; "
                              f"use one of {', '.join(BUILTIN_OBJECTS)}")
    for k, lo, hi in (("views", 3, 2000), ("resolution", 32, 4096), ("seed", 0, 2**31)):
        v = out[k]
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise StageInputError(f"scene.yaml {k}: {v!r} must be an integer in [{lo}, {hi}]")
    if cfg.get("elevation") is not None:   # absent: the renderer's default band (and index files as before)
        out["elevation"] = _elevation(cfg["elevation"])
    if not isinstance(out["distractors"], bool):
        raise StageInputError(f"scene.yaml distractors: {out['distractors']!r} must be true or false")
    if out["background"] not in BACKGROUNDS:
        raise StageInputError(f"scene.yaml background: {out['background']!r}; use one of {', '.join(BACKGROUNDS)}")
    return out


def _elevation(v: Any) -> list[float]:
    """scene.yaml elevation: [lowest, highest] camera elevation in degrees, -90 <= lowest < highest <= 90."""
    ok = (isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                              for x in v))
    if not ok or not -90 <= v[0] < v[1] <= 90:
        raise StageInputError(f"scene.yaml elevation: {v!r} must be [lowest, highest] in degrees with "
                              "-90 <= lowest < highest <= 90 (e.g. [-90, 90] for the whole sphere)")
    return [float(v[0]), float(v[1])]


def synthetic_cameras(cfg: Mapping[str, Any]) -> list[Camera]:
    """The cameras the built-in renderer uses for the synthetic scene config ``cfg`` (ids, K,
    cam_from_world), without rendering: for importing exact cameras (``poses: import``)."""
    from .synthetic import DEFAULT_ELEVATION, scene_cameras, view_ids
    args = synthetic_config(cfg)
    r = args["resolution"]
    K, Ms = scene_cameras(args["views"], r, args["seed"], args.get("elevation", DEFAULT_ELEVATION))
    return [Camera(i, r, r, K, M) for i, M in zip(view_ids(len(Ms)), Ms)]


def _intrinsics(cfg: Mapping[str, Any]) -> np.ndarray | None:
    d = cfg.get("intrinsics")
    if d is None:
        return None
    if not isinstance(d, Mapping) or any(k not in d for k in ("fx", "fy", "cx", "cy")):
        raise StageInputError("scene.yaml intrinsics: must be a mapping {fx, fy, cx, cy} in pixels of the upright photos")
    vals = {k: d[k] for k in ("fx", "fy", "cx", "cy")}
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) for v in vals.values()) \
            or vals["fx"] <= 0 or vals["fy"] <= 0:
        raise StageInputError(f"scene.yaml intrinsics: {dict(vals)} must be finite numbers with fx, fy > 0")
    return np.array([[vals["fx"], 0, vals["cx"]], [0, vals["fy"], vals["cy"]], [0, 0, 1]], float)


def ingest_synthetic(cfg: Mapping[str, Any], images_out: Path, gt_out: Path, fig_out: Path, params: Params,
                     log: logging.Logger, mesh: Path | None = None) -> dict:
    """Render the synthetic scene described by ``cfg`` (``mesh``: the resolved scene.yaml mesh file)
    and write images, GT and figures."""
    from .meshfile import load_mesh
    from .synthetic import render_synthetic
    args = synthetic_config(cfg)
    for k in UNUSED_SYNTHETIC_KEYS:
        if k in cfg:
            log.warning("scene.yaml %s: not used by the built-in renderer (it uses %s); ignored", k,
                        ", ".join(SYNTHETIC_KEYS))
    kw = {k: v for k, v in args.items() if k != "mesh"}
    if "mesh" in args:
        if mesh is None:
            raise StageInputError("scene.yaml mesh: the mesh file was not resolved; run the scene through the runner")
        m = load_mesh(mesh, "mesh")
        if m.faces is None:
            raise StageInputError(f"scene.yaml mesh {mesh.name}: has no faces; the renderer needs a triangle mesh")
        kw["mesh"] = m
    t0 = time.monotonic()
    sc = render_synthetic(**kw, threads=params.render_threads)
    log.info("rendered %s: %d views at %d px in %.1f s (GT mesh: %d faces)", args["object"], args["views"],
             args["resolution"], time.monotonic() - t0, len(sc.faces))
    images_out.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, im in zip(sc.ids, sc.images):
        write_rgb(images_out / f"{i}.png", im)
        entries.append({"id": i, "file": f"{i}.png", "width": im.shape[1], "height": im.shape[0], "K": sc.K.tolist()})
    idx = {"schema": "image_set", "color": "srgb8", "images": entries, "source": "synthetic", "synthetic": args}
    write_json(images_out / "index.json", idx)
    write_synthetic_gt(gt_out, sc)
    figs = [contact_sheet(fig_out, sc.ids, list(sc.images), params.thumbs),
            gt_sheet(fig_out, sc.ids, sc.images, sc.depth, sc.masks, sc.distractor_masks)]
    write_json(fig_out / "index.json", {"schema": "figures", "figures": figs})
    return idx


def ingest_photos(images_dir: Path, images_out: Path, gt_out: Path, fig_out: Path, params: Params,
                  log: logging.Logger, K: np.ndarray | None = None, gt_mesh: Path | None = None,
                  gt_cameras: Path | None = None) -> dict:
    """Read user photos from ``images_dir``; write images (+K when given), GT and figures."""
    if not images_dir.is_dir():
        raise StageInputError(f"{images_dir}: no images folder; put the photos in scenes/NAME/images/ "
                              "or set source: synthetic in scene.yaml")
    images_out.mkdir(parents=True, exist_ok=True)
    entries, bad, thumbs, sizes = [], [], [], {}
    for ph, name, problem in read_photos(images_dir, params.max_size, params.min_size, log):
        if ph is None:
            bad.append(f"{name} ({problem})")
            continue
        write_rgb(images_out / f"{ph.id}.png", ph.rgb)
        e = {"id": ph.id, "file": f"{ph.id}.png", "width": ph.rgb.shape[1], "height": ph.rgb.shape[0],
             "source_file": name, "source_size": list(ph.orig_size), "scale": list(ph.scale)}
        if K is not None:
            e["K"] = (np.diag([ph.scale[0], ph.scale[1], 1.0]) @ K).tolist()
        entries.append(e)
        sizes[ph.id] = ph
        thumbs.append(thumbnail(ph.rgb))
    if len(entries) < params.min_images:
        skipped = f"; skipped: {', '.join(bad)}" if bad else ""
        raise StageInputError(f"{images_dir}: only {len(entries)} usable image(s), need >= {params.min_images}"
                              f"{skipped}; add photos or replace the broken files")
    log.info("ingested %d photos (%d skipped) from %s", len(entries), len(bad), images_dir)
    idx = {"schema": "image_set", "color": "srgb8", "images": entries, "source": "photos", "skipped": bad}
    write_json(images_out / "index.json", idx)
    cams = _gt_cameras(gt_cameras, sizes, log) if gt_cameras is not None else None
    write_photo_gt(gt_out, gt_mesh, cams, log)
    fig = contact_sheet(fig_out, [e["id"] for e in entries], thumbs, params.thumbs)
    write_json(fig_out / "index.json", {"schema": "figures", "figures": [fig]})
    return idx


def _gt_cameras(path: Path, photos: dict, log: logging.Logger) -> list[Camera]:
    """GT cameras for the ingested photos, K rescaled like the images."""
    from stages.common.camera_formats import load_cameras
    if not path.exists():
        raise StageInputError(f"scene.yaml gt_cameras {path.name}: not found inside the scene folder")
    ids = list(photos)
    try:
        cams = load_cameras(path, image_ids=ids, image_sizes={i: p.orig_size for i, p in photos.items()})
    except StageInputError:
        raise
    except Exception as e:  # noqa: BLE001 - any parse error becomes one clear line
        raise StageInputError(f"scene.yaml gt_cameras {path.name}: cannot be read ({e})") from None
    out = []
    for c in cams:
        p = photos.get(c.id)
        if p is None:
            continue
        K = np.asarray(c.K, float)
        w, h = c.width, c.height
        if (c.width, c.height) == tuple(p.orig_size):
            K = np.diag([p.scale[0], p.scale[1], 1.0]) @ K
            w, h = p.rgb.shape[1], p.rgb.shape[0]
        out.append(Camera(c.id, w, h, K, np.asarray(c.cam_from_world, float)))
    if not out:
        raise StageInputError(f"scene.yaml gt_cameras {path.name}: no camera id matches an image id "
                              f"(cameras: {', '.join(c.id for c in cams[:3])}...; images: {', '.join(ids[:3])}...)")
    if len(out) < len(cams):
        log.info("gt_cameras: %d of %d cameras match ingested images", len(out), len(cams))
    return out


def run(ctx: StageContext, params: Params) -> None:
    cfg = ctx.scene.config
    source = cfg.get("source", "photos")
    outs = (ctx.output("images"), ctx.output("gt"), ctx.output("figures"))
    if source == "synthetic":
        mesh = ctx.scene.path(cfg["mesh"], "mesh") if cfg.get("mesh") else None
        ingest_synthetic(cfg, *outs, params, ctx.log, mesh=mesh)
    elif source == "photos":
        mesh = ctx.scene.path(cfg["gt_mesh"], "gt_mesh") if cfg.get("gt_mesh") else None
        cams = ctx.scene.path(cfg["gt_cameras"], "gt_cameras") if cfg.get("gt_cameras") else None
        ingest_photos(Path(ctx.input("scene")) / "images", *outs, params, ctx.log, K=_intrinsics(cfg),
                      gt_mesh=mesh, gt_cameras=cams)
    else:
        raise StageInputError(f"scene.yaml source: {source!r}; use photos or synthetic")


__all__ = ["Params", "run", "ingest_photos", "ingest_synthetic", "synthetic_cameras", "synthetic_config", "write_no_gt"]
