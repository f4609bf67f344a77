"""Evaluation figures: distance histograms, error-coloured point renders, pose errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.io import write_json, write_rgb
from stages.common.render import orbit_views, render_points


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def error_colors(d: np.ndarray, vmax: float) -> np.ndarray:
    """Colours [N, 3] in [0, 1]: viridis-like ramp over [0, vmax], red beyond."""
    import matplotlib
    x = np.clip(np.nan_to_num(d, posinf=vmax * 2) / vmax, 0, 1)
    col = matplotlib.colormaps["viridis"](x)[:, :3]
    col[~(d <= vmax)] = (0.85, 0.1, 0.1)
    return col


def write_figures(out: Path, arrays: dict | None, metrics: dict, up: np.ndarray | None,
                  gt_center: np.ndarray | None, max_points: int = 300_000) -> None:
    """Write the figures artifact (PNG files + index.json) into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figs = []
    plt = _plt()
    if arrays is not None:
        r = metrics["radius"]
        tau = metrics["tau"]
        fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
        bins = np.linspace(0, 4 * tau / r * 100, 60)
        for key, lab in (("acc", "accuracy (rec→GT)"), ("comp", "completeness (GT→rec)")):
            d = arrays[key] / r * 100
            ax.hist(np.clip(d, 0, bins[-1]), bins=bins, histtype="step", lw=1.5, label=lab, density=True)
        ax.axvline(tau / r * 100, color="k", ls="--", lw=1, label=f"tau = {tau / r * 100:.2g}% of radius")
        ax.set_xlabel("distance, % of GT radius (last bin: beyond)")
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "distance_hist.png")
        plt.close(fig)
        figs.append({"file": "distance_hist.png", "title": "Point-to-surface distances",
                     "caption": f"chamfer {metrics['chamfer_rel'] * 100:.3f}% of radius, "
                                f"F1@{metrics['tau_rel'] * 100:g}% = {metrics['f1']:.3f}"})
        rng = np.random.default_rng(0)
        view = orbit_views(gt_center if gt_center is not None else arrays["gt_points"].mean(0), r, 1,
                           width=360, height=360, up=up)[0]
        tiles = []
        for pk, dk in (("rec_points", "acc"), ("gt_points", "comp")):
            P, d = arrays[pk], arrays[dk]
            if len(P) > max_points:
                i = rng.choice(len(P), max_points, replace=False)
                P, d = P[i], d[i]
            tiles.append(render_points(P, error_colors(d, tau), view.K, view.cam_from_world,
                                       view.width, view.height, radius_px=2))
        write_rgb(out / "error_points.png", np.concatenate(tiles, 1))
        figs.append({"file": "error_points.png", "title": "Errors on the surfaces",
                     "caption": "left: reconstruction coloured by accuracy; right: GT coloured by "
                                "completeness; dark→yellow = 0→tau, red = beyond tau"})
    pose = metrics.get("pose")
    if pose and pose.get("views"):
        ids = [v["id"] for v in pose["views"]]
        fig, ax = plt.subplots(1, 2, figsize=(8, 2.8), dpi=100)
        ax[0].bar(range(len(ids)), [v["rot_deg"] for v in pose["views"]])
        ax[0].set_title("rotation error (deg)", fontsize=9)
        ax[1].bar(range(len(ids)), [100 * v["center_err_rel"] for v in pose["views"]], color="tab:orange")
        ax[1].set_title("centre error (% of radius)", fontsize=9)
        for a in ax:
            a.set_xlabel("view")
        fig.tight_layout()
        fig.savefig(out / "pose_errors.png")
        plt.close(fig)
        figs.append({"file": "pose_errors.png", "title": "Pose errors per view",
                     "caption": f"median {pose['rot_deg_median']:.3f}°, "
                                f"{100 * pose['center_err_rel_median']:.3f}% of radius"})
    write_json(out / "index.json", {"schema": "figures", "figures": figs})
