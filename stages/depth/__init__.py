"""Per-view depth priors (multi-view plane sweep, an ONNX monocular model, or the GT) in the unit frame.

Backends (param ``backend``):
- ``plane_sweep`` (default, no model): fronto-parallel sweep in inverse depth with 5x5 NCC over the
  best k of K sources, guided-filter aggregation, parabolic WTA, then a surface-following
  refinement (sources re-warped by the current depth map) that removes the fronto-parallel floor;
  multi-view geometric consistency gives the confidence (>= 0.5: agrees with another view), consistent
  neighbours are fused, the rest is refilled by an edge-aware fill (confidence 0.2, or 0.5 where two
  neighbours' filled maps agree). See plane_sweep.py / consistency.py.
- ``onnx``: a user's monocular model (Depth Anything V2 / MiDaS relative inverse depth, or metric
  depth) via onnxruntime, scale/shift-aligned to the SfM points seen in each view (align.py).
- ``gt``: the scene's GT depth mapped into the unit frame by a robust similarity of camera centres.
Output: depth_set (float32 z-depth EXR, unit frame, 0 = unknown; confidence EXR in [0, 1]; per-view
stats in the index) and figures (image | depth | confidence for a few views).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from runner.context import StageContext

from .core import run_depth
from .plane_sweep import SweepConfig


@dataclass(frozen=True)
class Params:
    backend: Literal["plane_sweep", "onnx", "gt"] = "plane_sweep"
    """Depth source: built-in multi-view plane sweep, an ONNX monocular model (``model``), or the scene's GT."""
    num_planes: int = 32
    """plane_sweep: fronto-parallel planes, uniform in inverse depth between the sparse points' bounds."""
    num_sources: int = 5
    """plane_sweep: source views per reference, chosen by viewing angle (about 10 degrees preferred)."""
    best_k: int = 3
    """plane_sweep: the k lowest source costs are averaged per pixel (occlusion robustness)."""
    ncc_radius: int = 2
    """plane_sweep: NCC window radius in pixels (2 -> 5x5)."""
    aggregation_radius: int = 4
    """plane_sweep: guided-filter radius for cost aggregation per plane (0 = none)."""
    aggregation_eps: float = 0.001
    """plane_sweep: guided-filter regulariser (grey guide in [0, 1])."""
    refine_iters: int = 2
    """plane_sweep: surface-following refinement rounds after the sweep (0 = fronto-parallel only)."""
    refine_hypotheses: int = 5
    """plane_sweep: inverse-depth offsets tried per refinement round (odd)."""
    plane_chunk: int = 8
    """plane_sweep: planes evaluated together (running minimum across chunks bounds memory)."""
    depth_margin: float = 0.05
    """plane_sweep: relative widening of the sparse points' depth range (1st-99th percentile)."""
    check_px: float = 1.0
    """plane_sweep: geometric consistency, max reprojection error in pixels."""
    check_rel: float = 0.01
    """plane_sweep: geometric consistency, max relative depth difference."""
    full_views: int = 2
    """plane_sweep: consistent neighbour views for confidence 1 (confidence = count / this)."""
    min_ncc: float = 0.1
    """plane_sweep: pixels whose best-k NCC is below this get confidence 0."""
    fuse: bool = True
    """plane_sweep: average each depth with its consistent neighbours' reprojected depths."""
    fill_holes: bool = True
    """Refill unconfident pixels (foreground, or whole image without masks) by an edge-aware fill."""
    fill_confidence: float = 0.2
    """Confidence given to refilled pixels."""
    recheck_filled: bool = True
    """plane_sweep: refilled pixels on which the neighbours' filled maps agree (2 views) get confidence 0.5."""
    model: str | None = None
    """onnx: path of the .onnx model (absolute, or relative to the scene folder / working directory)."""
    family: Literal["depth_anything_v2", "midas", "metric"] = "depth_anything_v2"
    """onnx: output convention: relative inverse depth (depth_anything_v2, midas) or metric depth."""
    input_size: int = 0
    """onnx: shorter input side in pixels for dynamic-size models (0 = family default: 518 / 384 / 512)."""
    size_multiple: int = 0
    """onnx: input sides are rounded to this multiple (0 = family default: 14 / 32 / 32)."""
    mean: tuple[float, float, float] | None = None
    """onnx: per-channel normalisation mean on RGB in [0, 1] (None = family default)."""
    std: tuple[float, float, float] | None = None
    """onnx: per-channel normalisation std (None = family default)."""
    align_outlier: float = 3.0
    """onnx: alignment rejects points beyond this many robust sigmas (MAD) of the residual."""
    min_track: int = 2
    """Sparse points used for bounds/alignment need at least this track length."""
    figure_views: int = 4
    """Views shown in the figures."""


def run(ctx: StageContext, params: Params) -> None:
    """Unpack the context and params and call the typed core."""
    p = params
    sweep = SweepConfig(num_planes=p.num_planes, num_sources=p.num_sources, best_k=p.best_k,
                        ncc_radius=p.ncc_radius, agg_radius=p.aggregation_radius, agg_eps=p.aggregation_eps,
                        refine_iters=p.refine_iters, refine_hypotheses=p.refine_hypotheses, chunk=p.plane_chunk)
    sweep_opts = dict(margin=p.depth_margin, check_px=p.check_px, check_rel=p.check_rel, full_views=p.full_views,
                      min_ncc=p.min_ncc, fuse=p.fuse, fill=p.fill_holes, fill_conf=p.fill_confidence,
                      recheck_filled=p.recheck_filled)
    onnx_opts = dict(model=p.model, family=p.family, input_size=p.input_size, mean=p.mean, std=p.std,
                     outlier=p.align_outlier, size_multiple=p.size_multiple, scene_dir=ctx.scene.dir)
    run_depth(ctx.input("images"), ctx.input("cameras"), ctx.input("points"),
              ctx.input("masks") if ctx.has_input("masks") else None, ctx.input("gt"),
              ctx.output("depth"), ctx.output("figures"), backend=p.backend, sweep=sweep,
              sweep_opts=sweep_opts, onnx_opts=onnx_opts, min_track=p.min_track, figure_views=p.figure_views,
              device=ctx.device, log=ctx.log, progress=lambda it, d: ctx.progress(it, d))
