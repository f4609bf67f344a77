"""The stage's core: read and normalise depth, train (or load) the AE, evaluate on held-out views,
write the model, features and figures. ``run(ctx, params)`` only resolves the folders for ``build``."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from runner.context import StageInputError
from stages.common.evaluation import heldout_views
from stages.common.io import FileIndex, write_json

from .data import read_depth_folder, view_scores
from .evaluate import evaluate
from .features import select_views, write_features
from .figures import write_figures
from .model import WaveletAE
from .params import Params
from .train import train

NORM_KEYS = ("resolution", "fill", "conf_min")


@dataclass(frozen=True)
class Folders:
    """The stage's folders: its inputs (depth_set, optional image_set), its three outputs, checkpoints."""
    depth: Path
    images: Path | None
    model: Path
    features: Path
    figures: Path
    checkpoints: Path | None = None


def load_pretrained(path: Path, device: str = "cpu") -> tuple[WaveletAE, dict]:
    """A wavelet_model folder (index.json + weights) or its model.pt -> (model in eval mode, config)."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    if not (folder / "index.json").is_file():
        raise StageInputError(f"wavelet_ae.pretrained: {path} is not a wavelet_model folder (no index.json); "
                              "point it at runs/<scene>/wavelet_ae/model or a copy of it")
    idx = FileIndex.read(folder, "wavelet_model", "weights")
    cfg = idx.fields.get("config") or {}
    if "model" not in cfg or not idx.path.is_file():
        raise StageInputError(f"wavelet_ae.pretrained: {folder / 'index.json'} lacks config.model or its weights file")
    model = WaveletAE(**cfg["model"]).to(device)
    model.load_state_dict(torch.load(idx.path, map_location=device, weights_only=True))
    return model.eval(), cfg


def build(params: Params, folders: Folders, pretrain_dirs: list[Path] = (), pretrained: Path | None = None,
          device: str = "cpu", log: Callable[[str], None] = print, progress: Callable = lambda it, desc: it) -> dict:
    """Everything the stage does; returns the held-out metrics."""
    if not (Path(folders.depth) / "index.json").is_file():
        raise StageInputError(f"{folders.depth}/index.json: depth_set index missing; rerun the depth stage")
    model, curve = None, []
    if pretrained is not None:
        model, pcfg = load_pretrained(pretrained, device)
        if any(pcfg.get(k) != getattr(params, k) for k in NORM_KEYS):
            log(f"pretrained model was trained with {({k: pcfg.get(k) for k in NORM_KEYS})}; using its fill")
        params = dataclasses.replace(params, fill=float(pcfg.get("fill", params.fill)))
    views = read_depth_folder(folders.depth, params)
    held = [views[i] for i in heldout_views(len(views), params.holdout_every)]
    if pretrained is None:
        held_ids = {v.id for v in held}
        train_views = [v for v in views if v.id not in held_ids]
        extra = [w for d in pretrain_dirs for w in read_depth_folder(d, params, "wavelet_ae.pretrain_dirs")]
        log(f"training on {len(train_views)} scene views + {len(extra)} extra maps, {len(held)} held out")
        model, curve = train([v.depth for v in train_views + extra], params, folders.checkpoints, device, log, progress)
    eval_views = held or views
    metrics = evaluate(model, eval_views, device)
    m = metrics["mean"]
    log(f"held-out ({len(eval_views)} views): AE PSNR {m['ae_valid_psnr']:.2f} dB, high-band rel err "
        f"{m['ae_valid_high_rel_err']:.3f} | bicubic 1/4: {m['bicubic_valid_psnr']:.2f} dB, "
        f"{m['bicubic_valid_high_rel_err']:.3f} | bicubic 1/2: {m['bicubic2_valid_psnr']:.2f} dB, "
        f"{m['bicubic2_valid_high_rel_err']:.3f}")
    scores = view_scores(views, folders.images)
    selected = select_views([v.id for v in views], scores, params.select, params.select_k, tuple(params.select_ids))
    write_model(folders.model, model, curve, params, pretrained, metrics)
    norm = {k: getattr(params, k) for k in NORM_KEYS}
    write_features(folders.features, model, views, scores, selected,
                   {"selection": {"mode": params.select, "k": params.select_k}, "normalisation": norm}, device)
    shown = sorted(views, key=lambda v: -scores[v.id])[:max(1, params.figure_views)]
    write_figures(folders.figures, model, shown, eval_views[:max(1, params.figure_views)], curve, device)
    return metrics


def write_model(folder: Path, model: WaveletAE, curve: list[dict], params: Params, pretrained: Path | None,
                metrics: dict) -> None:
    """The wavelet_model artifact: weights, loss curve, config (architecture, normalisation, training
    params or the pretrained source) and the held-out metrics."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), folder / "model.pt")
    write_json(folder / "curve.json", curve)
    config = {"model": model.config(), **{k: getattr(params, k) for k in NORM_KEYS}, "latent_channels": 4,
              "stride": 4, "train": dataclasses.asdict(params) if pretrained is None else None,
              "pretrained": str(pretrained) if pretrained is not None else None}
    write_json(folder / "index.json", {"schema": "wavelet_model", "weights": "model.pt", "config": config,
                                       "curve": "curve.json", "heldout": metrics})
