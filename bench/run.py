"""``python -m bench.run --suite quick|full [--only SECTION ...] [--scenes a,b]``: the figures we stand behind.

Sections: quality, ablation, peer, crosscheck, real, scale (see bench/README.md). Writes
``bench/results/<YYYY-MM-DD>.json`` (merged with an existing file of the same day, section by
section) and prints markdown tables. Variant scenes (ablations, the gt depth backend, scale
points, real photos, the ``rendered`` scenes of suites.yaml) live in
``runs/_bench/scenes/<name>/scene.yaml`` and run in ``runs/_bench/runs/<name>/``; variants that
differ from their base only in params adopt the base's published folders of every stage those
params leave untouched (``Pipeline.unaffected``, ``RunsFolder.adopt``: the DAG and the cache layout are the
runner's; the copies keep their mtimes, so they count as cached: checked and recorded per variant).
"""
from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import math
import os
import platform
import shutil
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
SECTIONS = ("quality", "ablation", "peer", "crosscheck", "masks", "real", "scale")
DATA = Path(os.environ.get("BENCH_DATA", REPO.parent / "shared" / "data"))
FITTED = "sdf"                 # the stage whose fit the bench measures; variants rerun from here
CHAMFER_RATIO_TARGET = 0.7     # issue 15: our chamfer_rel <= 0.7 x TSDF's on every quality scene
F1_GAIN_TARGET = 0.10          # issue 15: our F1 @ 0.5 % >= TSDF's + 0.10


# -- paths and scenes --------------------------------------------------------------------------
class Ctx:
    def __init__(self, repo: Path = REPO, runs_root: Path | None = None, scenes_root: Path | None = None,
                 echo=print, rendered: dict | None = None, data: Path | None = None):
        self.repo = Path(repo)
        self.rendered = dict(rendered or {})     # suites.yaml ``rendered``: bench-only renderer scenes
        self.data = Path(data) if data else DATA
        self.runs_root = Path(runs_root or os.environ.get("RUNNER_RUNS_DIR") or self.repo / "runs")
        self.scenes_root = Path(scenes_root) if scenes_root else (
            Path(os.environ["RUNNER_SCENES_DIR"]) if os.environ.get("RUNNER_SCENES_DIR") else None)
        self.bench_scenes = self.runs_root / "_bench" / "scenes"
        self.bench_runs = self.runs_root / "_bench" / "runs"
        self.echo = echo

    def scene_run(self, name: str, bench: bool = False):
        from runner.engine import SceneRun
        if bench:
            return SceneRun(self.repo, name, runs_root=self.bench_runs, scenes_root=self.bench_scenes)
        return SceneRun(self.repo, name, runs_root=self.runs_root, scenes_root=self.scenes_root)


def _merge(a: dict, b: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in a.items()}
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


def make_variant(ctx: Ctx, base: str, vname: str, params: dict | None = None, cfg_over: dict | None = None,
                 base_bench: bool = False) -> dict:
    """Write runs/_bench/scenes/<vname>/scene.yaml = base scene's keys + params (+ cfg_over) and
    adopt the base's published stages that ``params`` leave untouched (none with ``cfg_over``).
    Returns what was copied and whether the runner sees the copies as cached."""
    from runner.spec import load_scene
    base_sr = ctx.scene_run(base, bench=base_bench)
    bscene = base_sr.scene
    cfg = {k: v for k, v in bscene.config.items()}
    cfg["params"] = _merge(cfg.get("params") or {}, params or {})
    if not cfg["params"]:
        cfg.pop("params")
    if cfg_over:
        cfg.update(cfg_over)
    vdir = ctx.bench_scenes / vname
    vdir.mkdir(parents=True, exist_ok=True)
    if bscene.dir.is_dir() and bscene.dir.resolve() != vdir.resolve():   # real-photo bases: same files
        for p in bscene.dir.iterdir():
            if p.name == "scene.yaml":
                continue
            dst = vdir / p.name
            if not dst.exists():
                (shutil.copytree if p.is_dir() else shutil.copy2)(p, dst)
    (vdir / "scene.yaml").write_text(f"# bench variant of {base} (written by bench/run.py)\n" +
                                     yaml.safe_dump(cfg, sort_keys=False))
    load_scene(ctx.repo, vname, ctx.bench_scenes)          # validates keys
    sr = ctx.scene_run(vname, bench=True)
    copied = []
    if not cfg_over:                                       # a changed scene config reruns everything
        copied = [s for s in sr.pipe.unaffected(params or {}) if sr.folder.adopt(base_sr.folder, s)]
    states = {r.stage: r.state for r in sr.states()}
    ok = all(states.get(s) == "done" for s in copied)
    base_states = {r.stage: r.state for r in base_sr.states()} if copied else {}
    base_stale = [s for s in copied if base_states.get(s) != "done"]
    same = all(states.get(s) == base_states.get(s) for s in copied)
    keys_match = True                    # the variant computes the base's cache key for every copied stage
    for s in copied:
        kv, kb = sr.keys.key_parts(s)[0], base_sr.keys.key_parts(s)[0]
        keys_match &= kv is not None and kb is not None and kv.key == kb.key
    if copied and not ok:
        why = (f"the base itself is not up to date there ({ {s: base_states.get(s) for s in base_stale} }; "
               f"run the base first)" if base_stale and same else "the copy is not recognised")
        ctx.echo(f"warning: {vname}: copied {copied} from {base} but the runner does not see them as cached: "
                 f"{ {s: states.get(s) for s in copied} }: {why}")
    return {"name": vname, "base": base, "params": params or {}, "copied": copied, "upstream_cached": ok,
            "same_state_as_base": same, "keys_match_base": keys_match, "base_not_done": base_stale, "states_before": states}


def run_pipeline(ctx: Ctx, name: str, bench: bool = False, until: str | list[str] | None = None,
                 before: str | None = None) -> dict:
    """Run every stale stage of a scene (under its lock), or only ``until`` (a stage or several) and
    their upstream, or only what ``before`` depends on; returns states and wall time."""
    from runner.cli import run_scene_local
    from runner.context import RunError
    from runner.files import scene_lock
    sr = ctx.scene_run(name, bench=bench)
    if isinstance(until, str):
        until = [until]
    stages = sr.pipe.upstream(before) if before else sr.select(until=until or None)
    until = until or before
    sr.validate(stages)
    sr.folder.root.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    if until:      # only upstream wanted: when it is all done, no lock is needed (another run may hold it)
        st = {r.stage: r.state for r in sr.states()}
        if all(st.get(s) in ("done", "not_implemented") for s in stages):
            return {"states": {s: "cached" for s in stages}, "wall_s": round(time.monotonic() - t0, 2), "failed": {}}
    deadline = time.monotonic() + float(os.environ.get("BENCH_LOCK_WAIT", 1800))
    with contextlib.ExitStack() as lock:
        while True:    # the machine is shared: wait for another run of the same scene to finish
            try:
                lock.enter_context(scene_lock(sr.folder.root / ".lock", name))
                break
            except RunError as e:
                if time.monotonic() > deadline:
                    raise
                ctx.echo(f"waiting: {e}")
                time.sleep(15)
        results = run_scene_local(sr, stages, set())
    wall = time.monotonic() - t0
    return {"states": {r.stage: r.state for r in results}, "wall_s": round(wall, 2),
            "failed": {r.stage: r.message for r in results if r.state == "failed"}}


def collect(ctx: Ctx, name: str, bench: bool = False) -> dict:
    """Metrics (metrics.json) and per-stage time / peak memory (receipts) of a scene's runs."""
    sr = ctx.scene_run(name, bench=bench)
    stages = {}
    for s in sr.pipe.order:              # DAG order: the tables keep it
        rec = sr.folder.receipt(s)
        if rec:
            stages[s] = {"duration_s": rec.get("duration_s"), "peak_mem_mb": rec.get("peak_mem_mb")}
    out: dict[str, Any] = {"scene": name, "stages": stages}
    mpath = sr.folder.output_dir("evaluate", "metrics") / "metrics.json"
    if mpath.is_file():
        out.update(summarize_metrics(json.loads(mpath.read_text())))
    cidx = sr.folder.output_dir("sfm", "cameras") / "index.json"
    if cidx.is_file():
        ci = json.loads(cidx.read_text())
        st = ci.get("stats") or {}
        out["sfm"] = {"source": ci.get("source"), "registered": st.get("registered", len(ci.get("cameras", []))),
                      "images": st.get("images"), "unregistered": len(ci.get("unregistered") or []),
                      "mean_reprojection_error_px": st.get("mean_reprojection_error_px"),
                      "points": st.get("points"), "bound_radius": (ci.get("bounds") or {}).get("radius")}
    out["total_stage_s"] = round(sum((v.get("duration_s") or 0) for v in stages.values()), 1)
    sidx = sr.folder.output_dir("sdf", "model") / "index.json"
    if sidx.is_file():
        tpath = sr.folder.stage_dir("sdf") / "timings.json"      # how fast it ran: beside the receipt
        thr = json.loads(tpath.read_text()) if tpath.is_file() else {}
        out["sdf_samples_per_s"] = thr.get("samples_per_s_fwd_bwd")
        out["sdf_iterations_per_s"] = thr.get("iterations_per_s")
        out["sdf_iterations"] = sr.keys.params("sdf").get("iterations") if sr.available("sdf") else None
    midx = sr.folder.output_dir("mesh", "mesh") / "index.json"
    if midx.is_file():
        mi = json.loads(midx.read_text())
        out["mesh_stats"] = {k: mi[k] for k in ("vertices", "faces", "stats") if k in mi}
    return out


def summarize_metrics(m: dict) -> dict:
    fs = m.get("fscore") or {}
    pose = m.get("pose") or {}
    depth = m.get("depth") or {}
    return {"has_gt": m.get("has_gt"), "chamfer": m.get("chamfer"), "chamfer_rel": m.get("chamfer_rel"),
            "f1_0.5pct": (fs.get("0.005") or {}).get("f1"), "f1_1pct": (fs.get("0.01") or {}).get("f1"),
            "rot_deg_mean": pose.get("rot_deg_mean"), "center_err_rel_mean": pose.get("center_err_rel_mean"),
            "depth_absrel_median": depth.get("absrel_median"), "psnr": m.get("psnr")}


# -- sections ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VersusTSDF:
    """Our mesh against TSDF fusion of the same depth maps (bench/tsdf.py as it stands: voxel 2/256
    of the unit sphere, 4-voxel truncation, confidence >= 0.5), same evaluator and culling."""
    chamfer_ratio: float | None     # our chamfer_rel / TSDF's (target <= CHAMFER_RATIO_TARGET)
    f1_gain: float | None           # our F1 @ 0.5 % - TSDF's (target >= F1_GAIN_TARGET)
    verdict: str                    # "pass", "FAIL (chamfer, F1)", or what was not measured

    @classmethod
    def of(cls, ours: dict, tsdf: dict) -> "VersusTSDF":
        """From two summarize_metrics rows (keys chamfer_rel and f1_0.5pct)."""
        if tsdf.get("chamfer_rel") is None:
            return cls(None, None, "no TSDF")
        if ours.get("chamfer_rel") is None:
            return cls(None, None, "no SDF mesh")
        ratio = ours["chamfer_rel"] / tsdf["chamfer_rel"] if tsdf["chamfer_rel"] > 0 else math.inf
        gain = ours["f1_0.5pct"] - tsdf["f1_0.5pct"]
        failed = [what for what, ok in (("chamfer", ratio <= CHAMFER_RATIO_TARGET), ("F1", gain >= F1_GAIN_TARGET))
                  if not ok]
        return cls(ratio, gain, "pass" if not failed else f"FAIL ({', '.join(failed)})")


def tsdf_columns(ctx: Ctx, name: str, bench: bool, out_dir: Path) -> dict:
    """The TSDF peer on a scene's own depth maps, as the quality row's ``tsdf`` column group."""
    try:
        t = tsdf_eval(ctx, name, bench, False, out_dir)
    except Exception as e:  # noqa: BLE001 - the row keeps our figures
        traceback.print_exc()
        return {"error": f"{type(e).__name__}: {e}"}
    return {k: t.get(k) for k in ("chamfer_rel", "f1_0.5pct", "f1_1pct", "fuse_mesh_s")}


def _quality_row(ctx: Ctx, name: str, iters: int | None) -> dict:
    bench = prepare_scene(ctx, name)
    if not iters:
        r = run_pipeline(ctx, name, bench=bench)
        row, run_name, run_bench = {**collect(ctx, name, bench=bench), "run": r}, name, bench
    else:
        run_pipeline(ctx, name, bench=bench, before=FITTED)
        v = make_variant(ctx, name, f"{name}__full__it{iters}", _iters_params(iters), base_bench=bench)
        r = run_pipeline(ctx, v["name"], bench=True)
        row = {**collect(ctx, v["name"], bench=True), "base": name, "run": r, "copied": v["copied"],
               "upstream_cached": v["upstream_cached"]}
        run_name, run_bench = v["name"], True
    row["tsdf"] = tsdf_columns(ctx, run_name, run_bench, ctx.runs_root / "_bench" / "peer" / name / "tsdf")
    row["vs_tsdf"] = asdict(VersusTSDF.of(row, row["tsdf"]))
    if r.get("failed"):
        row["error"] = _failures(r)
    return row


def _failures(run: dict) -> str:
    """One line naming each failed stage and its cause, from a run_pipeline result."""
    return "; ".join(f"{stage}: {msg}" for stage, msg in run["failed"].items())


def section_quality(ctx: Ctx, cfg, scenes: list[str] | None) -> dict:
    """cfg: a list of scenes (profile sdf iterations) or {scenes: [...], sdf_iterations: N}; with N
    each scene runs as the variant <scene>__full__itN (the same one the ablation's full row uses).
    Every row carries the TSDF peer on the same depth maps and issue 15's verdict."""
    if isinstance(cfg, list):
        cfg = {"scenes": cfg}
    iters = cfg.get("sdf_iterations")
    rows = []
    for name in scenes or cfg["scenes"]:
        ctx.echo(f"== quality: {name}" + (f" (sdf iterations {iters})" if iters else ""))
        try:
            rows.append(_quality_row(ctx, name, iters))
        except Exception as e:  # noqa: BLE001 - keep the other scenes (e.g. a rendered scene's data is absent)
            traceback.print_exc()
            rows.append({"scene": name, "error": f"{type(e).__name__}: {e}"})
    return {"rows": rows, "profile": "quick", "sdf_iterations": iters,
            "targets": {"chamfer_ratio_max": CHAMFER_RATIO_TARGET, "f1_gain_min": F1_GAIN_TARGET}}


def _iters_params(iters) -> dict:
    return {"sdf": {"iterations": int(iters)}} if iters else {}


def _row_params(row: str) -> dict:
    """'full' -> {}; 'no_depth+no_wavelet' -> {"sdf": {"no_depth": True, "no_wavelet": True}};
    a part 'key=value' sets an sdf param to the YAML value: 'wavelet_lookup=pixel+no_unet'; a dotted
    key names another stage's param: 'depth.backend=gt+no_wavelet' (the GT-depth oracle of a row)."""
    if row == "full":
        return {}
    out: dict = {}
    for part in row.split("+"):
        k, v = part.split("=", 1) if "=" in part else (part, True)
        stage, key = k.split(".", 1) if "." in k else ("sdf", k)
        out.setdefault(stage, {})[key] = yaml.safe_load(v) if isinstance(v, str) else v
    return out


def section_ablation(ctx: Ctx, cfg: dict, scenes: list[str] | None) -> dict:
    """Rows of Table 3 (a row may combine switches with '+'), each fitted with every seed of
    ``seeds`` (default [0]) so the differences can be set against the seed-to-seed spread."""
    rows = []
    iters = cfg.get("sdf_iterations")
    seeds = [int(x) for x in cfg.get("seeds") or [0]]
    for base in scenes or cfg["scenes"]:
        ctx.echo(f"== ablation on {base}: upstream of {FITTED}")
        bb = prepare_scene(ctx, base)          # a suites.yaml rendered scene runs under runs/_bench
        run_pipeline(ctx, base, bench=bb, before=FITTED)
        for row in ["full"] + list(cfg["rows"]):
            for seed in seeds:
                p = _merge(_iters_params(iters), _row_params(row))
                if seed:
                    p = _merge(p, {"sdf": {"seed": seed}})
                # re-establish the base before each copy (cheap when cached): code edited meanwhile
                # in the shared tree would otherwise make every copy stale
                run_pipeline(ctx, base, bench=bb, before=FITTED)
                if row == "full" and not iters and not seed:
                    run_pipeline(ctx, base, bench=bb)
                    rows.append({"base": base, "row": "full", "seed": 0, "variant": base, **collect(ctx, base, bench=bb)})
                    continue
                vname = f"{base}__{row.replace('+', '_').replace('=', '-').replace('.', '_')}" + (f"__it{iters}" if iters else "") + \
                    (f"__s{seed}" if seed else "")
                try:
                    v = make_variant(ctx, base, vname, p, base_bench=bb)
                    ctx.echo(f"== ablation {v['name']}: copied {v['copied']} (cached: {v['upstream_cached']})")
                    r = run_pipeline(ctx, v["name"], bench=True)
                    rows.append({"base": base, "row": row, "seed": seed, "variant": v["name"], "copied": v["copied"],
                                 "upstream_cached": v["upstream_cached"], "run": r,
                                 **collect(ctx, v["name"], bench=True)})
                except Exception as e:  # noqa: BLE001 - keep the other rows
                    traceback.print_exc()
                    rows.append({"base": base, "row": row, "seed": seed, "variant": vname,
                                 "error": f"{type(e).__name__}: {e}"})
    summary = ablation_summary(rows)
    return {"rows": rows, "sdf_iterations": iters, "seeds": seeds, "summary": summary,
            "ordering": ablation_ordering(summary)}


def ablation_summary(rows: list[dict]) -> list[dict]:
    """Mean and spread (max - min) over seeds per (base, row)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["base"], r["row"]), []).append(r)
    out = []
    for (base, row), rs in groups.items():
        e = {"base": base, "row": row, "n_seeds": 0}
        for k in ("chamfer_rel", "f1_0.5pct", "f1_1pct", "psnr"):
            vals = [x[k] for x in rs if x.get(k) is not None]
            e["n_seeds"] = max(e["n_seeds"], len(vals))
            e[k] = float(np.mean(vals)) if vals else None
            e[f"{k}_spread"] = float(np.ptp(vals)) if len(vals) > 1 else None
        out.append(e)
    return out


def ablation_ordering(summary: list[dict]) -> list[dict]:
    """The paper's Table 3 claim: every ablation is worse than the full model (lower F1, higher
    chamfer). Per row (seed means): does ours agree, and is the gap larger than the seed spread?"""
    out = []
    full = {r["base"]: r for r in summary if r["row"] == "full"}
    for r in summary:
        if r["row"] == "full" or r["base"] not in full:
            continue
        f, c = r.get("f1_0.5pct"), r.get("chamfer_rel")
        F0 = full[r["base"]]
        ff, fc = F0.get("f1_0.5pct"), F0.get("chamfer_rel")
        if None in (f, c, ff, fc):
            verdict = "not measured"
        else:
            worse_f1, worse_ch = f <= ff, c >= fc
            verdict = ("matches (worse F1 and chamfer)" if worse_f1 and worse_ch else
                       "partly (only " + ("F1" if worse_f1 else "chamfer") + " worse)" if worse_f1 or worse_ch
                       else "does NOT match (better than full)")
            noise = [x for x in (F0.get("chamfer_rel_spread"), r.get("chamfer_rel_spread")) if x is not None]
            if noise:
                gap = abs(c - fc)
                verdict += (f"; chamfer gap {100 * gap:.3f}% vs seed spread {100 * max(noise):.3f}%: "
                            + ("within seed noise" if gap <= max(noise) else "beyond seed noise"))
        out.append({"base": r["base"], "row": r["row"], "verdict": verdict})
    return out


PEER_INPUTS = ("images", "cameras", "depth", "masks")   # what TSDF fusion reads of the fitted stage's inputs


def peer_stages(ctx: Ctx, name: str, bench: bool = False) -> list[str]:
    """The stages that publish what the TSDF peer fuses (the fitted stage's images, cameras, depth
    and masks), as wired in the scene's pipeline."""
    ins = ctx.scene_run(name, bench=bench).pipe.stages[FITTED].inputs
    return sorted({ins[k].stage for k in PEER_INPUTS if k in ins})


def tsdf_eval(ctx: Ctx, name: str, bench: bool, gt_depth: bool, out_dir: Path) -> dict:
    """TSDF fusion of the depth maps (and images, cameras, masks) the fitted stage reads, or of the
    GT depth, scored like our mesh."""
    from runner.spec import build, load_params_class
    from stages.evaluate import evaluate
    from .tsdf import fuse
    sr = ctx.scene_run(name, bench=bench)
    seen = {k: sr.input_dir(FITTED, k) for k in PEER_INPUTS}
    gt = sr.input_dir("evaluate", "gt")
    missing = [k for k in ("images", "cameras", "depth") if seen[k] is None] + ([] if gt else ["gt"])
    if missing:
        raise RuntimeError(f"{name}: {', '.join(missing)} not published yet; run the scene until {FITTED}'s inputs")
    mesh_dir = out_dir / "mesh"
    if mesh_dir.exists():
        shutil.rmtree(mesh_dir)
    t0 = time.monotonic()
    st = fuse(seen["images"], seen["cameras"], gt if gt_depth else seen["depth"], seen["masks"], mesh_dir,
              gt_depth=gt_depth)
    t_fuse = time.monotonic() - t0
    P = build(load_params_class(sr.pipe.stages["evaluate"]), sr.keys.params("evaluate"))
    t0 = time.monotonic()
    # a mesh fused from GT depth with GT cameras is in the GT frame already: no camera alignment
    # (cameras=None), and culling uses the GT masks; a depth_set mesh is in the sfm frame like ours
    m = evaluate(gt, out_dir / "metrics", out_dir / "figures", params=P, mesh=mesh_dir,
                 cameras=None if gt_depth else seen["cameras"], masks=seen["masks"],
                 depth=None if gt_depth else seen["depth"])
    return {"scene": name, "method": "tsdf(gt depth)" if gt_depth else "tsdf(depth_set)", "tsdf": st,
            "fuse_mesh_s": round(t_fuse, 2), "eval_s": round(time.monotonic() - t0, 2), **summarize_metrics(m),
            "mesh_dir": str(mesh_dir)}


def section_peer(ctx: Ctx, cfg: dict, scenes: list[str] | None) -> dict:
    rows = []
    for name in scenes or cfg["scenes"]:
        ctx.echo(f"== peer: {name} (what {FITTED} reads)")
        try:
            bench = prepare_scene(ctx, name)
            r = run_pipeline(ctx, name, bench=bench, until=peer_stages(ctx, name, bench))
        except Exception as e:  # noqa: BLE001 - keep the other scenes
            traceback.print_exc()
            r = {"failed": {"bench": f"{type(e).__name__}: {e}"}}
        if r.get("failed"):
            rows.append({"scene": name, "method": "tsdf(depth_set)", "error": _failures(r)})
            continue
        base_dir = ctx.runs_root / "_bench" / "peer" / name
        for gt in (False, True):
            try:
                rows.append(tsdf_eval(ctx, name, bench, gt, base_dir / ("tsdf_gt" if gt else "tsdf")))
            except Exception as e:  # noqa: BLE001 - one failing peer row must not lose the others
                rows.append({"scene": name, "method": "tsdf(gt depth)" if gt else "tsdf(depth_set)",
                             "error": f"{type(e).__name__}: {e}"})
                traceback.print_exc()
        ours = collect(ctx, name, bench=bench)
        if ours.get("chamfer") is not None:
            rows.append({**ours, "method": "ours (pipeline)"})
        if cfg.get("gt_depth_variant"):
            v = make_variant(ctx, name, f"{name}__depth_gt", {"depth": {"backend": "gt"}}, base_bench=bench)
            r = run_pipeline(ctx, v["name"], bench=True)
            rows.append({**collect(ctx, v["name"], bench=True), "method": "ours, gt depth backend",
                         "copied": v["copied"], "upstream_cached": v["upstream_cached"], "run": r})
    return {"rows": rows}


def _crosscheck_one(ctx: Ctx, name: str, which: str, sr, mesh_dir: Path, metrics: Path) -> dict:
    from runner.spec import build, load_params_class
    from stages.common.cameras import read_camera_set
    from stages.common.io import read_ply
    from stages.evaluate import _cull_views, _gt_cameras  # noqa: PLC2701 - same culling as the evaluator
    from .crosscheck import crosscheck
    m = json.loads(metrics.read_text())
    P = build(load_params_class(sr.pipe.stages["evaluate"]), sr.keys.params("evaluate"))
    gt = sr.folder.output_dir("ingest", "gt")
    gi = json.loads((gt / "index.json").read_text())
    gv, gf, _ = read_ply(gt / gi["mesh"])
    rv, rf, _ = read_ply(mesh_dir / "mesh.ply")
    T = np.array(m.get("gt_from_rec") or np.eye(4))
    rv = rv @ T[:3, :3].T + T[:3, 3]
    gt_cams = _gt_cameras(gt, gi.get("cameras"))
    masks = sr.input_dir("evaluate", "masks")
    est = read_camera_set(sr.folder.output_dir("sfm", "cameras"))[0]
    cull = _cull_views(gi, gt, gt_cams, masks, est, T) if P.cull_masks else None
    size = max((max(mk.shape) for _, _, mk in cull), default=0) if cull else 0
    ctx.echo(f"== crosscheck {name} on the {which} ({mesh_dir})")
    t0 = time.monotonic()
    cc = crosscheck(rv, rf, gv, gf, m["radius"], spacing_rel=P.spacing_rel, max_dist_rel=P.max_dist_rel,
                    taus_rel=tuple(P.taus_rel), tau_rel=P.tau_rel, seed=P.seed, oversample=P.oversample,
                    cull_views=cull, cull_dilate_px=int(round(P.cull_dilate_rel * size)))
    cc["metrics_json_chamfer"] = m.get("chamfer")
    cc["metrics_json_f1"] = m.get("f1")
    return {"scene": sr.scene.name, "mesh": which, "seconds": round(time.monotonic() - t0, 1), **cc}


def section_crosscheck(ctx: Ctx, cfg: list, scenes: list[str] | None) -> dict:
    rows = []
    for name in scenes or cfg:
        cands = []
        for bench in (False, True):          # our pipeline's mesh (scene or bench variant), if evaluated
            try:
                sr = ctx.scene_run(name, bench=bench)
            except Exception:  # noqa: BLE001 - not a scene in that root
                continue
            md, mj = sr.folder.output_dir("mesh", "mesh"), sr.folder.output_dir("evaluate", "metrics") / "metrics.json"
            if (md / "mesh.ply").is_file() and mj.is_file():
                cands.append(("pipeline mesh", sr, md, mj))
                break
        try:
            main_sr = ctx.scene_run(name)
        except Exception:  # noqa: BLE001 - a bench-only variant: no TSDF row
            main_sr = None
        if main_sr is not None:
            md = ctx.runs_root / "_bench" / "peer" / name / "tsdf" / "mesh"
            if not (md / "mesh.ply").is_file():
                ctx.echo(f"== crosscheck {name}: no TSDF mesh yet, running the TSDF peer first")
                run_pipeline(ctx, name, until=peer_stages(ctx, name))
                tsdf_eval(ctx, name, False, False, md.parent)
            cands.append(("tsdf mesh", main_sr, md, md.parent / "metrics" / "metrics.json"))
        for which, sr, mesh_dir, metrics in cands:
            rows.append(_crosscheck_one(ctx, name, which, sr, mesh_dir, metrics))
    return {"rows": rows}


def section_masks(ctx: Ctx, cfg: dict, scenes: list[str] | None) -> dict:
    """Issue 8's comparison on the distractor scene, all with the renderer's exact cameras imported
    (``poses: import``) so SfM registration does not confound it: the same object and sky without
    distractors (clean), with distractors and the masks stage's default (masks), and with distractors
    but distractor detection and the multi-view check off (no distractor masks)."""
    rows = []
    for base in scenes or cfg["scenes"]:
        run_pipeline(ctx, base, until="ingest")
        variants = [("clean", {"distractors": False}, None), ("masks", {}, None),
                    ("no_distractor_masks", {}, {"masks": {"detect": "off", "multiview": "off"}})]
        for tag, over, params in variants:
            vname = f"{base}__{tag}__gtposes"
            try:
                gt_poses_variant(ctx, base, vname, params, over)
                r = run_pipeline(ctx, vname, bench=True)
                rows.append({"base": base, "variant": tag, "scene": vname, "run": r, **collect(ctx, vname, bench=True)})
            except Exception as e:  # noqa: BLE001 - keep the other rows
                traceback.print_exc()
                rows.append({"base": base, "variant": tag, "scene": vname, "error": f"{type(e).__name__}: {e}"})
        by = {r["variant"]: r for r in rows if r["base"] == base}
        c0 = (by.get("clean") or {}).get("chamfer_rel")
        for r in by.values():
            if c0 and r.get("chamfer_rel") is not None:
                r["chamfer_vs_clean"] = r["chamfer_rel"] / c0
    return {"rows": rows, "poses": "imported from the renderer's GT cameras"}


def _copy_data(src: Path, dst: Path, copy: dict) -> None:
    """Copy ``copy`` = {pattern or name in src: target name in dst} (existing targets are kept)."""
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: bench data folder not found; set BENCH_DATA to the shared data folder")
    dst.mkdir(parents=True, exist_ok=True)
    for pattern, target in (copy or {}).items():
        if "*" in pattern:
            (dst / target).mkdir(exist_ok=True)
            for p in sorted(src.glob(pattern)):
                if not (dst / target / p.name).exists():
                    shutil.copy2(p, dst / target / p.name)
        elif (src / pattern).is_dir():
            if not (dst / target).exists():
                shutil.copytree(src / pattern, dst / target)
        elif not (dst / target).exists():
            shutil.copy2(src / pattern, dst / target)


def _write_scene_yaml(folder: Path, cfg: dict, what: str) -> None:
    (folder / "scene.yaml").write_text(f"# {what} (written by bench/run.py)\n" + yaml.safe_dump(cfg, sort_keys=False))


def _copy_real(ctx: Ctx, name: str, spec: dict) -> Path:
    dst = ctx.bench_scenes / name
    _copy_data(ctx.data / spec.get("data", name), dst, spec.get("copy") or {})
    _write_scene_yaml(dst, spec.get("scene") or {}, "real-photo bench scene")
    return dst


def build_rendered(ctx: Ctx, name: str, spec: dict) -> Path:
    """A bench-only scene of the built-in renderer (suites.yaml ``rendered``): scene keys ``scene``,
    mesh files copied from ``$BENCH_DATA/<data>`` (``copy``), and with ``import_cameras: true`` the
    renderer's own cameras written as transforms.json and imported (``poses: import``)."""
    from stages.common.camera_formats import write_transforms_json
    from stages.ingest import synthetic_cameras
    dst = ctx.bench_scenes / name
    dst.mkdir(parents=True, exist_ok=True)
    if spec.get("copy"):
        _copy_data(ctx.data / spec.get("data", name), dst, spec["copy"])
    cfg = {"source": "synthetic", **(spec.get("scene") or {})}
    if spec.get("import_cameras"):
        write_transforms_json(dst / "transforms.json", synthetic_cameras(cfg))
        cfg.update(poses="import", cameras="transforms.json")
    _write_scene_yaml(dst, cfg, "rendered bench scene")
    return dst


def prepare_scene(ctx: Ctx, name: str) -> bool:
    """Build ``name`` under runs/_bench/scenes when it is a suites.yaml ``rendered`` scene; returns
    whether it runs as a bench scene (True) or as a scene of scenes/ or the built-ins (False)."""
    if name in ctx.rendered:
        build_rendered(ctx, name, ctx.rendered[name])
        return True
    return False


def section_real(ctx: Ctx, cfg: list, scenes: list[str] | None, real: dict) -> dict:
    rows = []
    for name in scenes or cfg:
        ctx.echo(f"== real photos: {name}")
        try:
            _copy_real(ctx, name, real[name])
            r = run_pipeline(ctx, name, bench=True)
            rows.append({**collect(ctx, name, bench=True), "run": r})
        except Exception as e:  # noqa: BLE001
            rows.append({"scene": name, "error": f"{type(e).__name__}: {e}"})
    return {"rows": rows}


def fit_exponent(x: list[float], y: list[float]) -> float | None:
    """Least-squares slope of log y against log x (cost ~ x^k); None with < 2 usable points."""
    pts = [(math.log(a), math.log(b)) for a, b in zip(x, y) if a and b and a > 0 and b > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    X, Y = np.array(pts).T
    return float(np.polyfit(X, Y, 1)[0])


def gt_poses_variant(ctx: Ctx, base: str, vname: str, params: dict | None = None, over: dict | None = None,
                     base_bench: bool = False) -> str:
    """Variant ``vname`` of ``base`` (+ scene keys ``over``) with the renderer's cameras (the base's
    ingest/gt, so its ingest must have run) imported as a transforms.json instead of SfM."""
    from stages.common.camera_formats import write_transforms_json
    from stages.common.cameras import read_camera_set
    sr = ctx.scene_run(base, bench=base_bench)
    cams = read_camera_set(sr.folder.output_dir("ingest", "gt"), "cameras.json")[0]
    (ctx.bench_scenes / vname).mkdir(parents=True, exist_ok=True)
    write_transforms_json(ctx.bench_scenes / vname / "transforms.json", cams)
    cfg = {k: v for k, v in sr.scene.config.items() if k != "params"}
    make_variant(ctx, base, vname, params, cfg_over={**cfg, **(over or {}), "poses": "import",
                                                     "cameras": "transforms.json"}, base_bench=base_bench)
    return vname


def section_scale(ctx: Ctx, cfg: dict, scenes: list[str] | None) -> dict:
    base = (scenes or [cfg["object_scene"]])[0]
    iters = cfg.get("sdf_iterations")
    bcfg = ctx.scene_run(base).scene.config
    points = []
    for axis, values in (("views", cfg["views"]), ("resolution", cfg["resolution"])):
        for val in values:
            over = {"views": cfg.get("fixed_views") or bcfg.get("views", 40),
                    "resolution": cfg.get("fixed_resolution") or bcfg.get("resolution", 256), axis: val}
            vname = f"{base}__v{over['views']}_r{over['resolution']}" + (f"__it{iters}" if iters else "")
            pt = {"axis": axis, "views": over["views"], "resolution": over["resolution"], "poses": "sfm"}
            try:
                make_variant(ctx, base, vname, _iters_params(iters), cfg_over=over)
                ctx.echo(f"== scale {vname}")
                r = run_pipeline(ctx, vname, bench=True)
                pt.update({"variant": vname, "run": r, **collect(ctx, vname, bench=True)})
                if r.get("failed"):
                    pt["error"] = "; ".join(f"{k}: {m}" for k, m in r["failed"].items())
            except Exception as e:  # noqa: BLE001 - keep the other points
                traceback.print_exc()
                pt.update({"variant": vname, "stages": {}, "error": f"{type(e).__name__}: {e}"})
            points.append(pt)
    ok = [p for p in points if not p.get("error")]
    fits = {}
    for axis, key in (("views", "views"), ("resolution", "resolution")):
        pts = [p for p in ok if p["axis"] == axis]
        for s in sorted({s for p in pts for s in p["stages"]}):
            xs = [p[key] ** (2 if axis == "resolution" else 1) for p in pts if s in p["stages"]]
            ys = [p["stages"][s]["duration_s"] for p in pts if s in p["stages"]]
            fits.setdefault(s, {})[f"time_vs_{'pixels' if axis == 'resolution' else 'views'}"] = fit_exponent(xs, ys)
    out = {"points": points, "sdf_iterations": iters, "exponents": fits,
           "note": f"sdf iterations reduced to {iters} at every scale point" if iters else ""}
    if cfg.get("cached_rerun") and ok:           # rerun the last point that completed
        last = ok[-1]["variant"]
        t0 = time.monotonic()
        r = run_pipeline(ctx, last, bench=True)
        out["cached_rerun"] = {"scene": last, "wall_s": round(time.monotonic() - t0, 2), "states": r["states"],
                               "all_cached": all(v in ("cached", "not_implemented") for v in r["states"].values())}
    return out


# -- output ------------------------------------------------------------------------------------
def machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import psutil
        mem = round(psutil.virtual_memory().total / 2 ** 30, 1)
        load = os.getloadavg()
    except Exception:  # noqa: BLE001
        mem, load = None, None
    return {"cores": os.cpu_count(), "cpu_model": model, "mem_gib": mem, "loadavg_at_start": load,
            "python": platform.python_version(), "host": platform.node(), "gpu": False}


def _fmt(v, nd=4) -> str:
    """Table cell: None -> '-', bools yes/no, floats to ``nd`` significant digits."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}g}"
    return str(v)


def md_table(rows: list[dict], cols: list[tuple[str, str]]) -> str:
    """Markdown table: cols = [(header, key or dotted.key)]."""
    def get(r, k):
        if isinstance(r, dict) and k in r:
            return r[k]
        head, _, rest = k.partition(".")          # keys may hold dots themselves ("f1_0.5pct")
        return get(r.get(head), rest) if rest and isinstance(r, dict) else None
    head = "| " + " | ".join(h for h, _ in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    body = ["| " + " | ".join(_fmt(get(r, k)) for _, k in cols) + " |" for r in rows]
    return "\n".join([head, sep, *body])


QUAL_COLS = [("scene", "scene"), ("chamfer", "chamfer"), ("chamfer_rel", "chamfer_rel"), ("F1@0.5%", "f1_0.5pct"),
             ("F1@1%", "f1_1pct"), ("rot err deg", "rot_deg_mean"), ("centre err rel", "center_err_rel_mean"),
             ("depth AbsRel", "depth_absrel_median"), ("PSNR", "psnr")]
# the quality table: ours and the TSDF peer on the same depth maps side by side, with issue 15's targets
QUALITY_COLS = [("scene", "scene"), ("chamfer_rel", "chamfer_rel"), ("F1@0.5%", "f1_0.5pct"), ("F1@1%", "f1_1pct"),
                ("TSDF chamfer_rel", "tsdf.chamfer_rel"), ("TSDF F1@0.5%", "tsdf.f1_0.5pct"),
                ("TSDF F1@1%", "tsdf.f1_1pct"), (f"chamfer / TSDF (<= {CHAMFER_RATIO_TARGET})", "vs_tsdf.chamfer_ratio"),
                (f"F1@0.5% - TSDF (>= +{F1_GAIN_TARGET})", "vs_tsdf.f1_gain"), ("targets", "vs_tsdf.verdict"),
                ("rot err deg", "rot_deg_mean"), ("depth AbsRel", "depth_absrel_median"), ("PSNR", "psnr"),
                ("error", "error")]


def _stage_columns(rows: list[dict]) -> list[str]:
    """Stage names in the order the rows' ``stages`` list them (collect writes DAG order)."""
    return list(dict.fromkeys(st for r in rows for st in r.get("stages") or {}))


def _stage_table(rows: list[dict]) -> str:
    """Markdown table of each row's per-stage 'time / peak memory' (rows without stages skipped)."""
    rows = [r for r in rows if r.get("stages")]
    stages = _stage_columns(rows)
    cells = [{"scene": r["scene"], **{s: f"{_fmt((r['stages'].get(s) or {}).get('duration_s'))} s / "
                                        f"{_fmt((r['stages'].get(s) or {}).get('peak_mem_mb'))} MB" for s in stages}}
             for r in rows]
    return md_table(cells, [("scene", "scene")] + [(s, s) for s in stages])


def render(res: dict) -> str:
    out = [f"# bench {res.get('suite')} {res.get('date')}  ({res['machine']['cores']} cores, {res['machine']['cpu_model']})"]
    if "quality" in res:
        out += ["", "## Quality (quick profile), ours beside TSDF fusion of the same depth maps",
                md_table(res["quality"]["rows"], QUALITY_COLS)]
        out += ["", "time / peak memory per stage", _stage_table(res["quality"]["rows"])]
    if "ablation" in res:
        a = res["ablation"]
        out += ["", f"## Table 3 ablations (sdf iterations: {a.get('sdf_iterations') or 'profile default'})",
                md_table(a["rows"], [("scene", "base"), ("row", "row"), ("seed", "seed"), ("chamfer_rel", "chamfer_rel"),
                                     ("F1@0.5%", "f1_0.5pct"), ("F1@1%", "f1_1pct"), ("PSNR", "psnr"),
                                     ("upstream cached", "upstream_cached"), ("error", "error")]),
                "", f"mean over seeds {a.get('seeds', [0])} (spread = max - min)",
                md_table(a.get("summary") or [], [("scene", "base"), ("row", "row"), ("seeds", "n_seeds"),
                                                  ("chamfer_rel", "chamfer_rel"), ("spread", "chamfer_rel_spread"),
                                                  ("F1@0.5%", "f1_0.5pct"), ("spread", "f1_0.5pct_spread"),
                                                  ("F1@1%", "f1_1pct"), ("PSNR", "psnr")]),
                "", "Paper ordering (every ablation worse than the full model):",
                md_table(a["ordering"], [("scene", "base"), ("row", "row"), ("verdict", "verdict")])]
    if "peer" in res:
        out += ["", "## Classical peer (TSDF fusion, Open3D ScalableTSDFVolume) and upper bounds",
                md_table(res["peer"]["rows"], [("scene", "scene"), ("method", "method")] + QUAL_COLS[1:5] +
                         [("fuse+mesh s", "fuse_mesh_s"), ("faces", "tsdf.faces"), ("error", "error")])]
    if "crosscheck" in res:
        rows = []
        for r in res["crosscheck"]["rows"]:
            A = r["A_open3d_point_to_triangle"]
            row = {"scene": r["scene"], "mesh": r["mesh"], "n": f"{r['n_rec_samples']}/{r['n_gt_samples']}",
                   "ours_ch": f"{r['evaluator']['chamfer']:.6g}", "o3d_ch": f"{A['chamfer']:.6g}",
                   "ours_f1": f"{r['evaluator']['f1@0.005']:.6g}", "o3d_f1": f"{A['f1@0.005']:.6g}",
                   "ours_f1b": f"{r['evaluator']['f1@0.01']:.6g}", "o3d_f1b": f"{A['f1@0.01']:.6g}",
                   "maxrel": A["max_rel_diff"], "agree": A["agree_1pct"]}
            for k, b in r["B_open3d_nearest_sample"].items():
                row[f"B_{k}"] = f"ch {b['rel_diff']['chamfer'] * 100:+.2f}% / F1 {b['rel_diff']['f1@0.005'] * 100:.2f}%"
            rows.append(row)
        bcols = sorted({k for r in rows for k in r if k.startswith("B_")})
        out += ["", "## Evaluator cross-check (A: Open3D RaycastingScene point-to-triangle on the evaluator's own "
                "samples; B: Open3D nearest-sample distances to dense samplings, rel. diff)",
                md_table(rows, [("scene", "scene"), ("mesh", "mesh"), ("samples rec/gt", "n"),
                                ("chamfer ours", "ours_ch"), ("chamfer o3d", "o3d_ch"), ("F1@0.5% ours", "ours_f1"),
                                ("F1@0.5% o3d", "o3d_f1"), ("F1@1% ours", "ours_f1b"), ("F1@1% o3d", "o3d_f1b"),
                                ("max rel diff", "maxrel"), ("agree 1%", "agree")] + [(k, k) for k in bcols])]
    if "masks" in res:
        out += ["", f"## Distractor masks ({res['masks'].get('poses')})",
                md_table(res["masks"]["rows"], [("scene", "base"), ("variant", "variant")] + QUAL_COLS[1:5] +
                         [("chamfer / clean", "chamfer_vs_clean"), ("PSNR", "psnr"), ("error", "error")])]
    if "real" in res:
        out += ["", "## Real photos", md_table(res["real"]["rows"], [
            ("scene", "scene"), ("poses", "sfm.source"), ("registered", "sfm.registered"), ("of", "sfm.images"),
            ("reproj px", "sfm.mean_reprojection_error_px"), ("rot err deg", "rot_deg_mean"),
            ("held-out PSNR", "psnr"), ("faces", "mesh_stats.faces"), ("stages s", "total_stage_s"),
            ("error", "error")])]
        out += ["", "time / peak memory per stage", _stage_table(res["real"]["rows"])]
    if "scale" in res:
        s = res["scale"]
        stg = _stage_columns(s["points"])
        rows = [{"views": p["views"], "px": p["resolution"],
                 **{k: f"{_fmt(p['stages'][k]['duration_s'])} s / {_fmt(p['stages'][k]['peak_mem_mb'])} MB"
                    for k in stg if k in p["stages"]}, "sps": p.get("sdf_samples_per_s"),
                 "poses": (p.get("poses") or "sfm").split(" (")[0], "error": p.get("error")} for p in s["points"]]
        out += ["", f"## Speed and scale ({s.get('note') or 'profile sdf iterations'})",
                md_table(rows, [("views", "views"), ("px", "px"), ("poses", "poses")] + [(k, k) for k in stg] +
                         [("sdf samples/s", "sps"), ("error", "error")]),
                "", "growth exponents (time ~ x^k)",
                md_table([{"stage": k, **v} for k, v in s["exponents"].items()],
                         [("stage", "stage"), ("k vs views", "time_vs_views"), ("k vs pixels", "time_vs_pixels")])]
        if s.get("cached_rerun"):
            out += ["", f"fully cached rerun of {s['cached_rerun']['scene']}: {s['cached_rerun']['wall_s']} s"]
    return "\n".join(out)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _save_section(out_path: Path, res: dict, sec: str) -> None:
    """Merge one finished section into the day's file (re-read first: another bench process may
    have written other sections meanwhile)."""
    from runner.files import atomic_write
    cur = {}
    if out_path.is_file():
        try:
            cur = json.loads(out_path.read_text())
        except json.JSONDecodeError:
            cur = {}
    cur.update({k: res[k] for k in ("suite", "date", "machine", "command") if k in res})
    cur[sec] = res[sec]
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out_path) as f:
        json.dump(cur, f, indent=1, default=_json_default)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run")
    suites = yaml.safe_load((Path(__file__).parent / "suites.yaml").read_text())
    ap.add_argument("--suite", choices=[k for k in suites if k not in ("real", "rendered")], default="quick")
    ap.add_argument("--only", action="append", choices=SECTIONS, metavar="SECTION",
                    help=f"run only these sections ({', '.join(SECTIONS)}); repeatable")
    ap.add_argument("--scenes", help="comma-separated scenes replacing the suite's scenes in every selected section")
    ap.add_argument("--out", help="results JSON path (default bench/results/<date>.json)")
    ap.add_argument("--rows", help="comma-separated ablation rows replacing the suite's (combine switches with '+')")
    ap.add_argument("--seeds", help="comma-separated sdf seeds for the ablation rows (default: the suite's, else 0)")
    args = ap.parse_args(argv)
    cfg = dict(suites[args.suite])
    if (args.rows or args.seeds) and "ablation" in cfg:
        cfg["ablation"] = dict(cfg["ablation"])
        if args.rows:
            cfg["ablation"]["rows"] = [r for r in args.rows.split(",") if r]
        if args.seeds:
            cfg["ablation"]["seeds"] = [int(x) for x in args.seeds.split(",") if x]
    scenes = [s for s in args.scenes.split(",") if s] if args.scenes else None
    ctx = Ctx(rendered=suites.get("rendered") or {})
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    out_path = Path(args.out) if args.out else Path(__file__).parent / "results" / f"{date}.json"
    res: dict[str, Any] = {}
    if out_path.is_file():
        try:
            res = json.loads(out_path.read_text())
        except json.JSONDecodeError:
            res = {}
    res.update({"suite": args.suite, "date": date, "machine": machine(),
                "command": "python -m bench.run " + " ".join(argv if argv is not None else sys.argv[1:])})
    secs = args.only or [x for x in SECTIONS if x in cfg]
    t_all = time.monotonic()
    for sec in secs:
        t0 = time.monotonic()
        ctx.echo(f"# section {sec} ({args.suite})")
        try:
            if sec == "real":
                r = section_real(ctx, cfg["real"], scenes, suites.get("real", {}))
            else:
                r = globals()[f"section_{sec}"](ctx, cfg[sec], scenes)
        except Exception as e:  # noqa: BLE001 - keep the other sections' results
            traceback.print_exc()
            r = {"error": f"{type(e).__name__}: {e}", "rows": []}
        r["seconds"] = round(time.monotonic() - t0, 1)
        r["suite"] = args.suite
        res[sec] = r
        _save_section(out_path, res, sec)
    res["seconds_total"] = round(time.monotonic() - t_all, 1)
    shown = {k: v for k, v in res.items() if (k in secs and not v.get("error"))
             or k in ("suite", "date", "machine")}
    print(render(shown))
    for s in secs:
        if res.get(s, {}).get("error"):
            print(f"\nsection {s} FAILED: {res[s]['error']}")
    print(f"\nresults: {os.path.relpath(out_path)}")
    return 1 if any(isinstance(res.get(s), dict) and res[s].get("error") for s in secs) else 0


if __name__ == "__main__":
    sys.exit(main())
