"""bench.mask_iou on a two-view fake run with known overlaps."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bench.mask_iou import main, mask_scores
from stages.common.io import write_mask


def test_scores_pool_over_views(tmp_path, capsys):
    gt, m = tmp_path / "ingest/gt", tmp_path / "masks/masks"
    for d in (gt / "masks", gt / "distractor_masks", m):
        d.mkdir(parents=True, exist_ok=True)
    obj = np.zeros((10, 10), np.uint8); obj[:, :5] = 255          # GT object: left half (50 px)
    gd = np.zeros((10, 10), np.uint8); gd[:2, :] = 255            # GT distractor: top two rows (20 px)
    pd = np.zeros((10, 10), np.uint8); pd[:1, :] = 255            # predicted: top row only (10 px)
    fg = obj.copy(); fg[:2] = 0                                   # foreground = object minus distractor rows
    for i in ("a", "b"):
        write_mask(gt / "masks" / f"{i}.png", obj); write_mask(gt / "distractor_masks" / f"{i}.png", gd)
        write_mask(m / f"{i}.png", fg); write_mask(m / f"{i}.distractors.png", pd)
    (gt / "index.json").write_text(json.dumps({"masks": [{"id": i, "file": f"masks/{i}.png"} for i in "ab"],
                                               "distractor_masks": [{"id": i, "file": f"distractor_masks/{i}.png"} for i in "ab"]}))
    (m / "index.json").write_text(json.dumps({"masks": [{"id": i, "file": f"{i}.png"} for i in "ab"],
                                              "distractors": [{"id": i, "file": f"{i}.distractors.png"} for i in "ab"]}))
    s = mask_scores(tmp_path)
    assert s["views"] == 2 and s["distractor_iou"] == pytest.approx(0.5) and s["distractor_recall"] == pytest.approx(0.5)
    assert s["object_iou"] == pytest.approx(1.0)                  # GT object minus GT distractor == fg
    assert main([str(tmp_path)]) == 0 and "distractor IoU 0.500" in capsys.readouterr().out
    (gt / "index.json").write_text(json.dumps({"masks": []}))
    with pytest.raises(SystemExit, match="no distractor_masks"):
        mask_scores(tmp_path)
