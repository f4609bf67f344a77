"""The child process of one stage run: ``python -m runner.execute JOB.json``, started by the Executor in the
stage's scratch folder, calls ``run(ctx, params)`` or the command with its output going to log.txt there,
and writes ``_result.json`` beside it: ``ok`` or a one-line ``cause``."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any

from .context import SceneInfo, StageContext, StageInputError, pick_device
from .files import write_json
from .spec import build, import_stage

RESULT = "_result.json"   # what the child writes in the scratch folder, beside _job.json and log.txt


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
    scene_config: dict[str, Any] = field(default_factory=dict)
    gpu: bool = False
    receipts: dict[str, dict] = field(default_factory=dict)

    def substitute(self, arg: str) -> str:
        """``{in.X}``, ``{out.X}``, ``{params.X}``, ``{checkpoint_dir}``, ``{scene.dir}`` of a command argument."""
        for prefix, values in (("in", self.inputs), ("out", self.outputs), ("params", self.params)):
            for k, v in values.items():
                arg = arg.replace("{" + f"{prefix}.{k}" + "}", "" if v is None else str(v))
        return arg.replace("{checkpoint_dir}", self.checkpoint_dir).replace("{scene.dir}", self.scene_dir)


def _route_output(log_path: Path, stage: str) -> tuple[logging.Logger, IO[str]]:
    """Fds 1 and 2, every logger and captured warnings into the log file (appended); the stage's own
    warnings also to the console, a line-buffered stream on the old stderr. Returns (log, console)."""
    console = os.fdopen(os.dup(2), "w", buffering=1)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
        os.dup2(fd, stream.fileno())
    os.close(fd)
    sys.stdout.reconfigure(line_buffering=True)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        force=True)
    logging.captureWarnings(True)
    log = logging.getLogger(f"stage.{stage}")
    shown = logging.StreamHandler(console)
    shown.setFormatter(logging.Formatter(f"  [{stage}] warning: %(message)s"))
    shown.addFilter(lambda r: r.levelno == logging.WARNING)
    log.addHandler(shown)
    return log, console


def _cause(e: BaseException) -> str:
    """A failure in one line: bad input as it says, no memory or disk with the fix, else the type and first line."""
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    if isinstance(e, StageInputError):
        return msg or "bad input"
    if isinstance(e, MemoryError):
        return "out of memory (MemoryError); lower the resolution/batch params"
    if isinstance(e, OSError) and e.errno == 28:
        return f"disk full while writing ({e.filename or 'output'}); free space and rerun"
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _run_command(job: Job, log: logging.Logger) -> str | None:
    argv = [job.substitute(a) for a in job.target]
    for p in job.outputs.values():
        Path(p).mkdir(parents=True, exist_ok=True)
    log.info("command: %s", argv)
    rc = subprocess.call(argv, cwd=job.repo)
    return f"command {argv[0]} exited with code {rc}" if rc != 0 else None


def _run_module(job: Job, log: logging.Logger, console: IO[str], scratch: Path) -> None:
    mod = import_stage(job.kind, job.target, job.stage)
    params = build(getattr(mod, "Params", None), job.params)
    scene = SceneInfo(job.scene, Path(job.scene_dir), MappingProxyType(job.scene_config), job.profile)
    ctx = StageContext(job.stage, scene, {k: (Path(v) if v else None) for k, v in job.inputs.items()},
                       {k: Path(v) for k, v in job.outputs.items()}, Path(job.checkpoint_dir), pick_device(job.gpu),
                       log=log, receipts=job.receipts, console=console, repo=Path(job.repo), stage_dir=scratch)
    log.info("start (device %s, params %s)", ctx.device, json.dumps(job.params, sort_keys=True))
    mod.run(ctx, params)
    log.info("finished")


def main(job_path: str) -> int:
    job, scratch = Job(**json.loads(Path(job_path).read_text())), Path(job_path).parent
    sys.path.insert(0, job.repo)   # the stage's own imports (a custom repo's packages)
    log, console = _route_output(scratch / "log.txt", job.stage)
    try:
        cause = _run_command(job, log) if job.kind == "command" else _run_module(job, log, console, scratch)
    except BaseException as e:  # noqa: BLE001 - every failure is reported as one line (+ traceback in the log)
        log.error("%s", e if isinstance(e, StageInputError) else traceback.format_exc())
        cause = _cause(e)
    write_json(scratch / RESULT, {"ok": cause is None, **({"cause": cause} if cause else {})})
    return 0 if cause is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
