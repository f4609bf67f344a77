"""The depth prior against the renderer's GT depth, by confidence: ``python -m bench.depth_error RUN_DIR [...]``

RUN_DIR is a synthetic scene's runs folder (ingest/gt with depths, depth/depth). The prior lives in the
unit frame and the GT in the world frame, so the prior is first scaled onto the GT by the median ratio
of the confident pixels (confidence >= 0.6). Prints, per confidence band, the share of the pixels, the
median and 90th percentile of the relative error and the share off by more than 2 % and 5 %, then the
share of the confidence-weighted squared error (what Eq. 12's depth loss sums) that the > 5 % pixels carry.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

BANDS = ((0.0, 0.3), (0.3, 0.6), (0.6, 1.01))


def depth_errors(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(relative error [N] after the median-ratio scale, confidence [N]) over pixels where both depths exist."""
    from stages.common.io import DepthSet, GtIndex, read_exr
    run_dir = Path(run_dir)
    gt, prior = GtIndex.read(run_dir / "ingest" / "gt"), DepthSet.read(run_dir / "depth" / "depth")
    ratios, confs = [], []
    for e in prior.depths:
        if e.id not in gt.depths or prior.confidence_path(e) is None:
            continue
        d = read_exr(prior.depth_path(e)).squeeze()
        c = read_exr(prior.confidence_path(e)).squeeze()
        g = read_exr(gt.path(gt.depths[e.id])).squeeze()
        ok = (d > 0) & (g > 0) & np.isfinite(g)
        ratios.append(d[ok] / g[ok])
        confs.append(c[ok])
    if not ratios:
        raise SystemExit(f"{run_dir}: no view with both a prior depth and a GT depth")
    ratio, conf = np.concatenate(ratios), np.concatenate(confs)
    return ratio / np.median(ratio[conf >= 0.6]) - 1.0, conf


def main(argv: list[str]) -> int:
    for run in argv:
        err, conf = depth_errors(Path(run))
        print(f"{Path(run).name}: {err.size} pixels")
        for lo, hi in BANDS:
            a = np.abs(err[(conf >= lo) & (conf < hi)])
            if a.size:
                print(f"  confidence [{lo}, {min(hi, 1.0)}]: {a.size / err.size:.2f} of the pixels, relative error "
                      f"median {np.median(a):.4f}, p90 {np.percentile(a, 90):.4f}, > 2 % {np.mean(a > 0.02):.3f}, "
                      f"> 5 % {np.mean(a > 0.05):.3f}")
        sq = conf * err ** 2
        print(f"  share of the confidence-weighted squared error from pixels > 5 % off: "
              f"{sq[np.abs(err) > 0.05].sum() / sq.sum():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]) if len(sys.argv) > 1 else "usage: python -m bench.depth_error RUN_DIR ...")
