"""Frozen-encoder features Z_wave per view, view selection, and the wavelet_features artifact.

Z_wave of a view is mu of the encoder on the whole normalised finest-scale map: [4, h1/4, w1/4]
float32, covering the whole image (feature pixel centres at ((u + .5) W / w - .5, (v + .5) H / h - .5)
in image pixels). Features are written for every view; ``selected`` names the views the sdf stage
should project: all of them, a given list, or the ``k`` best by the close-up score of data.py.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from runner.context import StageInputError
from stages.common.io import write_json

from .model import LATENT, WaveletAE


@torch.no_grad()
def encode_view(model: WaveletAE, depth: np.ndarray, device: str = "cpu") -> np.ndarray:
    """depth [h1, w1] normalised -> Z_wave [4, h1/4, w1/4] float32."""
    x = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None, None].to(device)
    return model.encode(x)[0][0].float().cpu().numpy()


@torch.no_grad()
def encoder_parts(model: WaveletAE, depth: np.ndarray, device: str = "cpu") -> list[np.ndarray]:
    """The three mu_k = Phi_k(W_k)[:4] maps of one view, each [4, h1/4, w1/4] (for Figure 9)."""
    x = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None, None].to(device)
    return [p[0, :LATENT].cpu().numpy() for p in model.encode_parts(x)]


def select_views(ids: list[str], scores: dict[str, float], mode: str, k: int,
                 wanted: tuple[str, ...]) -> list[str]:
    """'all' -> ids; 'ids' -> ``wanted`` (each must exist); 'top_k' -> the k best scores (ties by
    id order), returned in the original id order."""
    if mode == "all":
        return list(ids)
    if mode == "ids":
        missing = [i for i in wanted if i not in ids]
        if not wanted or missing:
            raise StageInputError(f"wavelet_ae.select_ids: {missing or 'empty list'} not among the depth "
                                  f"views ({len(ids)} views, e.g. {ids[:3]}); list existing ids")
        return [i for i in ids if i in set(wanted)]
    if mode == "top_k":
        if k < 1:
            raise StageInputError(f"wavelet_ae.select_k: must be >= 1, got {k}")
        order = sorted(range(len(ids)), key=lambda j: (-scores[ids[j]], j))[:k]
        return [ids[j] for j in sorted(order)]
    raise StageInputError(f"wavelet_ae.select: unknown mode {mode!r}; use all, ids or top_k")


def write_features(folder: Path, model: WaveletAE, views: list, scores: dict[str, float],
                   selected: list[str], extra: dict, device: str = "cpu") -> dict:
    """Write <id>.npy (Z_wave) and <id>_s1..3.npy (the per-scale maps mu_k, finest first, for the
    single_scale_wavelet ablation) for every view plus index.json; returns the index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for v in views:
        z = encode_view(model, v.depth, device).astype(np.float32)
        np.save(folder / f"{v.id}.npy", z, allow_pickle=False)
        scales = []
        for k, part in enumerate(encoder_parts(model, v.depth, device), 1):
            np.save(folder / f"{v.id}_s{k}.npy", part.astype(np.float32), allow_pickle=False)
            scales.append({"file": f"{v.id}_s{k}.npy", "scale": k})
        entries.append({"id": v.id, "file": f"{v.id}.npy", "shape": list(z.shape), "scales": scales,
                        "image_width": v.width, "image_height": v.height,
                        "map_width": int(v.depth.shape[1]), "map_height": int(v.depth.shape[0]),
                        "depth_lo": v.lo, "depth_hi": v.hi, "score": scores.get(v.id, 0.0)})
    idx = {"schema": "wavelet_features", "channels": LATENT, "features": entries, "selected": selected,
           "stride": 4, **extra}
    write_json(folder / "index.json", idx)
    return idx
