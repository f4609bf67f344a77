"""``python -m runner``: run, status, explain, list, clean, params."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .engine import RunSummary, SceneRun, StageResult
from .errors import RunError, SpecError
from .lock import SceneLock

REPO = Path(os.environ.get("RUNNER_REPO") or Path(__file__).resolve().parents[1])
SCENES = Path(os.environ["RUNNER_SCENES_DIR"]) if os.environ.get("RUNNER_SCENES_DIR") else None


def _scene_run(name: str, profile: str | None = None) -> SceneRun:
    return SceneRun(REPO, name, profile=profile, scenes_root=SCENES)


def _resume_cmd(names: list[str], args) -> str:
    extra = f" --profile {args.profile}" if getattr(args, "profile", None) else ""
    return f"python -m runner run {' '.join(names)}{extra}   (or: make scene NAME={names[0]})"


def run_scene_local(sr: SceneRun, stages: list[str], force: set[str]) -> RunSummary:
    summary = RunSummary()
    unavailable: set[str] = set()
    fresh: dict[str, dict] = {}
    n = len(stages)
    for i, s in enumerate(stages, 1):
        spec = sr.pipe.stages[s]
        blocked = [r.stage for r in spec.inputs.values() if r.stage in unavailable and not r.optional]
        if blocked:
            res = StageResult(s, "skipped", f"needs {blocked[0]}, which did not complete")
        else:
            res = sr.run_stage(s, force=s in force, fresh=fresh)
        summary.results.append(res)
        sr.this_run[s] = res.state
        if res.state in ("ran", "cached"):
            rec = sr.receipt(s)
            if rec:
                fresh[s] = rec
        else:
            unavailable.add(s)
        _print_result(sr, i, n, res)
        if res.state == "failed":
            break
    return summary


def _print_result(sr: SceneRun, i: int, n: int, res: StageResult) -> None:
    tag = f"[{i}/{n}] {sr.scene.name}/{res.stage}"
    if res.state == "ran":
        print(f"{tag}: ran in {res.duration_s:.1f} s", flush=True)
    elif res.state == "cached":
        print(f"{tag}: cached", flush=True)
    elif res.state == "not_implemented":
        print(f"{tag}: skipped, {res.message}", flush=True)
    elif res.state == "skipped":
        print(f"{tag}: skipped, {res.message}", flush=True)
    elif res.state == "failed":
        print(f"{tag}: FAILED", flush=True)


def cmd_run(args) -> int:
    t0 = time.monotonic()
    names = args.names
    runs = []
    for name in names:
        sr = _scene_run(name, args.profile)
        stages = sr.select(args.only, args.from_, args.until)
        for s in args.force or []:
            if s not in sr.pipe.stages:
                raise SpecError(f"--force {s}: unknown stage")
        explicit = set(args.only or []) | set(args.until or []) | set(args.force or [])
        for s in explicit:
            if not sr.available(s):
                raise SpecError(f"stage {s!r} is not implemented yet (no module {sr.pipe.stages[s].target}); "
                                "it cannot be run on its own")
        sr.validate(stages)
        if args.only:
            # the selected stages' upstream must already be done
            for s in stages:
                for r in sr.pipe.stages[s].inputs.values():
                    if r.stage in ("scene",) or r.stage in stages:
                        continue
                    if sr.receipt(r.stage) is None and not (r.optional and not sr.available(r.stage)):
                        if r.optional:
                            continue
                        raise RunError(f"stage {s} needs {r.stage}.{r.output}, which has not been run; run "
                                       f"'python -m runner run {name} --until {r.stage}' first")
        runs.append((sr, stages))
    locks = [SceneLock(sr.runs / ".lock", sr.scene.name) for sr, _ in runs]
    try:
        for lk in locks:
            lk.acquire()
        if args.executor == "dask":
            from .dask_exec import run_dask
            summaries = run_dask(REPO, [(sr, st) for sr, st in runs], set(args.force or []), args.profile)
        else:
            summaries = [run_scene_local(sr, st, set(args.force or [])) for sr, st in runs]
    finally:
        for lk in locks:
            lk.release()
    rc = 0
    for (sr, _), summ in zip(runs, summaries):
        ran = sum(r.state == "ran" for r in summ.results)
        cached = sum(r.state == "cached" for r in summ.results)
        for f in summ.failed:
            log = sr.stage_dir(f.stage) / "log.txt"
            print(f"error: stage {f.stage} failed: {f.message} (log: {os.path.relpath(log)})", file=sys.stderr)
            print(f"  upstream stays cached; after fixing, resume with: {_resume_cmd([sr.scene.name], args)}",
                  file=sys.stderr)
            rc = 1
        print(f"{sr.scene.name}: {ran} stage(s) ran, {cached} cached, {len(summ.failed)} failed "
              f"in {time.monotonic() - t0:.1f} s; outputs in {os.path.relpath(sr.runs)}/")
    return rc


def cmd_status(args) -> int:
    sr = _scene_run(args.name, args.profile)
    rows = sr.states()
    if args.json:
        print(json.dumps({"scene": args.name, "profile": sr.profile, "stages": rows}, indent=1))
        return 0
    print(f"scene {args.name} (profile {sr.profile}, runs in {os.path.relpath(sr.runs)}/)")
    print(f"{'stage':<12} {'state':<16} {'key':<13} {'time':>8}  reason")
    for r in rows:
        t = f"{r['duration_s']:.1f}s" if r.get("duration_s") is not None else "-"
        print(f"{r['stage']:<12} {r['state']:<16} {r['key'] or '-':<13} {t:>8}  {r['reason']}")
    return 0


def cmd_explain(args) -> int:
    sr = _scene_run(args.name, args.profile)
    s = args.stage
    if s not in sr.pipe.stages:
        from .params import did_you_mean
        raise SpecError(f"unknown stage {s!r}{did_you_mean(s, sr.pipe.stages)}")
    if not sr.available(s):
        print(f"{s}: not implemented yet (no module {sr.pipe.stages[s].target})")
        return 0
    rec = sr.receipt(s)
    kp, problem = sr.key_parts(s)
    if rec is None:
        print(f"{s}: will run: it has never completed" + (f" ({problem})" if problem else ""))
        return 0
    if kp is None:
        print(f"{s}: will run after its upstream: {problem}")
        return 0
    if kp.key == rec["key"]:
        ok, why = sr.outputs_intact(s, rec)
        print(f"{s}: up to date (key {kp.key[:12]})" if ok else f"{s}: will run: {why}")
        return 0
    print(f"{s}: will run (key {rec['key'][:12]} -> {kp.key[:12]}) because:")
    for line in sr.explain_diff(s, kp, rec):
        print(f"  - {line}")
    return 0


def cmd_list(args) -> int:
    from .spec import load_pipeline, module_available
    pipe = load_pipeline(REPO)
    for s in pipe.order:
        spec = pipe.stages[s]
        mark = "" if module_available(spec) else "  [not implemented yet]"
        ins = ", ".join(f"{k}<-{r.label}" for k, r in spec.inputs.items())
        outs = ", ".join(f"{k}:{v}" for k, v in spec.outputs.items())
        print(f"{s:<12} {spec.description}{mark}\n{'':<12}   in: {ins}\n{'':<12}   out: {outs}")
    return 0


def cmd_params(args) -> int:
    from .params import field_docs
    from .spec import load_params_class
    sr = _scene_run(args.name, args.profile)
    cls = load_params_class(sr.pipe.stages[args.stage])
    docs = field_docs(cls) if cls else {}
    for k, v in sr.params(args.stage).items():
        print(f"{k} = {json.dumps(v)}    # {docs.get(k, '')}")
    return 0


def cmd_clean(args) -> int:
    sr = _scene_run(args.name)
    with SceneLock(sr.runs / ".lock", args.name) if sr.runs.exists() else _Null():
        removed = sr.clean(args.stage)
    print("removed " + (", ".join(os.path.relpath(r) for r in removed) if removed else "nothing"))
    return 0


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m runner", description="plan, cache and run the reconstruction pipeline")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run stale stages of one or more scenes")
    r.add_argument("names", nargs="+")
    r.add_argument("--only", action="append", metavar="STAGE")
    r.add_argument("--from", dest="from_", action="append", metavar="STAGE")
    r.add_argument("--until", action="append", metavar="STAGE")
    r.add_argument("--force", action="append", metavar="STAGE")
    r.add_argument("--profile")
    r.add_argument("--executor", choices=["local", "dask"], default=os.environ.get("EXECUTOR") or "local")
    st = sub.add_parser("status", help="done / stale / missing / failed per stage")
    st.add_argument("name")
    st.add_argument("--json", action="store_true")
    st.add_argument("--profile")
    ex = sub.add_parser("explain", help="why a stage would rerun")
    ex.add_argument("name")
    ex.add_argument("stage")
    ex.add_argument("--profile")
    sub.add_parser("list", help="stages with their descriptions")
    pa = sub.add_parser("params", help="resolved params of a stage for a scene, with their docs")
    pa.add_argument("name")
    pa.add_argument("stage")
    pa.add_argument("--profile")
    cl = sub.add_parser("clean", help="remove a scene's outputs (or one stage's)")
    cl.add_argument("name")
    cl.add_argument("--stage")
    args = p.parse_args(argv)
    fn = {"run": cmd_run, "status": cmd_status, "explain": cmd_explain, "list": cmd_list,
          "params": cmd_params, "clean": cmd_clean}[args.cmd]
    try:
        return fn(args)
    except (SpecError, RunError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; resume with the same command", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.
        return 0
