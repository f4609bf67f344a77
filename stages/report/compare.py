"""Runs side by side: ``python -m stages.report.compare a,b`` (``make compare NAME=a,b``).

Puts the 3D views of two or more runs' reports in one page, one panel each, with the same camera
(turning one panel turns the others) and the same error colour scale (the first run's
``error_scale_rel`` unless ``--error-scale`` is given), plus their metrics in one table. It reads
the 3D view's figure back from each run's published report page (and its ``assets/metrics.json``),
so it recomputes nothing; a run is named by its scene name (its runs folder is found through the runner) or given
as a path to a report folder. The page goes to ``_compare/<a>_vs_<b>/index.html`` beside the first run's folder
(``runs/_compare/...``) unless ``--out`` says otherwise.
"""
from __future__ import annotations

import argparse
import sys
from html import escape
from dataclasses import dataclass
from pathlib import Path

from runner.context import RunError, SpecError, StageInputError

from stages.common.io import read_json

from .html import compare_page
from .plot3d import read_figure, side_by_side, view_html

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class RunReport:
    name: str
    folder: Path     # a published report folder (report.json, index.html, assets/)


def locate(name: str) -> RunReport:
    """A run's report folder: ``name`` itself when it is a report folder, else the scene's runs folder
    as the runner lays it out (``runs/NAME/report/report``, ``RUNNER_RUNS_DIR`` honoured)."""
    p = Path(name)
    if (p / "report.json").is_file():
        parts = p.resolve().parts      # runs/NAME/report/report -> NAME; x/report -> x; x -> x
        return RunReport(parts[-3] if parts[-2:] == ("report", "report") else
                         parts[-2] if parts[-1] == "report" else parts[-1], p)
    from runner.engine import SceneRun
    folder = SceneRun(REPO, name).folder.stage_dir("report") / "report"
    if not (folder / "report.json").is_file():
        raise StageInputError(f"{folder}: run {name!r} has no published report; run 'make scene NAME={name}' first")
    return RunReport(name, folder)


def compare_runs(runs: list[RunReport], out: Path, error_scale_rel: float | None = None) -> Path:
    """Write the comparison page ``out``/index.html; returns its path."""
    if len(runs) < 2:
        raise StageInputError("compare: give at least two runs, e.g. NAME=a,b")
    figs = [read_figure(r.folder / "index.html") for r in runs]
    frames = [f["layout"]["meta"]["frame"] for f in figs]
    if len(set(frames)) > 1:
        raise StageInputError(f"compare: the runs' 3D views are in different frames ({', '.join(frames)}); rerun "
                              "evaluate where the alignment to GT is missing, or compare runs of one scene")
    scale = float(error_scale_rel if error_scale_rel is not None else figs[0]["layout"]["meta"]["error_scale_rel"])
    titles = [_title(r.name, f) for r, f in zip(runs, figs)]
    metrics = [read_json(r.folder / "assets/metrics.json") if (r.folder / "assets/metrics.json").is_file() else None
               for r in runs]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    note = "" if frames[0] == "gt" else ("no run is aligned to GT: each panel is in its own run's frame, so the "
                                         "shared camera need not show the same side of the object")
    html = compare_page([r.name for r in runs], view_html(side_by_side(figs, titles, scale), height=760), metrics,
                        note)
    (out / "index.html").write_text(html, encoding="utf-8")
    return out / "index.html"


def _title(name: str, fig: dict) -> str:
    faces = fig["layout"]["meta"].get("mesh_faces")
    return f"<b>{escape(name)}</b>" + (f" · {faces:,} faces shown" if faces else " · no mesh")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m stages.report.compare", description=__doc__.splitlines()[0])
    ap.add_argument("runs", help="comma-separated scene names or report folders, e.g. demo,demo_nowavelet")
    ap.add_argument("--out", type=Path, help="output folder (default runs/_compare/<a>_vs_<b>)")
    ap.add_argument("--error-scale", type=float, help="top of the error colour scale, GT radii")
    args = ap.parse_args(argv)
    try:
        runs = [locate(n) for n in args.runs.split(",") if n]
        out = args.out or runs[0].folder.parents[2] / "_compare" / "_vs_".join(r.name for r in runs)
        page = compare_runs(runs, out, args.error_scale)
    except (StageInputError, SpecError, RunError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {page} ({page.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
