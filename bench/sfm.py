"""Benchmark of the sfm stage against reference cameras, and its wall time against bare pycolmap.

``python -m bench.sfm SET [--max-side N] [--bare] [--repeat R] [--param key=value ...]``, SET one of
``fox_instant_ngp``, ``strecha_fountain_p11`` (real photos from $BENCH_DATA, default ../shared/data)
or ``demo`` (the built-in vase, 40 views at 256 px, rendered with its exact cameras). It builds an
ingest-like image_set, runs the stage, aligns its cameras to the reference (the evaluate stage's Sim(3) on centres) and
prints one JSON line: registered count, the cascade's tries, mean reprojection error, median
rotation / centre error, stage wall and CPU time, and with ``--bare`` those of plain pycolmap
(extract + match + incremental map + undistort, each step timed) on the same images and options.
``--repeat R`` runs stage and bare R times each in the order stage, bare, bare, stage, ... and
reports the ratios of the median times. The machine is shared, so wall times are noisy; the process CPU seconds (all threads) of each
run are much less so, and ``cpu_vs_bare`` is their ratio.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

from bench.run import DATA

REFERENCE = {"fox_instant_ngp": "transforms.json", "strecha_fountain_p11": "cameras.json", "demo": None}


def make_image_set(folder: Path, files: list[Path], max_side: int | None = None, ids: list[str] | None = None) -> dict:
    """An ingest-like image_set (8-bit RGB PNG, ids = file stems, made unique when names repeat),
    longest side <= max_side."""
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
    ids = ids or [id_from_name(f.name) + (f"_{k}" if len({p.name for p in files}) < len(files) else "")
                  for k, f in enumerate(files)]
    return write_image_set(folder, ids, ims)


def synthetic_image_set(folder: Path, obj: str = "vase", views: int = 40, resolution: int = 256, seed: int = 0,
                        **kw) -> tuple[dict, dict]:
    """(image_set index with the renderer's K per image, GT cameras by id) of a built-in object."""
    from stages.common.cameras import Camera
    from stages.common.io import write_image_set, write_json
    from stages.ingest.synthetic import render_synthetic
    sc = render_synthetic(obj, views=views, resolution=resolution, seed=seed, **kw)
    idx = write_image_set(folder, sc.ids, list(sc.images))
    idx["images"] = [dict(e, K=sc.K.tolist()) for e in idx["images"]]
    write_json(folder / "index.json", idx)
    return idx, {i: Camera(i, resolution, resolution, sc.K, M) for i, M in zip(sc.ids, sc.cam_from_world)}


def pose_summary(cams, gt: dict) -> dict:
    """Rotation errors (deg) after the evaluate stage's Sim(3) alignment on centres: median, max and how
    many images lie within 5 deg of their reference; median centre error / camera spread."""
    from stages.evaluate.poses import camera_alignment, match_cameras, pose_errors
    pairs = match_cameras(cams, list(gt.values()))
    e = pose_errors(pairs, camera_alignment(pairs)[0], radius=1.0)
    return {"median_rot_deg": e["rot_deg_median"], "max_rot_deg": e["rot_deg_max"],
            "within_5deg": int(sum(v["rot_deg"] <= 5.0 for v in e["views"])),
            "median_centre_err_of_spread": e["center_err_spread_median"]}


class Clock:
    """Wall and process CPU seconds (all threads) since it started."""

    def __init__(self) -> None:
        self.wall0, self.cpu0 = time.perf_counter(), time.process_time()

    def wall(self) -> float:
        return time.perf_counter() - self.wall0

    def cpu(self) -> float:
        return time.process_time() - self.cpu0


def bare_pycolmap(image_dir: Path, names: list[str], work: Path, p, K: np.ndarray | None = None) -> dict:
    """Plain pycolmap with the stage's SIFT options (size, features, DoG threshold; one shared camera:
    PINHOLE fixed to ``K`` when given, as the stage does for known intrinsics; no stage code): extract,
    exhaustive matching, incremental mapping, undistortion. Returns wall_s, cpu_s, the wall seconds
    of each step and the registered count."""
    import cv2
    import pycolmap
    work.mkdir(parents=True, exist_ok=True)
    clock = Clock()
    t = clock.wall0
    steps = {}
    db = work / "bare.db"
    small = min(max(cv2.imread(str(image_dir / names[0])).shape[:2]), p.max_image_size) <= 640
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size, eo.sift.max_num_features, eo.num_threads = p.max_image_size, p.max_num_features, p.num_threads
    eo.sift.peak_threshold = p.peak_threshold or (0.002 if small else 0.02 / 3)
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = "SIMPLE_RADIAL" if p.camera_model == "auto" else p.camera_model
    if K is not None:
        ro.camera_model, ro.camera_params = "PINHOLE", ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=ro, extraction_options=eo)
    steps["extract_s"] = time.perf_counter() - t
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = p.num_threads
    pycolmap.match_exhaustive(db, matching_options=mo)
    steps["match_s"] = time.perf_counter() - t - sum(steps.values())
    io = pycolmap.IncrementalPipelineOptions()
    io.random_seed, io.num_threads, io.ba_refine_principal_point = p.seed, p.num_threads, p.refine_principal_point
    if K is not None:
        io.constant_cameras = io.mapper.constant_cameras = {1}
    (work / "bare_sparse").mkdir()
    models = pycolmap.incremental_mapping(db, image_dir, work / "bare_sparse", io)
    best = max(models.values(), key=lambda r: r.num_reg_images())
    (work / "bare_model").mkdir()
    best.write_binary(str(work / "bare_model"))
    steps["map_s"] = time.perf_counter() - t - sum(steps.values())
    pycolmap.undistort_images(work / "bare_undistorted", work / "bare_model", image_dir)
    steps["undistort_s"] = time.perf_counter() - t - sum(steps.values())
    return {"wall_s": clock.wall(), "cpu_s": clock.cpu(), **steps, "registered": best.num_reg_images()}


def _params(overrides: dict):
    import stages.sfm as sfm
    types = {f.name: f.type for f in fields(sfm.Params)}
    kw = {}
    for k, v in overrides.items():
        d = getattr(sfm.Params(), k)
        kw[k] = (v.lower() == "true" if types[k] in (bool, "bool") else tuple(v.split(",")) if isinstance(d, tuple)
                 else type(d)(v))
    return sfm.Params(**kw), kw


def run_stage(tmp: Path, images: Path, params) -> tuple[float, float, list, dict]:
    """(wall seconds, process CPU seconds, cameras, camera_set index + the stage's timings.json as "timings")."""
    import stages.sfm as sfm
    from runner.context import StageContext
    from stages.common.cameras import read_camera_set
    ctx = StageContext.for_test(tmp, inputs={"images": images, "scene": tmp}, outputs=["images", "cameras", "points", "figures"])
    clock = Clock()
    sfm.run(ctx, params)
    wall, cpu = clock.wall(), clock.cpu()
    cams, _, cidx = read_camera_set(tmp / "out" / "cameras")
    cidx["timings"] = json.loads((tmp / "out" / "timings.json").read_text())  # the stage's timings.json
    return wall, cpu, cams, cidx


def bench(name: str, max_side: int | None, bare: bool, overrides: dict, data_root: Path = DATA,
          bare_only: bool = False, repeat: int = 1) -> dict:
    from stages.common.camera_formats import load_cameras
    params, kw = _params(overrides)
    with tempfile.TemporaryDirectory(prefix="sfm_bench_") as tmp:
        tmp = Path(tmp)
        if REFERENCE[name] is None:
            idx, gt = synthetic_image_set(tmp / "in")
            K = np.asarray(idx["images"][0]["K"])
        else:
            root = data_root / name
            files = sorted(p for p in (root / "images").iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
            idx, K = make_image_set(tmp / "in", files, max_side), None
            gt = {c.id: c for c in load_cameras(root / REFERENCE[name])}
        names = [e["file"] for e in idx["images"]]
        if bare_only:
            return {"set": name, "params": kw, "bare": [bare_pycolmap(tmp / "in", names, tmp / "b0", params, K)]}
        walls, cpus, bares = [], [], []
        for r in range(repeat):  # stage, bare, bare, stage, ...: a load that drifts hits both alike
            if bare and r % 2:
                bares.append(bare_pycolmap(tmp / "in", names, tmp / f"b{r}", params, K))
            wall, cpu, cams, cidx = run_stage(tmp / f"s{r}", tmp / "in", params)
            walls.append(wall)
            cpus.append(cpu)
            if bare and not r % 2:
                bares.append(bare_pycolmap(tmp / "in", names, tmp / f"b{r}", params, K))
        st = cidx["stats"]
        out = {"set": name, "images": len(names), "image_size": [idx["images"][0]["width"], idx["images"][0]["height"]],
               "params": kw, "registered": len(cams), "unregistered": cidx["unregistered"],
               "tries": [(a["step"], a["registered"], cidx["timings"]["tries_s"][a["step"]]) for a in st["attempts"]],
               "mean_reprojection_error_px": st["mean_reprojection_error_px"], "points": st["points"],
               "bounds": cidx["bounds"], "stage_wall_s": walls, "stage_cpu_s": cpus,
               "step_s": {k: v for k, v in cidx["timings"].items() if k.endswith("_s") and k != "tries_s"},
               **pose_summary(cams, gt)}
        if bare:
            out["bare_pycolmap"] = bares
            out["time_vs_bare"] = statistics.median(walls) / statistics.median(b["wall_s"] for b in bares)
            out["cpu_vs_bare"] = statistics.median(cpus) / statistics.median(b["cpu_s"] for b in bares)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("set", choices=sorted(REFERENCE))
    ap.add_argument("--max-side", type=int, default=None, help="downscale the photos first (ingest's max_size)")
    ap.add_argument("--bare", action="store_true", help="also time bare pycolmap on the same images/options")
    ap.add_argument("--bare-only", action="store_true", help="time only bare pycolmap")
    ap.add_argument("--repeat", type=int, default=1, help="stage and bare runs each, alternating")
    ap.add_argument("--param", action="append", default=[], help="sfm Params override key=value")
    ap.add_argument("--data", type=Path, default=DATA)
    a = ap.parse_args(argv)
    res = bench(a.set, a.max_side, a.bare, dict(kv.split("=", 1) for kv in a.param), a.data, a.bare_only, a.repeat)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
