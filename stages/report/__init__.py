"""One self-contained HTML page: inputs, an interactive 3D view, each stage's figures, mesh
renders, metrics, stage table.

Chosen here: plain HTML with inline CSS; the only script is plotly.js, embedded once in the page
with the 3D view's data (no network, no CDN); the page is the only copy of that data, and
``compare`` reads it back from there. Every other asset (thumbnails, copied figure PNGs, renders,
metrics.json) lives under ``assets/`` and is linked relatively, so the folder can be zipped, mailed or served as is. The 3D
view (``view3d.py``, ``plot3d.py``) holds the mesh decimated to ``view_faces``, the GT mesh, the
training and held-out camera frusta and the SfM points, in the GT frame after the evaluator's
alignment (``gt_from_rec`` in metrics.json), with a per-vertex error colouring on a fixed scale.
Mesh renders come from ``stages.common.render`` (grey headlight shading from orbit views around
the GT, or the mesh when there is no GT); with the alignment the two are shown side by side from
the same views. The stage table comes from the runner's receipts.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping

from runner.context import StageContext, StageInputError
from stages.common.io import read_index, read_json, write_json

from .assets import copy_figures, mesh_renders, thumbnails
from .html import page, view3d_caption
from .plot3d import figure_dict, view_html
from .view3d import ViewInputs, alignment, build_view

FIGURE_INPUTS = ("ingest", "sfm", "masks", "depth", "wavelet_ae", "sdf", "mesh", "evaluate")
OPTIONAL_INPUTS = ("gt", "metrics", "mesh", "cameras", "points", "sdf")


@dataclass(frozen=True)
class Params:
    thumbnails: int = 12
    """How many input images to show (evenly picked)."""
    thumb_size: int = 160
    """Longest side of a thumbnail, pixels."""
    render_views: int = 4
    """Orbit views of the mesh."""
    render_size: int = 320
    """Render width and height, pixels."""
    render_mode: Literal["shaded", "normal"] = "shaded"
    """shaded: grey headlight Lambertian; normal: normal-map colours."""
    view_faces: int = 100_000
    """Face budget of each mesh in the interactive 3D view (quadric decimation); 0 leaves the view out."""
    view_points: int = 20_000
    """Most SfM points drawn in the 3D view (an even random subset beyond that)."""
    error_scale_rel: float = 0.02
    """Top of the 3D view's fixed error colour scale: distance to the GT surface in GT radii."""


@dataclass(frozen=True)
class ReportInputs:
    """The artifact folders the report reads; all but ``images`` are optional."""
    images: Path
    gt: Path | None = None
    metrics: Path | None = None
    mesh: Path | None = None
    cameras: Path | None = None
    points: Path | None = None
    sdf: Path | None = None
    figures: Mapping[str, Path] = field(default_factory=dict)


def run(ctx: StageContext, params: Params) -> None:
    opt = {n: ctx.optional_input(n) for n in OPTIONAL_INPUTS}
    figs = {s: ctx.input(f"fig_{s}") for s in FIGURE_INPUTS if ctx.has_input(f"fig_{s}")}
    build_report(ctx.output("report"), ReportInputs(ctx.input("images"), figures=figs, **opt),
                 dict(ctx.receipts), ctx.scene.name, ctx.scene.profile, params)


def check_inputs(inp: ReportInputs) -> None:
    """Each given folder has its index file, and each figures input is a figures artifact."""
    need = [(inp.images, "index.json", "image_set", "ingest"), (inp.metrics, "metrics.json", "metrics", "evaluate"),
            (inp.mesh, "index.json", "mesh", "mesh"), (inp.gt, "index.json", "gt", "ingest"),
            (inp.cameras, "index.json", "camera_set", "sfm"), (inp.points, "index.json", "point_cloud", "sfm"),
            (inp.sdf, "index.json", "sdf_model", "sdf")]
    need += [(d, "index.json", "figures", s) for s, d in inp.figures.items()]
    for folder, name, what, stage in need:
        if folder is not None and not (Path(folder) / name).is_file():
            raise StageInputError(f"{Path(folder) / name}: {what} index missing; rerun {stage}")
    for stage, d in inp.figures.items():
        if read_index(d).get("schema") != "figures":
            raise StageInputError(f"{d}/index.json: not a figures artifact; rerun {stage}")


def build_report(out: Path, inp: ReportInputs, receipts: dict, scene: str, profile: str,
                 params: Params = Params()) -> Path:
    """Write index.html, assets/ and report.json into ``out``; returns the HTML path."""
    check_inputs(inp)
    out = Path(out)
    assets = out / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    m, gt_from_rec = None, None
    if inp.metrics is not None:
        mp = Path(inp.metrics) / "metrics.json"
        m = read_json(mp)
        gt_from_rec = alignment(m, str(mp))
        write_json(assets / "metrics.json", m)
    view, fragment = None, ""
    if params.view_faces > 0:
        vin = ViewInputs(mesh=inp.mesh, gt=inp.gt, cameras=inp.cameras, points=inp.points, sdf=inp.sdf,
                         gt_from_rec=gt_from_rec, gt_radius=(m or {}).get("radius"))
        view = build_view(vin, params.view_faces, params.view_points, params.error_scale_rel)
    if view is not None:
        fragment = view_html(figure_dict(view)) + view3d_caption(view)
    thumbs = thumbnails(Path(inp.images), assets, params.thumbnails, params.thumb_size)
    renders = mesh_renders(assets, inp.mesh, inp.gt, gt_from_rec, params.render_views,
                           params.render_size, params.render_mode, inp.cameras)
    figs = [(stage, copy_figures(stage, inp.figures[stage], assets)) for stage in FIGURE_INPUTS
            if stage in inp.figures]
    html = page(scene, profile, thumbs, renders, figs, m, receipts, fragment)
    (out / "index.html").write_text(html, encoding="utf-8")
    write_json(out / "report.json", {"schema": "report", "html": "index.html"})
    return out / "index.html"
