"""The TSDF peer with our mesh stage's mask vote: ``python -m bench.peer_cull RUNS_ROOT SCENE [SCENE ...]``

RUNS_ROOT is a checkout's ``runs`` folder after a quality run. The mesh stage drops the faces that
the masks of 15 % of the views see as background (``mesh.cull_masks``); the TSDF peer's mesh does
not get that cull. This scores the peer's mesh (``_bench/peer/SCENE/tsdf/mesh``) after the same cull,
with the mesh stage's default Params, so a reader can see what the cull alone is worth. Prints one
line per scene; writes under /tmp/peer_cull/SCENE/.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def cull_peer(runs: Path, scene: str, out_root: Path = Path("/tmp/peer_cull")) -> dict:
    from bench.tsdf import write_unit_mesh
    from stages.common.cameras import cam_from_unit, read_camera_set
    from stages.common.io import read_ply
    from stages.evaluate import evaluate
    from stages.evaluate.align import transform
    from stages.mesh import Params, mask_cull
    run = next((d for d in (runs / "_bench" / "runs" / scene, runs / scene) if (d / "masks" / "masks").exists()), None)
    if run is None:
        raise SystemExit(f"{runs}: no run of {scene} with masks (run the quality section first)")
    p = Params()
    cams, wfu, _ = read_camera_set(run / "sfm" / "cameras")
    v, f, _ = read_ply(runs / "_bench" / "peer" / scene / "tsdf" / "mesh" / "mesh.ply")       # world frame
    cu = [(c.id, c.K, cam_from_unit(c.cam_from_world, wfu), c.width, c.height) for c in cams]
    vc, fc, dropped, votes = mask_cull(transform(v, np.linalg.inv(wfu)), np.asarray(f, np.int64), cu,
                                       run / "masks" / "masks", p)
    out = out_root / scene
    write_unit_mesh(vc, fc, wfu, out / "mesh", p.min_component_diameter)
    m = evaluate(run / "ingest" / "gt", out / "metrics", out / "figures", mesh=out / "mesh",
                 cameras=run / "sfm" / "cameras", masks=run / "masks" / "masks")
    return {"scene": scene, "votes": votes, "dropped_share": dropped / max(len(f), 1), "chamfer_rel": m["chamfer_rel"],
            "f1_0.5pct": m["fscore"]["0.005"]["f1"], "f1_1pct": m["fscore"]["0.01"]["f1"]}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        print(__doc__.splitlines()[0])
        return 2
    for s in args[1:]:
        r = cull_peer(Path(args[0]), s)
        print(f"{s}: TSDF + mask vote ({r['votes']} views, {100 * r['dropped_share']:.1f} % of faces dropped): "
              f"chamfer {100 * r['chamfer_rel']:.3f} %, F1 @ 0.5 % {r['f1_0.5pct']:.3f}, F1 @ 1 % {r['f1_1pct']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
