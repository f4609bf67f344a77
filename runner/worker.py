"""Runs one stage in its own process: ``python -m runner.worker JOB.json``.

Builds the StageContext and the Params from the job file, calls ``run(ctx, params)`` (or the
declared command), logs to the stage's log.txt and stderr, and writes ``_result.json`` with
``ok`` and, on failure, a one-line ``cause`` (the full traceback goes to the log).
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import traceback
from pathlib import Path
from types import MappingProxyType


def _setup_log(stage: str, path: Path) -> logging.Logger:
    log = logging.getLogger(f"stage.{stage}")
    log.setLevel(logging.INFO)
    log.propagate = False
    fh = logging.FileHandler(path)
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(fh)
    sh = logging.StreamHandler(sys.stderr)
    sh.setFormatter(logging.Formatter(f"  [{stage}] %(message)s"))
    log.addHandler(sh)
    return log


def _write_result(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def _substitute(arg: str, job: dict) -> str:
    out = arg
    for k, v in job["inputs"].items():
        out = out.replace("{in." + k + "}", v or "")
    for k, v in job["outputs"].items():
        out = out.replace("{out." + k + "}", v)
    for k, v in job["params"].items():
        out = out.replace("{params." + k + "}", str(v))
    return out.replace("{checkpoint_dir}", job["checkpoint_dir"]).replace("{scene.dir}", job["scene"]["dir"])


def main(job_path: str) -> int:
    job = json.loads(Path(job_path).read_text())
    sys.path.insert(0, job["repo"])
    from runner.context import SceneInfo, StageContext, StageInputError, pick_device
    from runner.params import build
    from runner.spec import StageSpec, import_stage

    stage = job["stage"]
    log = _setup_log(stage, Path(job["log"]))
    result = Path(job["result"])
    try:
        if job["kind"] == "command":
            argv = [_substitute(a, job) for a in job["target"]]
            for p in job["outputs"].values():
                Path(p).mkdir(parents=True, exist_ok=True)
            log.info("command: %s", argv)
            with open(job["log"], "a") as lf:
                rc = subprocess.call(argv, cwd=job["repo"], stdout=lf, stderr=subprocess.STDOUT)
            if rc != 0:
                _write_result(result, {"ok": False, "cause": f"command {argv[0]} exited with code {rc}"})
                return 1
            _write_result(result, {"ok": True})
            return 0
        spec = StageSpec(stage, job["kind"], job["target"], "", {}, {}, {}, {}, "pipeline.yaml")
        mod = import_stage(spec)
        params_cls = getattr(mod, "Params", None)
        params = build(params_cls, job["params"])
        sc = job["scene"]
        scene = SceneInfo(name=sc["name"], dir=Path(sc["dir"]), config=MappingProxyType(sc["config"]),
                          profile=sc["profile"])
        ctx = StageContext(stage, scene, {k: (Path(v) if v else None) for k, v in job["inputs"].items()},
                           {k: Path(v) for k, v in job["outputs"].items()}, Path(job["checkpoint_dir"]),
                           device=pick_device(job["gpu"]), log=log, receipts=job.get("receipts"))
        log.info("start (device %s, params %s)", ctx.device, json.dumps(job["params"], sort_keys=True))
        mod.run(ctx, params)
        log.info("finished")
        _write_result(result, {"ok": True})
        return 0
    except StageInputError as e:
        log.error("%s", e)
        _write_result(result, {"ok": False, "cause": str(e).splitlines()[0] if str(e) else "bad input"})
        return 1
    except BaseException as e:  # noqa: BLE001 - every failure is reported as one line + traceback in the log
        tb = traceback.format_exc()
        with open(job["log"], "a") as f:
            f.write(tb)
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        cause = f"{type(e).__name__}: {msg}" if msg else type(e).__name__
        if isinstance(e, MemoryError):
            cause = "out of memory (MemoryError); lower the resolution/batch params"
        elif isinstance(e, OSError) and getattr(e, "errno", None) == 28:
            cause = f"disk full while writing ({e.filename or 'output'}); free space and rerun"
        _write_result(result, {"ok": False, "cause": cause})
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
