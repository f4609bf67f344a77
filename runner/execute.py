"""One stage run, both sides of the process boundary. The runner (``Executor``) starts ``python -m
runner.execute JOB.json`` in the scratch folder, checks what the stage wrote, then publishes it by
rename (or leaves a failure marker). The child (``main``) calls ``run(ctx, params)`` or the command
with its output going to log.txt, and writes ``_result.json``: ``ok`` or a one-line ``cause``.

    runs/NAME/<stage>/<output>/...    published outputs (one folder per declared output)
    runs/NAME/<stage>/_stage.json     receipt: key, code/params/input digests, output digests, timings
    runs/NAME/<stage>/log.txt         the stage's log (also kept when it fails, beside _failed.json)
    runs/NAME/.scratch/<stage>/       where a running stage writes; renamed into place when valid
    runs/NAME/.checkpoints/<stage>/<key>/   survives an interruption of the same key
    runs/NAME/.lock                   one run per scene
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, TYPE_CHECKING, Any

from . import __version__
from .context import SceneInfo, StageContext, StageInputError, pick_device
from .files import fingerprint, folder_digest, fsync_dir, read_json, write_json
from .spec import SOURCE_STAGE, Pipeline, Scene, build, import_stage

if TYPE_CHECKING:
    from .engine import KeyParts

RECEIPT = "_stage.json"
FAILED = "_failed.json"
RESULT = "_result.json"   # what the child writes in the scratch folder, beside _job.json and log.txt

VERSION_PKGS = ("numpy", "torch", "pycolmap", "opencv-contrib-python-headless", "onnxruntime", "OpenImageIO",
                "pymeshlab", "scikit-image", "PyWavelets", "scipy", "dask")


@dataclass
class StageResult:
    stage: str
    state: str            # ran | cached | failed | skipped | not_implemented
    message: str = ""
    duration_s: float = 0.0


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


def versions() -> dict[str, str]:
    from importlib import metadata
    out = {"python": platform.python_version(), "runner": __version__}
    for p in VERSION_PKGS:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[p] = metadata.version(p)
    return out


@dataclass
class RunsFolder:
    root: Path   # runs/NAME

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def output_dir(self, stage: str, output: str) -> Path:
        """Where ``stage`` publishes its output ``output`` (whether or not it has run)."""
        return self.stage_dir(stage) / output

    def scratch(self, stage: str) -> Path:
        return self.root / ".scratch" / stage

    def checkpoints(self, stage: str, key: str | None = None) -> Path:
        d = self.root / ".checkpoints" / stage
        return d / key[:16] if key else d

    def receipt(self, stage: str) -> dict | None:
        r = read_json(self.stage_dir(stage) / RECEIPT)
        return r if isinstance(r, dict) and r.get("key") else None

    def failure(self, stage: str) -> dict | None:
        """The failure marker, when it is newer than the receipt."""
        f, rec = read_json(self.stage_dir(stage) / FAILED), self.receipt(stage)
        return f if isinstance(f, dict) and (not rec or f.get("time", 0) > rec.get("finished_ts", 0)) else None

    def outputs_changed(self, stage: str, receipt: dict) -> str:
        """How the published outputs differ from the receipt ('' if not): by fingerprint, then content hash."""
        for name, o in receipt.get("outputs", {}).items():
            folder = self.stage_dir(stage) / name
            if fingerprint(folder) == o.get("files"):
                continue
            if not folder.exists():
                return f"output {name} is missing"
            if folder_digest(folder)[0] != o.get("digest"):
                return f"output {name} was modified after publishing"
        return ""

    def snapshot(self) -> dict[str, tuple]:
        """Fingerprint of the published stages (not scratch or checkpoints), to catch stray writes."""
        dirs = sorted(self.root.iterdir()) if self.root.is_dir() else []
        return {f"{d.name}/{rel}": tuple(v) for d in dirs if d.is_dir() and not d.name.startswith(".")
                for rel, v in fingerprint(d).items()}

    def publish(self, stage: str, receipt: dict) -> None:
        """Receipt into the scratch folder, then the scratch folder renamed into place. A kill
        between the two renames leaves no stage folder: the stage is 'missing' and reruns."""
        scratch, final = self.scratch(stage), self.stage_dir(stage)
        write_json(scratch / RECEIPT, receipt, fsync=True)
        trash = self.root / ".trash" / f"{stage}-{os.getpid()}-{time.monotonic_ns()}"
        if final.exists():
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.rename(final, trash)
        if os.environ.get("RUNNER_TEST_PUBLISH_PAUSE"):   # lets the kill soak hit mid-publish
            time.sleep(float(os.environ["RUNNER_TEST_PUBLISH_PAUSE"]))
        os.rename(scratch, final)
        fsync_dir(final.parent)
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.checkpoints(stage), ignore_errors=True)

    def fail(self, stage: str, key: str, cause: str) -> None:
        """Keep the log and a failure marker in the stage folder; drop the scratch folder."""
        d = self.stage_dir(stage)
        d.mkdir(parents=True, exist_ok=True)
        log = self.scratch(stage) / "log.txt"
        if log.exists():
            shutil.copyfile(log, d / "log.txt")
        write_json(d / FAILED, {"stage": stage, "key": key, "cause": cause, "time": time.time()})
        shutil.rmtree(self.scratch(stage), ignore_errors=True)

    def adopt(self, src: RunsFolder, stage: str) -> bool:
        """Copy ``src``'s published ``stage`` here, mtimes kept so the receipt's fingerprints match and a run
        here sees it cached when it computes the same key; False when ``src`` has not published ``stage``."""
        rec, target = src.receipt(stage), self.stage_dir(stage)
        if rec is None:
            return False
        if target.exists() and self.receipt(stage) != rec:
            shutil.rmtree(target)
        if not target.exists():
            shutil.copytree(src.stage_dir(stage), target, copy_function=shutil.copy2)
        return True

    def clean(self, stage: str | None = None) -> list[str]:
        targets = [self.stage_dir(stage), self.scratch(stage), self.checkpoints(stage)] if stage else [self.root]
        removed = [str(t) for t in targets if t.exists()]
        for t in removed:
            shutil.rmtree(t)
        return removed


class Executor:
    def __init__(self, repo: Path, scene: Scene, pipe: Pipeline, profile: str, runs: RunsFolder):
        self.repo, self.scene, self.pipe, self.profile, self.runs = repo, scene, pipe, profile, runs

    def job(self, stage: str, kp: KeyParts, receipts: dict[str, dict]) -> Job:
        spec, scratch = self.pipe.stages[stage], self.runs.scratch(stage)
        inputs = {i: (str(self.scene.dir) if r.stage == SOURCE_STAGE else None if kp.inputs.get(i) is None
                      else str(self.runs.output_dir(r.stage, r.output))) for i, r in spec.inputs.items()}
        return Job(repo=str(self.repo), stage=stage, kind=spec.kind,
                   target=str(spec.target) if spec.kind == "file" else spec.target, params=kp.params,
                   inputs=inputs, outputs={o: str(scratch / o) for o in spec.outputs},
                   checkpoint_dir=str(self.runs.checkpoints(stage, kp.key)), scene=self.scene.name,
                   scene_dir=str(self.scene.dir), scene_config=self.scene.config, profile=self.profile,
                   gpu=bool(spec.resources.get("gpu")), receipts=receipts)

    def execute(self, stage: str, kp: KeyParts, receipts: dict[str, dict]) -> StageResult:
        scratch = self.runs.scratch(stage)
        shutil.rmtree(scratch, ignore_errors=True)
        scratch.mkdir(parents=True)
        job = self.job(stage, kp, receipts)
        Path(job.checkpoint_dir).mkdir(parents=True, exist_ok=True)
        write_json(scratch / "_job.json", asdict(job))
        before = self.runs.snapshot()
        start, t0 = time.time(), time.monotonic()
        returncode, peak_mb = self._spawn(scratch / "_job.json")
        duration = time.monotonic() - t0
        res = read_json(scratch / RESULT) or {}
        cause = None if returncode == 0 and res.get("ok") else res.get("cause") or (
            f"killed by signal {-returncode}" if returncode < 0 else f"exited with code {returncode}")
        cause = cause or self._stray_writes(before) or self._check_outputs(stage)
        if cause is None:
            try:
                (scratch / "_job.json").unlink()
                (scratch / RESULT).unlink(missing_ok=True)
                self.runs.publish(stage, self._receipt(stage, kp, res, start, duration, peak_mb))
                return StageResult(stage, "ran", "", duration)
            except OSError as e:  # disk full or unwritable runs/: nothing is published
                why = "disk full" if e.errno == 28 else "could not write"
                cause = f"{why} while publishing ({e.filename or e}); free space and rerun"
        self.runs.fail(stage, kp.key, cause)
        return StageResult(stage, "failed", cause, duration)

    def _spawn(self, job_path: Path) -> tuple[int, float]:
        """(exit code, peak memory MB) of ``python -m runner.execute JOB``."""
        code_root = str(Path(__file__).resolve().parents[1])
        env = {"OMP_WAIT_POLICY": "PASSIVE", **os.environ,   # spinning OpenMP threads stall when cores are shared
               "PYTHONPATH": os.pathsep.join(filter(None, [code_root, str(self.repo), os.environ.get("PYTHONPATH")]))}
        proc = subprocess.Popen([sys.executable, "-m", "runner.execute", str(job_path)], cwd=str(self.repo),
                                env=env, preexec_fn=_die_with_parent)
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except KeyboardInterrupt:
            proc.kill()
            proc.wait()
            raise
        return os.waitstatus_to_exitcode(status), usage.ru_maxrss / 1024.0

    def _stray_writes(self, before: dict) -> str | None:
        after = self.runs.snapshot()
        if after == before:
            return None
        for rel in set(after) - set(before):   # files it created there are removed again
            (self.runs.root / rel).unlink(missing_ok=True)
        changed = sorted(set(after.items()) ^ set(before.items()))
        return (f"wrote outside its output folders: runs/{self.scene.name}/{changed[0][0]}; a stage may only write "
                "to ctx.output(...)")

    def _check_outputs(self, stage: str) -> str | None:
        from data_schemas.payload import ArtifactError, check_artifact   # numpy: not for the child
        for oname, schema in self.pipe.stages[stage].outputs.items():
            folder = self.runs.scratch(stage) / oname
            if not folder.exists():
                return f"exited 0 without writing its output {oname!r} ({schema})"
            try:
                check_artifact(folder, schema, f"{stage}.{oname}")
            except ArtifactError as e:
                return str(e)
        return None

    def _receipt(self, stage: str, kp: KeyParts, res: dict, start: float, duration: float, peak_mb: float) -> dict:
        spec = self.pipe.stages[stage]
        outputs = {}
        for oname, schema in spec.outputs.items():
            d, fp, _ = folder_digest(self.runs.scratch(stage) / oname)
            outputs[oname] = {"schema": schema, "digest": d, "files": fp}
        return {"stage": stage, "key": kp.key, "code_digest": kp.code, "code_files": kp.code_files,
                "params": kp.params, "inputs": kp.inputs, "input_refs": {k: r.label for k, r in spec.inputs.items()},
                "outputs": outputs, "versions": versions(),
                "start": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(start)),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "finished_ts": time.time(),
                "duration_s": round(duration, 3), "peak_mem_mb": round(peak_mb, 1), "profile": self.profile,
                "scene": self.scene.name, "host": platform.node(), "resources": spec.resources,
                "extra": res.get("extra", {})}


def _die_with_parent() -> None:
    """In the child: get SIGKILL when the runner dies, so a killed run leaves no orphan writing."""
    import ctypes
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


# -- the child process ----------------------------------------------------------------------------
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


def _run_module(job: Job, log: logging.Logger, console: IO[str]) -> str | None:
    mod = import_stage(job.kind, job.target, job.stage)
    params = build(getattr(mod, "Params", None), job.params)
    scene = SceneInfo(job.scene, Path(job.scene_dir), MappingProxyType(job.scene_config), job.profile)
    ctx = StageContext(job.stage, scene, {k: (Path(v) if v else None) for k, v in job.inputs.items()},
                       {k: Path(v) for k, v in job.outputs.items()}, Path(job.checkpoint_dir),
                       device=pick_device(job.gpu), log=log, receipts=job.receipts, console=console,
                       repo=Path(job.repo))
    log.info("start (device %s, params %s)", ctx.device, json.dumps(job.params, sort_keys=True))
    mod.run(ctx, params)
    log.info("finished")
    return None


def main(job_path: str) -> int:
    job, scratch = Job(**json.loads(Path(job_path).read_text())), Path(job_path).parent
    sys.path.insert(0, job.repo)   # the stage's own imports (a custom repo's packages)
    log, console = _route_output(scratch / "log.txt", job.stage)
    try:
        cause = _run_command(job, log) if job.kind == "command" else _run_module(job, log, console)
    except StageInputError as e:
        log.error("%s", e)
        cause = str(e).splitlines()[0] if str(e) else "bad input"
    except BaseException as e:  # noqa: BLE001 - every failure is reported as one line + traceback in the log
        log.error("%s", traceback.format_exc())
        cause = _cause(e)
    write_json(scratch / RESULT, {"ok": cause is None, **({"cause": cause} if cause else {})})
    return 0 if cause is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
