"""Benchmark of the sfm stage on a real set against its reference cameras, and against bare pycolmap.

``python -m stages.sfm.bench fox_instant_ngp [--max-side N] [--bare] [--param key=value ...]`` builds an
ingest-like image_set from ../shared/data/<set>/images, runs the stage, aligns its cameras to the
reference (Sim(3), Umeyama on centres) and prints one JSON line: registered count, mean reprojection
error, median rotation / centre error, stage wall time, and with ``--bare`` the wall time of plain
pycolmap (extract + match + incremental map + undistort) on the same images and options.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

REFERENCE = {"fox_instant_ngp": "transforms.json", "strecha_fountain_p11": "cameras.json"}


def make_image_set(folder: Path, files: list[Path], max_side: int | None = None) -> dict:
    """An ingest-like image_set (8-bit RGB PNG, ids = file stems), longest side <= max_side."""
    import cv2
    from stages.common.camera_formats import id_from_name
    from stages.common.io import write_image_set
    ims = []
    for f in files:
        im = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
        if max_side and max(im.shape[:2]) > max_side:
            s = max_side / max(im.shape[:2])
            im = cv2.resize(im, (round(im.shape[1] * s), round(im.shape[0] * s)), interpolation=cv2.INTER_AREA)
        ims.append(im)
    return write_image_set(folder, [id_from_name(f.name) for f in files], ims)


def pose_errors(cams, gt: dict) -> dict:
    """Median rotation (deg) and centre error (absolute and / camera spread) after Sim(3) alignment."""
    from stages.common.align import robust_umeyama, rotation_error_deg
    ce = np.array([c.center for c in cams])
    cg = np.array([np.linalg.inv(gt[c.id].cam_from_world)[:3, 3] for c in cams])
    s, R, t, _ = robust_umeyama(ce, cg)
    rot = [rotation_error_deg(c.cam_from_world[:3, :3] @ R.T, gt[c.id].cam_from_world[:3, :3]) for c in cams]
    cen = np.linalg.norm(s * ce @ R.T + t - cg, axis=1)
    spread = float(np.linalg.norm(cg - cg.mean(0), axis=1).max())
    return {"median_rot_deg": float(np.median(rot)), "max_rot_deg": float(np.max(rot)),
            "median_centre_err": float(np.median(cen)), "median_centre_err_of_spread": float(np.median(cen) / spread)}


def bare_pycolmap(image_dir: Path, names: list[str], work: Path, p) -> float:
    """Wall seconds of plain pycolmap with the stage's options (one shared camera, no stage code)."""
    import pycolmap
    t = time.perf_counter()
    db = work / "bare.db"
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size, eo.sift.max_num_features, eo.num_threads = p.max_image_size, p.max_num_features, p.num_threads
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = "SIMPLE_RADIAL" if p.camera_model == "auto" else p.camera_model
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=ro, extraction_options=eo)
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = p.num_threads
    pycolmap.match_exhaustive(db, matching_options=mo)
    io = pycolmap.IncrementalPipelineOptions()
    io.random_seed, io.num_threads, io.ba_refine_principal_point = p.seed, p.num_threads, p.refine_principal_point
    (work / "bare_sparse").mkdir()
    models = pycolmap.incremental_mapping(db, image_dir, work / "bare_sparse", io)
    best = max(models.values(), key=lambda r: r.num_reg_images())
    (work / "bare_model").mkdir()
    best.write_binary(str(work / "bare_model"))
    pycolmap.undistort_images(work / "bare_undistorted", work / "bare_model", image_dir)
    return time.perf_counter() - t


def bench(name: str, max_side: int | None, bare: bool, overrides: dict, data_root: Path, bare_only: bool = False) -> dict:
    import stages.sfm as sfm
    from runner.context import StageContext
    from stages.common.camera_formats import load_cameras
    from stages.common.cameras import read_camera_set
    root = data_root / name
    files = sorted(p for p in (root / "images").iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    types = {f.name: f.type for f in fields(sfm.Params)}
    kw = {k: (v.lower() == "true" if types[k] in (bool, "bool") else type(getattr(sfm.Params(), k))(v))
          for k, v in overrides.items()}
    params = sfm.Params(**kw)
    with tempfile.TemporaryDirectory(prefix="sfm_bench_") as tmp:
        tmp = Path(tmp)
        idx = make_image_set(tmp / "in", files, max_side)
        if bare_only:
            return {"set": name, "params": kw, "bare_pycolmap_wall_s":
                    bare_pycolmap(tmp / "in", [e["file"] for e in idx["images"]], tmp, params)}
        ctx = StageContext.for_test(tmp, inputs={"images": tmp / "in", "scene": tmp}, outputs=["images", "cameras", "points", "figures"])
        t = time.perf_counter()
        sfm.run(ctx, params)
        wall = time.perf_counter() - t
        cams, _, cidx = read_camera_set(tmp / "out" / "cameras")
        gt = {c.id: c for c in load_cameras(root / REFERENCE[name])}
        out = {"set": name, "images": len(files), "image_size": [idx["images"][0]["width"], idx["images"][0]["height"]],
               "params": kw, "registered": len(cams), "unregistered": cidx["unregistered"],
               "mean_reprojection_error_px": cidx["stats"]["mean_reprojection_error_px"],
               "points": cidx["stats"]["points"], "bounds": cidx["bounds"], "stage_wall_s": wall,
               "step_s": {k: v for k, v in cidx["stats"].items() if k.endswith("_s")}, **pose_errors(cams, gt)}
        if bare:
            out["bare_pycolmap_wall_s"] = bare_pycolmap(tmp / "in", [e["file"] for e in idx["images"]], tmp, params)
            out["overhead"] = wall / out["bare_pycolmap_wall_s"] - 1
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("set", choices=sorted(REFERENCE))
    ap.add_argument("--max-side", type=int, default=None, help="downscale the photos first (ingest's max_size)")
    ap.add_argument("--bare", action="store_true", help="also time bare pycolmap on the same images/options")
    ap.add_argument("--bare-only", action="store_true", help="time only bare pycolmap")
    ap.add_argument("--param", action="append", default=[], help="sfm Params override key=value")
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[3] / "shared" / "data")
    a = ap.parse_args(argv)
    res = bench(a.set, a.max_side, a.bare, dict(kv.split("=", 1) for kv in a.param), a.data, a.bare_only)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
