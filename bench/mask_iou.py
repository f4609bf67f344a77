"""Masks against the renderer's GT: ``python -m bench.mask_iou RUN_DIR [RUN_DIR ...]``

RUN_DIR is a synthetic scene's runs folder (ingest/gt with distractor_masks, masks/masks). Prints,
pooled over all views: the distractor IoU (the stage's ``*.distractors.png`` vs GT distractor
pixels), the share of GT distractor pixels caught (recall) and the object IoU (foreground >= 128 vs
GT object pixels not hidden by a distractor).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def mask_scores(run_dir: Path) -> dict:
    from stages.common.io import GtIndex, MaskSet, read_mask
    run_dir = Path(run_dir)
    gt_dir, m_dir = run_dir / "ingest" / "gt", run_dir / "masks" / "masks"
    gt = GtIndex.read(gt_dir)
    if not gt.distractor_masks:
        raise SystemExit(f"{gt_dir}/index.json: no distractor_masks (not a synthetic distractor scene)")
    found = MaskSet.read(m_dir)
    dist = found.files(distractors=True)
    c = dict(di=0, du=0, dgt=0, oi=0, ou=0)
    for i, fg_file in found.files().items():
        g_d = read_mask(gt.path(gt.distractor_masks[i])) > 127
        g_o = (read_mask(gt.path(gt.masks[i])) > 127) & ~g_d
        d = read_mask(dist[i]) > 127 if i in dist else np.zeros_like(g_d)
        fg = read_mask(fg_file) >= 128
        c["di"] += int((d & g_d).sum()); c["du"] += int((d | g_d).sum()); c["dgt"] += int(g_d.sum())
        c["oi"] += int((fg & g_o).sum()); c["ou"] += int((fg | g_o).sum())
    return {"views": len(found.masks), "distractor_iou": c["di"] / max(c["du"], 1),
            "distractor_recall": c["di"] / max(c["dgt"], 1), "object_iou": c["oi"] / max(c["ou"], 1)}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print(__doc__.strip().splitlines()[0])
        return 2
    for a in args:
        s = mask_scores(Path(a))
        print(f"{a}: {s['views']} views, distractor IoU {s['distractor_iou']:.3f} (recall {s['distractor_recall']:.3f}), "
              f"object IoU {s['object_iou']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
