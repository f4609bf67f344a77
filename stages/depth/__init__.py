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

from runner.context import StageContext

from .core import run_depth
from .params import Params

__all__ = ["Params", "run"]


def run(ctx: StageContext, params: Params) -> None:
    """Unpack the context and call the typed core."""
    model = ctx.param_path(params.model, "depth.model") if params.backend == "onnx" and params.model else None
    run_depth(params, ctx.input("images"), ctx.input("cameras"), ctx.input("points"), ctx.optional_input("masks"),
              ctx.input("gt"), ctx.output("depth"), ctx.output("figures"), model=model, device=ctx.device,
              log=ctx.log, progress=lambda it, d: ctx.progress(it, d))
