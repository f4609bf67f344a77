"""How good is the sdf warm start's target on its own? ``python -m bench.warm_target RUN_DIR [--carve K ...]``

RUN_DIR is a scene's runs folder with GT (e.g. runs/demo). Fuses the TSDF the sdf stage's warm start
regresses to (``stages.sdf.warmstart.fuse_tsdf``, the stage's default Params), meshes its zero level
by marching cubes, cleans it as the bench's TSDF peer does, and scores it with the evaluate stage.
``--set KEY=VALUE``: sdf Params overrides for the fusion (e.g. tsdf_voxels=512).
``--carve K``: also score the target with every voxel that the masks' background rays of at least K
views pass set free (the sdf stage's ``tsdf_hull_views: K`` with ``tsdf_hull_erode_px: 0``). Writes
under /tmp/warm_target/<scene>/ and prints one line per variant.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def score_target(run_dir: Path, carve: list[int], out_root: Path, overrides: dict | None = None) -> list[dict]:
    from skimage.measure import marching_cubes

    from bench.tsdf import write_unit_mesh
    from stages.evaluate import evaluate
    from stages.sdf import Params
    from stages.sdf.rays import load_inputs
    from stages.sdf.warmstart import fuse_tsdf
    r, base = Path(run_dir), dict(overrides or {})
    p = Params(**base)
    data, wfu = load_inputs(r / "sfm" / "images", r / "sfm" / "cameras", r / "depth" / "depth", r / "masks" / "masks",
                            None, p.holdout_every)
    rows = []
    for k in [None, *carve]:          # --carve K: the sdf stage's own hull carve, K views, no erosion
        p = Params(**base) if k is None else Params(**{**base, "tsdf_hull_views": k, "tsdf_hull_erode_px": 0})
        vol, res = fuse_tsdf(data, p), p.tsdf_voxels
        v, f, _, _ = marching_cubes(vol.values.numpy(), 0.0)                    # [z, y, x] voxel index space
        v = v[:, ::-1] * (2.0 / res) - 1.0 + 1.0 / res                           # -> x, y, z unit frame
        out = out_root / r.name / ("target" if k is None else f"carve{k}")
        write_unit_mesh(v, f, wfu, out / "mesh")
        m = evaluate(r / "ingest" / "gt", out / "metrics", out / "figures", mesh=out / "mesh",
                     cameras=r / "sfm" / "cameras", masks=r / "masks" / "masks")
        rows.append({"variant": "target" if k is None else f"carve >= {k} views", "chamfer_rel": m["chamfer_rel"],
                     "accuracy_rel": m["accuracy_rel"], "completeness_rel": m["completeness_rel"],
                     "f1_0.5pct": m["fscore"]["0.005"]["f1"], "f1_1pct": m["fscore"]["0.01"]["f1"]})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.warm_target")
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--carve", type=int, nargs="*", default=[])
    ap.add_argument("--out", type=Path, default=Path("/tmp/warm_target"))
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="sdf Params for the fusion")
    a = ap.parse_args(argv)
    import yaml
    from runner.context import SpecError
    from runner.spec import Where, build, check_overrides
    from stages.sdf import Params
    given = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in a.set)}    # typed, checked as scene.yaml is
    try:
        overrides = {k: getattr(build(Params, check_overrides(Params, given, "sdf", Where("--set"))), k) for k in given}
    except SpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for row in score_target(a.run_dir, a.carve, a.out, overrides):
        print(f"{a.run_dir} {row['variant']}: chamfer {100 * row['chamfer_rel']:.3f} % (acc {100 * row['accuracy_rel']:.3f}, "
              f"comp {100 * row['completeness_rel']:.3f}), F1 @ 0.5 % {row['f1_0.5pct']:.3f}, F1 @ 1 % {row['f1_1pct']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
