"""How much of a fit's error lies under the object's unseen bottom? ``python -m bench.bottom_bulge RUN_DIR [RUN_DIR ...]``

RUN_DIR is a scene's runs folder with GT. Draws area-uniform random points on the reconstruction
(brought into the GT frame by the ``gt_from_rec`` that evaluate wrote; evaluate's own sampler spaces
its points instead, and no evaluation sphere crops them here), keeps those evaluate's GT-mask cull
keeps, takes each sample's point-to-triangle distance to the GT mesh
(clamped at 10 % of the GT radius), and splits the samples at the GT's lowest point along its tallest
axis: the share below it and their mean distance against the others', in % of the radius. A closure of
an unseen bottom that sags below the true one shows as a share of samples below with a large mean.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def gt_bottom(gt_vertices: np.ndarray) -> tuple[int, float]:
    """The GT's tallest axis (its up, for the objects the renderer stands on a table) and its lowest
    coordinate along it: gt_vertices [V, 3] -> (axis, lowest)."""
    up = int(np.argmax(np.ptp(gt_vertices, 0)))
    return up, float(gt_vertices[:, up].min())


def split_below(points: np.ndarray, dist: np.ndarray, gt_vertices: np.ndarray) -> dict:
    """points [N, 3] and their distances [N] (any unit) against the GT's lowest point along its tallest
    axis -> {axis, share_below, mean_below, mean_other, depth_below (how far under it the lowest lies)}."""
    up, low = gt_bottom(gt_vertices)
    below = points[:, up] < low
    return {"axis": up, "share_below": float(below.mean()),
            "mean_below": float(dist[below].mean()) if below.any() else None,
            "mean_other": float(dist[~below].mean()) if (~below).any() else None,
            "depth_below": float(low - points[below, up].min()) if below.any() else 0.0}


def bulge(run_dir: Path, n: int = 200000, seed: int = 0) -> dict:
    from stages.common.io import read_ply
    from stages.evaluate import cull_views, read_ground_truth
    from stages.evaluate.distances import mesh_distance, sample_surface
    from stages.evaluate.geometry import cull_by_masks
    r = Path(run_dir)
    truth = read_ground_truth(r / "ingest" / "gt")
    V, F, _ = read_ply(r / "mesh" / "mesh" / "mesh.ply")
    T = np.array(json.loads((r / "evaluate" / "metrics" / "metrics.json").read_text())["gt_from_rec"])
    V = V @ T[:3, :3].T + T[:3, 3]
    P = sample_surface(V, F, n, np.random.default_rng(seed))[0]
    views = cull_views(truth, None, None, np.eye(4))
    if views:
        P = P[cull_by_masks(P, views, 0)]
    gv, gf = truth.mesh
    cap = 0.1 * truth.radius
    d = np.minimum(mesh_distance(P, gv, gf, cap), cap) / truth.radius * 100
    return {"run": r.name, "samples": int(len(P)), **split_below(P, d, np.asarray(gv)),
            "unit": "% of the GT radius (distances clamped at 10 %)"}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    for r in ap.parse_args(argv).runs:
        print(json.dumps(bulge(r)), flush=True)


if __name__ == "__main__":
    main()
