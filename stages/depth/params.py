"""The depth stage's params, passed as they are to the backends (plane sweep, consistency, ONNX)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

MAX_ELEMS = 24_000_000  # plane sweep: bound on planes x sources x pixels held at once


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
    """onnx: path of the .onnx model (absolute, or relative to the scene folder, then the repository)."""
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
