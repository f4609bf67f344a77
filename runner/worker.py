"""Runs one stage in its own process: ``python -m runner.worker JOB.json``.

The process's stdout and stderr (file descriptors 1 and 2: C/C++ libraries such as pycolmap's glog
and Ceres, Python prints and warnings, other libraries' loggers) go to the stage's log.txt; the
console (the runner's stderr) gets only the stage's warnings and its progress. Builds the
StageContext and the Params from the job file, calls ``run(ctx, params)`` (or the declared command)
and writes ``_result.json`` with ``ok`` and, on failure, a one-line ``cause`` (the traceback goes
to the log).
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any

from .context import SceneInfo, StageContext, StageInputError, pick_device
from .files import write_json
from .params import build
from .spec import StageSpec, import_stage


@dataclass
class Job:
    """Everything one stage run needs, as the engine writes it to ``_job.json``."""
    repo: str
    stage: str
    kind: str                        # module | file | command
    target: Any                      # module name, file path, or argv list
    params: dict[str, Any]
    inputs: dict[str, str | None]    # input name -> artifact folder (None: optional and absent)
    outputs: dict[str, str]          # output name -> folder in the scratch space
    checkpoint_dir: str
    scene: str
    scene_dir: str
    profile: str
    log: str
    result: str
    scene_config: dict[str, Any] = field(default_factory=dict)
    gpu: bool = False
    receipts: dict[str, dict] = field(default_factory=dict)

    def save(self, path: Path) -> None:
        write_json(path, asdict(self))

    @classmethod
    def load(cls, path: Path) -> "Job":
        return cls(**json.loads(Path(path).read_text()))

    def substitute(self, arg: str) -> str:
        """``{in.X}``, ``{out.X}``, ``{params.X}``, ``{checkpoint_dir}``, ``{scene.dir}`` of a command argument."""
        for prefix, values in (("in", self.inputs), ("out", self.outputs), ("params", self.params)):
            for k, v in values.items():
                arg = arg.replace("{" + f"{prefix}.{k}" + "}", "" if v is None else str(v))
        return arg.replace("{checkpoint_dir}", self.checkpoint_dir).replace("{scene.dir}", self.scene_dir)


def _redirect_output(log_path: str) -> IO[str]:
    """Point fds 1 and 2 at the log file (append) and return a line-buffered stream on the old stderr."""
    console = os.fdopen(os.dup(2), "w", buffering=1)
    sys.stdout.flush()
    sys.stderr.flush()
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout.reconfigure(line_buffering=True)
    return console


def _setup_log(stage: str, console: IO[str]) -> logging.Logger:
    """Every logger (the stage's, other libraries', captured warnings) writes to the log file;
    the stage's own warnings are also shown on the console."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=logging.INFO, handlers=[handler], force=True)
    logging.captureWarnings(True)
    log = logging.getLogger(f"stage.{stage}")
    shown = logging.StreamHandler(console)
    shown.setFormatter(logging.Formatter(f"  [{stage}] warning: %(message)s"))
    shown.addFilter(lambda r: r.levelno == logging.WARNING)
    log.addHandler(shown)
    return log


def _cause(e: BaseException) -> str:
    if isinstance(e, MemoryError):
        return "out of memory (MemoryError); lower the resolution/batch params"
    if isinstance(e, OSError) and getattr(e, "errno", None) == 28:
        return f"disk full while writing ({e.filename or 'output'}); free space and rerun"
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _run_command(job: Job, log: logging.Logger) -> str | None:
    argv = [job.substitute(a) for a in job.target]
    for p in job.outputs.values():
        Path(p).mkdir(parents=True, exist_ok=True)
    log.info("command: %s", argv)
    rc = subprocess.call(argv, cwd=job.repo)
    return f"command {argv[0]} exited with code {rc}" if rc != 0 else None


def _run_module(job: Job, log: logging.Logger, console: IO[str]) -> None:
    mod = import_stage(StageSpec(job.stage, job.kind, job.target, "", {}, {}, {}, {}, "pipeline.yaml"))
    params = build(getattr(mod, "Params", None), job.params)
    scene = SceneInfo(job.scene, Path(job.scene_dir), MappingProxyType(job.scene_config), job.profile)
    ctx = StageContext(job.stage, scene, {k: (Path(v) if v else None) for k, v in job.inputs.items()},
                       {k: Path(v) for k, v in job.outputs.items()}, Path(job.checkpoint_dir),
                       device=pick_device(job.gpu), log=log, receipts=job.receipts, console=console,
                       repo=Path(job.repo))
    log.info("start (device %s, params %s)", ctx.device, json.dumps(job.params, sort_keys=True))
    mod.run(ctx, params)
    log.info("finished")


def main(job_path: str) -> int:
    job = Job.load(Path(job_path))
    sys.path.insert(0, job.repo)   # the stage's own imports (a custom repo's packages)
    console = _redirect_output(job.log)
    log = _setup_log(job.stage, console)
    cause = None
    try:
        if job.kind == "command":
            cause = _run_command(job, log)
        else:
            _run_module(job, log, console)
    except StageInputError as e:
        log.error("%s", e)
        cause = str(e).splitlines()[0] if str(e) else "bad input"
    except BaseException as e:  # noqa: BLE001 - every failure is reported as one line + traceback in the log
        log.error("%s", traceback.format_exc())
        cause = _cause(e)
    write_json(Path(job.result), {"ok": cause is None, **({"cause": cause} if cause else {})})
    return 0 if cause is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
