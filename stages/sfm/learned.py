"""Learned features and matcher for the cascade's ``learned`` try: the user's ONNX files, never downloaded.

pycolmap's own ALIKED/LightGlue need a pycolmap built with ONNX support (the pinned wheel is not:
it aborts the process), so the two models run in onnxruntime and only their output goes into a
pycolmap database; pycolmap does the rest (geometric verification, mapping). The files follow the
LightGlue-ONNX export conventions:
- features (ALIKED, SuperPoint, DISK): input ``image`` [1, C, H, W] float32 in [0, 1] (C = 3: RGB,
  C = 1: grey); outputs keypoints [1, N, 2] (x, y pixels), scores [1, N], descriptors [1, N, D];
- matcher (LightGlue): inputs kpts0 [1, N0, 2], kpts1 [1, N1, 2] (normalised: (xy - size / 2) /
  (longest side / 2)), desc0 [1, N0, D], desc1 [1, N1, D]; outputs matches [K, 2] (indices into the
  two keypoint lists), scores [K].
Pairs: all of them with exhaustive matching, else those the base database's matching chose.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from stages.common.io import read_rgb
from stages.common.onnx_models import OnnxModel, load_model


@dataclass(frozen=True)
class LearnedModels:
    features: Path       # ONNX feature model (see the module docstring)
    matcher: Path        # ONNX matcher model
    min_score: float = 0.0  # matches scored below this are dropped


def load(models: LearnedModels, threads: int = 2) -> tuple[OnnxModel, OnnxModel]:
    """Both sessions, their inputs and outputs checked (one StageInputError line naming the param)."""
    feats = load_model(models.features, "sfm.features_onnx", (4,), (3, 2, 3), threads=threads)
    match = load_model(models.matcher, "sfm.matcher_onnx", (3, 3, 3, 3), (2, 1), threads=threads)
    return feats, match


def features(model: OnnxModel, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints [N, 2] pixels, descriptors [N, D] float32) of one RGB image."""
    x = rgb.astype(np.float32) / 255.0
    if model.inputs[0].shape[1] == 1:
        x = x @ np.array([0.299, 0.587, 0.114], np.float32)[:, None]
    kp, _, desc = model.run({model.inputs[0].name: np.ascontiguousarray(x.transpose(2, 0, 1)[None])})[:3]
    return np.asarray(kp, np.float32).reshape(-1, 2), np.asarray(desc, np.float32).reshape(len(kp[0]), -1)


def match(model: OnnxModel, a: tuple, b: tuple, size_a: tuple[int, int], size_b: tuple[int, int],
          min_score: float = 0.0) -> np.ndarray:
    """Matches [K, 2] (uint32 keypoint indices) between two images' (keypoints, descriptors)."""
    def norm(kp, size):
        w, h = size
        return ((kp - np.array([w / 2, h / 2], np.float32)) / (max(w, h) / 2))[None].astype(np.float32)
    names = [i.name for i in model.inputs]
    m, s = model.run(dict(zip(names, (norm(a[0], size_a), norm(b[0], size_b), a[1][None], b[1][None]))))[:2]
    m, s = np.asarray(m).reshape(-1, 2), np.asarray(s).reshape(-1)
    ok = (s >= min_score) & (m[:, 0] >= 0) & (m[:, 1] >= 0) & (m[:, 0] < len(a[0])) & (m[:, 1] < len(b[0]))
    return m[ok].astype(np.uint32)


def build_database(db: Path, image_dir: Path, names: Sequence[str], readers: Sequence[tuple],
                   models: LearnedModels, pairs: Sequence[tuple[str, str]] | None, threads: int = 2, seed: int = 0) -> int:
    """Images (one camera per ``readers`` group: (names, ImageReaderOptions)), learned keypoints and
    matches into ``db``, then pycolmap's geometric verification; returns the number of matched pairs.
    ``pairs``: image-name pairs to match (None: all); ``seed``: the verification's RANSAC seed."""
    fm, mm = load(models, threads)
    pycolmap.Database.open(db).close()  # import_images wants the tables in place
    for group, ro in readers:
        pycolmap.import_images(db, image_dir, pycolmap.CameraMode.SINGLE, list(group), ro)
    d = pycolmap.Database.open(db)
    try:
        ims = {im.name: im for im in d.read_all_images()}
        feats, sizes = {}, {}
        for n in names:
            rgb = read_rgb(image_dir / n)
            feats[n], sizes[n] = features(fm, rgb), (rgb.shape[1], rgb.shape[0])
            d.write_keypoints(ims[n].image_id, feats[n][0])
        todo = pairs if pairs is not None else [(a, b) for k, a in enumerate(names) for b in names[k + 1:]]
        for a, b in todo:
            m = match(mm, feats[a], feats[b], sizes[a], sizes[b], models.min_score)
            d.write_matches(ims[a].image_id, ims[b].image_id, m)
    finally:
        d.close()
    path = Path(db).with_name("learned_pairs.txt")
    path.write_text("".join(f"{a} {b}\n" for a, b in todo))
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = seed  # per pair, as in colmap._matching_options
    pycolmap.verify_matches(db, path, vo)
    return len(todo)
