"""Figures for the report: the paper's Figure 4 (depth and its finest-scale Haar sub-bands),
Figure 9 (encoder feature maps), the training curve, and a held-out reconstruction check."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stages.common.io import write_json

from .evaluate import bicubic, reconstruct
from .features import encode_view, encoder_parts
from .haar import BANDS, dwt


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=80, metadata={"Software": None})
    _plt().close(fig)


def _sym(ax, a: np.ndarray, title: str) -> None:
    m = float(np.percentile(np.abs(a), 99)) or 1e-6
    ax.imshow(a, cmap="RdBu_r", vmin=-m, vmax=m)
    ax.set_title(title, fontsize=8)
    ax.axis("off")


def figure_subbands(path: Path, views: list) -> None:
    """Figure 4: per view, the normalised depth and LL, LH, HL, HH of its finest-scale DWT."""
    plt = _plt()
    fig, axes = plt.subplots(len(views), 5, figsize=(10, 2.1 * len(views)), squeeze=False)
    for row, v in zip(axes, views):
        bands = dwt(torch.from_numpy(v.depth)[None, None])[0].numpy()  # [4, h/2, w/2]
        row[0].imshow(v.depth, cmap="viridis"); row[0].set_title(f"depth {v.id}", fontsize=8); row[0].axis("off")
        row[1].imshow(bands[0], cmap="viridis"); row[1].set_title("LL", fontsize=8); row[1].axis("off")
        for j in range(1, 4):
            _sym(row[j + 1], bands[j], BANDS[j])
    fig.tight_layout()
    _save(fig, path)


def figure_features(path: Path, model, views: list, device: str = "cpu") -> None:
    """Figure 9: per view, the 4 channels of the largest encoder's output mu_1 = Phi_1(W1) and of
    the summed Z_wave."""
    plt = _plt()
    fig, axes = plt.subplots(len(views), 8, figsize=(14, 1.9 * len(views)), squeeze=False)
    for row, v in zip(axes, views):
        phi1 = encoder_parts(model, v.depth, device)[0]
        z = encode_view(model, v.depth, device)
        for c in range(4):
            _sym(row[c], phi1[c], f"{v.id} Phi_1 ch{c}")
            _sym(row[4 + c], z[c] - (z[c].mean() if c == 0 else 0), f"Z_wave ch{c}" + (" (-mean)" if c == 0 else ""))
    fig.tight_layout()
    _save(fig, path)


def figure_curve(path: Path, curve: list[dict]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    if curve:
        steps = [c["step"] for c in curve]
        for k in ("loss", "ll", "high", "kl"):
            if k in curve[0]:
                ax.plot(steps, [max(c[k], 1e-9) for c in curve], label=k)
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    ax.set_xlabel("step")
    ax.set_title("wavelet AE training loss", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def figure_reconstruction(path: Path, model, views: list, device: str = "cpu") -> None:
    """Held-out check: depth, AE reconstruction from Z_wave, bicubic from 1/4 scale, |errors|."""
    plt = _plt()
    fig, axes = plt.subplots(len(views), 5, figsize=(11, 2.2 * len(views)), squeeze=False)
    for row, v in zip(axes, views):
        ae, bc = reconstruct(model, v.depth, device), bicubic(v.depth)
        m = float(np.percentile(np.abs(bc - v.depth)[v.valid], 99)) if v.valid.any() else 1.0
        for ax, a, t in zip(row[:3], (v.depth, ae, bc), (f"depth {v.id}", "AE from Z_wave", "bicubic 1/4")):
            ax.imshow(a, cmap="viridis", vmin=-1, vmax=1); ax.set_title(t, fontsize=8); ax.axis("off")
        for ax, a, t in zip(row[3:], (ae, bc), ("|AE - depth|", "|bicubic - depth|")):
            ax.imshow(np.abs(a - v.depth) * v.valid, cmap="magma", vmin=0, vmax=m or 1e-6)
            ax.set_title(t, fontsize=8); ax.axis("off")
    fig.tight_layout()
    _save(fig, path)


def write_figures(folder: Path, model, views: list, heldout: list, curve: list[dict],
                  device: str = "cpu") -> dict:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figs = []
    figure_subbands(folder / "wavelet_subbands.png", views)
    figs.append({"file": "wavelet_subbands.png", "title": "Depth and its Haar sub-bands (paper Fig. 4)",
                 "caption": "Normalised depth and LL, LH, HL, HH of its single-level DWT at the finest scale."})
    figure_features(folder / "encoder_features.png", model, views, device)
    figs.append({"file": "encoder_features.png", "title": "Wavelet encoder feature maps (paper Fig. 9)",
                 "caption": "Output channels of the largest encoder Phi_1 and of the summed latent Z_wave."})
    if curve:
        figure_curve(folder / "loss_curve.png", curve)
        figs.append({"file": "loss_curve.png", "title": "Wavelet AE loss curve",
                     "caption": "Total loss and its LL (blurred L1), high-band (Charbonnier) and KL terms."})
    if heldout:
        figure_reconstruction(folder / "reconstruction.png", model, heldout, device)
        figs.append({"file": "reconstruction.png", "title": "Held-out depth reconstruction",
                     "caption": "AE decoded from Z_wave vs bicubic up-sampling of the 1/4-scale depth."})
    idx = {"schema": "figures", "figures": figs}
    write_json(folder / "index.json", idx)
    return idx
