"""One self-contained HTML page: inputs, each stage's figures, mesh renders, metrics, stage table.

Chosen here: plain HTML with inline CSS and no scripts; every asset (thumbnails, copied figure PNGs,
renders, metrics.json) lives under ``assets/`` and is linked relatively, so the folder can be
zipped, mailed or served as is. Mesh renders come from ``stages.common.render`` (grey headlight
shading from orbit views around the GT, or the mesh when there is no GT); when evaluate aligned the
reconstruction to GT (``gt_from_rec`` in metrics.json) the two are shown side by side from the same
views. The stage table comes from the runner's receipts.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from runner.context import StageContext, StageInputError
from stages.common.io import read_index, read_json, write_json

from .assets import copy_figures, mesh_renders, thumbnails
from .html import page

FIGURE_INPUTS = ("ingest", "sfm", "masks", "depth", "wavelet_ae", "sdf", "mesh", "evaluate")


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


def run(ctx: StageContext, params: Params) -> None:
    figs = {s: ctx.input(f"fig_{s}") for s in FIGURE_INPUTS if ctx.has_input(f"fig_{s}")}
    build_report(ctx.output("report"), ctx.input("images"), ctx.input("gt") if ctx.has_input("gt") else None,
                 ctx.input("metrics") if ctx.has_input("metrics") else None,
                 ctx.input("mesh") if ctx.has_input("mesh") else None, figs, dict(ctx.receipts()),
                 ctx.scene.name, ctx.scene.profile, params,
                 cameras=ctx.input("cameras") if ctx.has_input("cameras") else None)


def build_report(out: Path, images: Path, gt: Path | None, metrics: Path | None, mesh: Path | None,
                 figures: dict[str, Path], receipts: dict, scene: str, profile: str,
                 params: Params = Params(), cameras: Path | None = None) -> Path:
    """Write index.html, assets/ and report.json into ``out``; returns the HTML path."""
    out = Path(out)
    assets = out / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    if not (Path(images) / "index.json").is_file():
        raise StageInputError(f"{images}/index.json: image_set index missing; rerun ingest")
    m = None
    if metrics is not None:
        mp = Path(metrics) / "metrics.json"
        if not mp.is_file():
            raise StageInputError(f"{mp}: metrics.json missing; rerun evaluate")
        m = read_json(mp)
        write_json(assets / "metrics.json", m)
    thumbs = thumbnails(Path(images), assets, params.thumbnails, params.thumb_size)
    renders = mesh_renders(assets, mesh, gt, (m or {}).get("gt_from_rec"), params.render_views,
                           params.render_size, params.render_mode, cameras)
    figs = []
    for stage in FIGURE_INPUTS:
        if stage in figures:
            if read_index(figures[stage]).get("schema") != "figures":
                raise StageInputError(f"{figures[stage]}/index.json: not a figures artifact")
            figs.append((stage, copy_figures(stage, figures[stage], assets)))
    html = page(scene, profile, thumbs, renders, figs, m, receipts)
    (out / "index.html").write_text(html, encoding="utf-8")
    write_json(out / "report.json", {"schema": "report", "html": "index.html"})
    return out / "index.html"
