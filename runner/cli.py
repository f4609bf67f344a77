"""``python -m runner``: run, status, explain, list, clean, params."""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from .context import RunError, SpecError
from .engine import SceneRun, StageResult
from .files import scene_lock
from .spec import did_you_mean, field_docs, load_params_class, load_pipeline, module_available

REPO = Path(os.environ.get("RUNNER_REPO") or Path(__file__).resolve().parents[1])
SCENES = Path(os.environ["RUNNER_SCENES_DIR"]) if os.environ.get("RUNNER_SCENES_DIR") else None


def outcome(res: StageResult) -> str:
    """How a stage's console line ends."""
    done = {"ran": f"ran in {res.duration_s:.1f} s", "cached": "cached", "failed": "FAILED"}
    return done.get(res.state) or "skipped, " + res.message


def run_scene_local(sr: SceneRun, stages: list[str], force: set[str]) -> list[StageResult]:
    """Run the stages in order, a console line each (two if it runs); skip when upstream failed, stop at a failure."""
    results: list[StageResult] = []
    for i, s in enumerate(stages, 1):
        tag = f"[{i}/{len(stages)}] {sr.scene.name}/{s}"
        log = os.path.relpath(sr.folder.scratch(s) / "log.txt")
        res = sr.run_stage(s, s in force, results, lambda: print(f"{tag}: running (log: {log})", flush=True))
        results.append(res)
        print(f"{tag}: {outcome(res)}", flush=True)
        if res.state == "failed":
            break
    return results


def run_dask(runs: list[tuple[SceneRun, list[str]]], force: set[str]) -> list[list[StageResult]]:
    """Each stage a Dask task on a LocalCluster (127.0.0.1) or DASK_SCHEDULER_ADDRESS's cluster (runs/ shared by
    all workers), so scenes and independent stages run in parallel; ``resources`` become worker resources."""
    from dask.distributed import Client, LocalCluster
    addr = os.environ.get("DASK_SCHEDULER_ADDRESS")
    cluster = contextlib.nullcontext(addr) if addr else LocalCluster(
        n_workers=int(os.environ.get("DASK_WORKERS", "2")), threads_per_worker=1, processes=True, host="127.0.0.1",
        dashboard_address=None)
    with cluster as scheduler, Client(scheduler) as client:   # on exit the client closes, then our cluster
        have = set().union(*((w.get("resources") or {}) for w in client.scheduler_info().get("workers", {}).values()))
        futures = []
        for sr, stages in runs:
            futs: dict = {}
            for s in stages:
                spec = sr.pipe.stages[s]
                deps = [futs[r.stage] for r in spec.inputs.values() if r.stage in futs]   # run_stage gets their results
                res = {k: float(v) for k, v in spec.resources.items() if k in have and k != "cpus"}
                futs[s] = client.submit(sr.run_stage, s, s in force, deps, resources=res or None,
                                        key=f"{sr.scene.name}-{s}-{os.getpid()}", pure=False)
            futures.append((sr, futs))
        for sr, futs in futures:
            for i, (s, f) in enumerate(futs.items(), 1):
                print(f"[{i}/{len(futs)}] {sr.scene.name}/{s}: {outcome(f.result())}", flush=True)
        return [[f.result() for f in futs.values()] for _, futs in futures]


def _selected(sr: SceneRun, args) -> list[str]:
    """The stages ``args`` select: known, implemented if named, valid params, with --only their upstream run."""
    stages = sr.select(args.only, args.from_, args.until, args.force)
    for s in set(args.only or []) | set(args.until or []) | set(args.force or []):
        if not sr.available(s):
            raise SpecError(f"stage {s!r} is not implemented yet (no module {sr.pipe.stages[s].target}); "
                            "it cannot be run on its own")
    sr.validate(stages)
    for s in stages if args.only else []:
        for name, r in sr.pipe.stages[s].inputs.items():
            if r.stage not in stages and not r.optional and sr.input_dir(s, name) is None:
                raise RunError(f"stage {s} needs {r.stage}.{r.output}, which has not been run; run "
                               f"'python -m runner run {sr.scene.name} --until {r.stage}' first")
    return stages


def cmd_run(args) -> int:
    t0 = time.monotonic()
    scene_runs = [SceneRun(REPO, n, args.profile, scenes_root=SCENES) for n in args.names]
    runs = [(sr, _selected(sr, args)) for sr in scene_runs]
    force = set(args.force or [])
    with contextlib.ExitStack() as locks:
        for sr, _ in runs:
            locks.enter_context(scene_lock(sr.folder.root / ".lock", sr.scene.name))
        summaries = run_dask(runs, force) if args.executor == "dask" else [run_scene_local(*r, force) for r in runs]
    for (sr, _), results in zip(runs, summaries):
        for f in (r for r in results if r.state == "failed"):
            log = os.path.relpath(sr.folder.stage_dir(f.stage) / "log.txt")
            print(f"error: stage {f.stage} failed: {f.message} (log: {log})", file=sys.stderr)
            profile = f" --profile {args.profile}" if args.profile else ""
            print(f"  upstream stays cached; after fixing, resume with: python -m runner run {sr.scene.name}{profile}"
                  f"   (or: make scene NAME={sr.scene.name})", file=sys.stderr)
        n = {k: sum(r.state == k for r in results) for k in ("ran", "cached", "failed")}
        print(f"{sr.scene.name}: {n['ran']} stage(s) ran, {n['cached']} cached, {n['failed']} failed "
              f"in {time.monotonic() - t0:.1f} s; outputs in {os.path.relpath(sr.folder.root)}/")
    return int(any(r.state == "failed" for results in summaries for r in results))


def cmd_status(args) -> None:
    sr = SceneRun(REPO, args.name, args.profile, scenes_root=SCENES)
    rows = sr.states()
    if args.json:
        print(json.dumps({"scene": args.name, "profile": sr.profile, "stages": [asdict(r) for r in rows]}, indent=1))
        return
    print(f"scene {args.name} (profile {sr.profile}, runs in {os.path.relpath(sr.folder.root)}/)")
    print(f"{'stage':<12} {'state':<16} {'key':<13} {'time':>8}  reason")
    for r in rows:
        t = f"{r.duration_s:.1f}s" if r.duration_s is not None else "-"
        print(f"{r.stage:<12} {r.state:<16} {r.key or '-':<13} {t:>8}  {r.reason}")


def _scene_stage(args) -> tuple[SceneRun, str]:
    sr, s = SceneRun(REPO, args.name, args.profile, scenes_root=SCENES), args.stage
    if s not in sr.pipe.stages:
        raise SpecError(f"unknown stage {s!r}{did_you_mean(s, sr.pipe.stages)}")
    return sr, s


def cmd_explain(args) -> None:
    sr, s = _scene_stage(args)
    row, kp = sr.verdict(s)
    new = kp.key[:12] if kp else ""
    what = {"done": "up to date", "stale": "will run", "missing": "will run: it has never completed",
            "not_implemented": "cannot run"}[row.state]
    keys = f" (key {row.key} -> {new})" if row.key and new and row.key != new else f" (key {new})" if new else ""
    print(f"{s}: {what}{keys}" + (f": {row.reason}" if row.reason else ""))


def cmd_list(args) -> None:
    pipe = load_pipeline(REPO)
    for s in pipe.order:
        spec = pipe.stages[s]
        mark = "" if module_available(spec) else "  [not implemented yet]"
        ins = ", ".join(f"{k}<-{r.label}" for k, r in spec.inputs.items())
        outs = ", ".join(f"{k}:{v}" for k, v in spec.outputs.items())
        print(f"{s:<12} {spec.description}{mark}\n{'':<12}   in: {ins}\n{'':<12}   out: {outs}")


def cmd_params(args) -> None:
    sr, s = _scene_stage(args)
    params = sr.keys.params(s)   # checked first: a stage that does not import is named by file:line
    docs = field_docs(load_params_class(sr.pipe.stages[s]))
    for k, v in params.items():
        print(f"{k} = {json.dumps(v)}    # {docs.get(k, '')}")


def cmd_clean(args) -> None:
    sr = SceneRun(REPO, args.name, scenes_root=SCENES)
    with scene_lock(sr.folder.root / ".lock", args.name) if sr.folder.root.exists() else contextlib.nullcontext():
        removed = sr.folder.clean(args.stage)
    print("removed " + (", ".join(os.path.relpath(r) for r in removed) if removed else "nothing"))


COMMANDS = {  # name: (function, help, [(argument, options)])
    "run": (cmd_run, "run stale stages of one or more scenes", [
        ("names", {"nargs": "+"}), ("--only", {"action": "append", "metavar": "STAGE"}),
        ("--from", {"dest": "from_", "action": "append", "metavar": "STAGE"}),
        ("--until", {"action": "append", "metavar": "STAGE"}), ("--force", {"action": "append", "metavar": "STAGE"}),
        ("--profile", {}),
        ("--executor", {"choices": ["local", "dask"], "default": os.environ.get("EXECUTOR") or "local"})]),
    "status": (cmd_status, "done / stale / missing / failed per stage",
               [("name", {}), ("--json", {"action": "store_true"}), ("--profile", {})]),
    "explain": (cmd_explain, "why a stage would rerun", [("name", {}), ("stage", {}), ("--profile", {})]),
    "list": (cmd_list, "stages with their descriptions", []),
    "params": (cmd_params, "resolved params of a stage for a scene, with their docs",
               [("name", {}), ("stage", {}), ("--profile", {})]),
    "clean": (cmd_clean, "remove a scene's outputs (or one stage's)", [("name", {}), ("--stage", {})]),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m runner", description="plan, cache and run the reconstruction pipeline")
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, (_, help_, arguments) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_)
        for arg, opts in arguments:
            sp.add_argument(arg, **opts)
    args = p.parse_args(argv)
    try:
        return COMMANDS[args.cmd][0](args) or 0   # a command that returns nothing succeeded
    except (SpecError, RunError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; resume with the same command", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.
        return 0
