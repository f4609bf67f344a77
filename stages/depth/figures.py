"""Figures for the report: image | colour-mapped depth | confidence for a few evenly spaced views."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.io import write_json

from .views import View


def write_figures(folder: Path, views: list[View], depths: list[np.ndarray], confs: list[np.ndarray],
                  n: int) -> dict:
    """One PNG per chosen view (depth in turbo between its 2nd and 98th percentile, confidence in
    grey 0..1) plus the figures index; returns the index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    if n > 0 and views:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        picks = sorted(set(np.linspace(0, len(views) - 1, min(n, len(views))).round().astype(int).tolist()))
        for i in picks:
            v, d, c = views[i], depths[i], confs[i]
            valid = d > 0
            lo, hi = (np.percentile(d[valid], [2, 98]) if valid.any() else (0.0, 1.0))
            fig, ax = plt.subplots(1, 3, figsize=(10.5, 3.6), dpi=90)
            ax[0].imshow(v.image)
            ax[0].set_title(f"{v.id}")
            im = ax[1].imshow(np.where(valid, d, np.nan), cmap="turbo", vmin=lo, vmax=max(hi, lo + 1e-6))
            ax[1].set_title("depth (unit sphere)")
            fig.colorbar(im, ax=ax[1], fraction=0.046)
            im2 = ax[2].imshow(c, cmap="gray", vmin=0, vmax=1)
            ax[2].set_title(f"confidence (>=0.5: {(c[valid] >= 0.5).mean() if valid.any() else 0:.0%})")
            fig.colorbar(im2, ax=ax[2], fraction=0.046)
            for a in ax:
                a.axis("off")
            fig.tight_layout()
            name = f"depth_{v.id}.png"
            fig.savefig(folder / name)
            plt.close(fig)
            entries.append({"file": name, "title": f"Depth prior, view {v.id}",
                            "caption": "input | z-depth in the unit frame (turbo, 2-98th percentile; "
                                       "white = unknown) | confidence"})
    idx = {"schema": "figures", "figures": entries}
    write_json(folder / "index.json", idx)
    return idx
