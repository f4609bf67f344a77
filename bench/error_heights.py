"""Where does a fit's chamfer come from, by height? ``python -m bench.error_heights RUN_DIR [RUN_DIR ...]``

RUN_DIR is a scene's runs folder with GT and an evaluation. The evaluator's own samples and
point-to-triangle distances are computed again (``stages.evaluate``'s geometry step, with the params
the evaluate stage recorded and the GT-from-reconstruction alignment metrics.json holds; the chamfer
they give is checked against metrics.json's), and both sides are split by height above the GT's
lowest point along its tallest axis, in GT radii. Per band: the share of the samples, their mean
distance (those under max_dist, in % of the radius), the band's share of the accuracy and the
completeness sums that the chamfer averages, and the outliers the chamfer drops. A support surface the
fit lost shows as a low band whose completeness share is far above its sample share (demo_room at
5ee110f: the table ring, 5.4 % of the GT's samples, held 42 % of the completeness sum), a closure
under it as the same on the accuracy side.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bench.bottom_bulge import gt_bottom

EDGES = (-np.inf, 0.01, 0.05, 0.15, 0.4, 0.7, 1.0, 1.5, np.inf)   # height above the GT's lowest point, GT radii


def height_bands(points: np.ndarray, dist: np.ndarray, gt_vertices: np.ndarray, radius: float, max_dist: float,
                 edges: tuple[float, ...] = EDGES) -> list[dict]:
    """points [N, 3] and their distances [N] (GT units) -> one row per height band: from, to (radii above
    the GT's lowest point along its tallest axis), share (of the N samples), mean_rel (% of the radius,
    over those under max_dist; None when none), sum_share (of the sum under max_dist), outliers (count
    at or over max_dist)."""
    up, low = gt_bottom(gt_vertices)
    h = (points[:, up] - low) / radius
    keep = dist < max_dist
    total = float(dist[keep].sum())
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = (h >= lo) & (h < hi)
        kept = s & keep
        rows.append({"from": float(lo), "to": float(hi), "share": float(s.mean()),
                     "mean_rel": float(dist[kept].mean() / radius * 100) if kept.any() else None,
                     "sum_share": float(dist[kept].sum() / total) if total > 0 else 0.0,
                     "outliers": int((s & ~keep).sum())})
    return rows


def error_heights(run_dir: Path) -> dict:
    from stages.common.cameras import read_camera_set
    from stages.evaluate import Params, _geometry, _read_mesh, read_ground_truth
    r = Path(run_dir)
    metrics = json.loads((r / "evaluate" / "metrics" / "metrics.json").read_text())
    params = Params(**json.loads((r / "evaluate" / "_stage.json").read_text())["params"])
    truth = read_ground_truth(r / "ingest" / "gt")
    cams, world_from_unit = read_camera_set(r / "sfm" / "cameras")[:2]
    rec = _read_mesh(r / "mesh" / "mesh", "reconstructed", world_from_unit)
    masks = r / "masks" / "masks"
    geo, arrays = _geometry(params, rec, truth, masks if masks.exists() else None, cams,
                            np.array(metrics["gt_from_rec"]))
    gv = np.asarray(truth.mesh[0])
    return {"run": r.name, "chamfer_rel": geo["chamfer_rel"], "metrics_chamfer_rel": metrics["chamfer_rel"],
            "accuracy": height_bands(arrays["rec_points"], arrays["acc"], gv, truth.radius, geo["max_dist"]),
            "completeness": height_bands(arrays["gt_points"], arrays["comp"], gv, truth.radius, geo["max_dist"])}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    for run in ap.parse_args(argv).runs:
        out = error_heights(run)
        same = abs(out["chamfer_rel"] - out["metrics_chamfer_rel"]) < 1e-9
        print(f"{out['run']}: chamfer {100 * out['chamfer_rel']:.4f} % "
              f"({'as' if same else 'NOT as'} metrics.json's {100 * out['metrics_chamfer_rel']:.4f} %)")
        for side in ("accuracy", "completeness"):
            print(f"  {side}: height above the GT's lowest point (radii) | samples | mean (% r) | share of the sum | outliers")
            for b in out[side]:
                mean = "-" if b["mean_rel"] is None else f"{b['mean_rel']:.3f}"
                print(f"    [{b['from']:5.2f}, {b['to']:5.2f}) | {100 * b['share']:5.1f} % | {mean:>6} | "
                      f"{100 * b['sum_share']:5.1f} % | {b['outliers']}")
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
