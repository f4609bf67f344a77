"""The stage's core: read and normalise depth, train (or load) the AE, evaluate on held-out views,
write the model, features and figures. ``run(ctx, params)`` only unpacks into ``build``."""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Callable

import torch

from runner.context import StageInputError
from stages.common.io import read_index, write_json

from .data import read_depth_folder, view_scores
from .evaluate import evaluate
from .features import select_views, write_features
from .figures import write_figures
from .model import WaveletAE
from .train import TrainConfig, train

NORM_KEYS = ("resolution", "fill", "conf_min")


def load_pretrained(path: Path, device: str = "cpu") -> tuple[WaveletAE, dict]:
    """A wavelet_model folder (index.json + weights) or its model.pt -> (model in eval mode, config)."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    if not (folder / "index.json").is_file():
        raise StageInputError(f"wavelet_ae.pretrained: {path} is not a wavelet_model folder (no index.json); "
                              "point it at runs/<scene>/wavelet_ae/model or a copy of it")
    idx = read_index(folder)
    cfg = idx.get("config") or {}
    weights = folder / idx.get("weights", "model.pt")
    if "model" not in cfg or not weights.is_file():
        raise StageInputError(f"wavelet_ae.pretrained: {folder / 'index.json'} lacks config.model or its weights file")
    model = WaveletAE(**cfg["model"]).to(device)
    model.load_state_dict(torch.load(weights, map_location=device, weights_only=True))
    return model.eval(), cfg


def build(depth_dir: Path, images_dir: Path | None, model_dir: Path, features_dir: Path, figures_dir: Path,
          train_cfg: TrainConfig, norm: dict, holdout_every: int, select: str, select_k: int,
          select_ids: tuple[str, ...], figure_views: int, pretrain_dirs: list[Path] = (),
          pretrained: Path | None = None, ckpt_dir: Path | None = None, device: str = "cpu",
          log: Callable[[str], None] = print, progress: Callable = lambda it, desc: it) -> dict:
    """Everything the stage does; returns the held-out metrics."""
    if not (Path(depth_dir) / "index.json").is_file():
        raise StageInputError(f"{depth_dir}/index.json: depth_set index missing; rerun the depth stage")
    model, curve = None, []
    if pretrained is not None:
        model, pcfg = load_pretrained(pretrained, device)
        if any(pcfg.get(k) != norm[k] for k in NORM_KEYS):
            log(f"pretrained model was trained with {({k: pcfg.get(k) for k in NORM_KEYS})}; using its fill")
        norm = {**norm, "fill": pcfg.get("fill", norm["fill"])}
    views = read_depth_folder(depth_dir, norm["resolution"], norm["fill"], norm["conf_min"])
    ids = [v.id for v in views]
    held = [v for i, v in enumerate(views) if holdout_every > 0 and i % holdout_every == 0 and len(views) > 1]
    if pretrained is None:
        held_ids = {v.id for v in held}
        train_views = [v for v in views if v.id not in held_ids]
        extra = [w for d in pretrain_dirs for w in read_depth_folder(d, norm["resolution"], norm["fill"],
                                                                      norm["conf_min"], "wavelet_ae.pretrain_dirs")]
        log(f"training on {len(train_views)} scene views + {len(extra)} extra maps, {len(held)} held out")
        model, curve = train([v.depth for v in train_views + extra], train_cfg, ckpt_dir, device, log, progress)
    eval_views = held or views
    metrics = evaluate(model, eval_views, device)
    m = metrics["mean"]
    log(f"held-out ({len(eval_views)} views): AE PSNR {m['ae_valid_psnr']:.2f} dB, high-band rel err "
        f"{m['ae_valid_high_rel_err']:.3f} | bicubic 1/4: {m['bicubic_valid_psnr']:.2f} dB, "
        f"{m['bicubic_valid_high_rel_err']:.3f} | bicubic 1/2: {m['bicubic2_valid_psnr']:.2f} dB, "
        f"{m['bicubic2_valid_high_rel_err']:.3f}")
    scores = view_scores(views, images_dir)
    selected = select_views(ids, scores, select, select_k, select_ids)

    model_dir, features_dir = Path(model_dir), Path(features_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), model_dir / "model.pt")
    write_json(model_dir / "curve.json", curve)
    config = {"model": model.config(), **{k: norm[k] for k in NORM_KEYS}, "latent_channels": 4, "stride": 4,
              "train": asdict(train_cfg) if pretrained is None else None,
              "pretrained": str(pretrained) if pretrained is not None else None}
    write_json(model_dir / "index.json", {"schema": "wavelet_model", "weights": "model.pt", "config": config,
                                          "curve": "curve.json", "heldout": metrics})
    write_features(features_dir, model, views, scores, selected,
                   {"selection": {"mode": select, "k": select_k}, "normalisation": norm}, device)
    shown = sorted(views, key=lambda v: -scores[v.id])[:max(1, figure_views)]
    write_figures(figures_dir, model, shown, eval_views[:max(1, figure_views)], curve, device)
    return metrics
