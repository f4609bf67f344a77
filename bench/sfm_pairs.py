"""Are the correspondences there at all? ``python -m bench.sfm_pairs OBJ [OBJ ...] [--views 20] [--resolution 256]``

Renders a built-in object (by default 20 views over the whole sphere at 256 px: issue 18's target
layout), extracts and matches SIFT with the sfm cascade's ``tuned`` options (first octave upsampled
4x, domain-size pooling, affine shape, guided matching, 1.5 px verification; exhaustive pairs), and
checks every stored match against the renderer's exact cameras: a match is *confirmed* when its
Sampson distance under the GT essential matrix is below 1.5 px. Prints one JSON line per object:
the pairs with >= 15 confirmed matches (a connected model of n views needs at least n - 1 such
pairs, and incremental mapping needs them to chain), the pairs COLMAP verified (>= 15 inliers), and
how many of those verified pairs are mostly (>= 80 %) confirmed, i.e. carry the true geometry.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

MIN_MATCHES = 15          # COLMAP's default minimum of inliers for a verified pair
CONFIRM_PX = 1.5          # the tuned database's verification threshold on small images


def essential_from_cameras(cam_from_world_1: np.ndarray, cam_from_world_2: np.ndarray) -> np.ndarray:
    """E [3, 3] with x2^T E x1 = 0 for normalised points of camera 1 and 2 (4x4 world-to-camera)."""
    M = cam_from_world_2 @ np.linalg.inv(cam_from_world_1)
    t = M[:3, 3] / np.linalg.norm(M[:3, 3])
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ M[:3, :3]


def confirmed(xy1: np.ndarray, xy2: np.ndarray, K: np.ndarray, E: np.ndarray, tol_px: float = CONFIRM_PX) -> np.ndarray:
    """[M] bool: the pixel matches xy1 [M, 2] <-> xy2 [M, 2] (same K) that E confirms within tol_px."""
    from stages.sfm.colmap import _sampson_px
    Ki = np.linalg.inv(K)
    h1, h2 = np.c_[xy1, np.ones(len(xy1))] @ Ki.T, np.c_[xy2, np.ones(len(xy2))] @ Ki.T
    return _sampson_px(E, h1, h2, float(K[0, 0])) < tol_px


def pair_census(obj: str, views: int, resolution: int, seed: int = 1, sphere: bool = True) -> dict:
    import pycolmap

    from bench.sfm import synthetic_image_set
    from stages.common.io import ImageSet
    from stages.sfm import Params, _options
    from stages.sfm.cascade import STEPS, step_options
    from stages.sfm.colmap import CameraGroup, extract, match
    work = Path(tempfile.mkdtemp(prefix=f"sfm_pairs_{obj}_"))
    idx, gt = synthetic_image_set(work / "in", obj, views, resolution, seed, sphere=sphere)
    K = np.asarray(idx["images"][0]["K"], dtype=np.float64)
    names = sorted(p.name for p in (work / "in").glob("*.png"))
    first, plan = _options(Params(num_threads=2), ImageSet.read(work / "in"), "PINHOLE")   # the stage's own
    opts = step_options(STEPS["tuned"], first, plan.small_images)
    db = work / "database.db"
    extract(db, work / "in", [CameraGroup(tuple(names), K)], opts)
    match(db, opts)
    d = pycolmap.Database.open(str(db))
    ims = {im.image_id: im.name for im in d.read_all_images()}
    kp = {i: d.read_keypoints(i)[:, :2] for i in ims}
    good = verified = verified_true = 0
    for i in ims:
        for j in ims:
            if j <= i:
                continue
            E = essential_from_cameras(gt[Path(ims[i]).stem].cam_from_world, gt[Path(ims[j]).stem].cam_from_world)
            m = d.read_matches(i, j)
            if m is not None and len(m):
                good += int(confirmed(kp[i][m[:, 0]], kp[j][m[:, 1]], K, E).sum() >= MIN_MATCHES)
            inl = d.read_two_view_geometry(i, j).inlier_matches
            if inl is not None and len(inl) >= MIN_MATCHES:
                verified += 1
                verified_true += int(confirmed(kp[i][inl[:, 0]], kp[j][inl[:, 1]], K, E).mean() >= 0.8)
    return {"object": obj, "views": views, "resolution": resolution, "sphere": sphere, "pairs": len(ims) * (len(ims) - 1) // 2,
            "features_median": int(np.median([len(v) for v in kp.values()])),
            f"pairs_with_{MIN_MATCHES}_confirmed_matches": good, "pairs_needed_at_least": len(ims) - 1,
            "verified_pairs": verified, "verified_pairs_mostly_confirmed": verified_true}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("objects", nargs="+")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--band", action="store_true", help="the default elevation band instead of the whole sphere")
    a = ap.parse_args(argv)
    for obj in a.objects:
        print(json.dumps(pair_census(obj, a.views, a.resolution, sphere=not a.band)), flush=True)


if __name__ == "__main__":
    main()
