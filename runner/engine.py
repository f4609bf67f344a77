"""One scene under one pipeline: ``SceneRun`` plans (``verdict`` is the one rule for a stage's state that status,
run and explain tell) through its parts ``folder`` (files.RunsFolder: receipts, publish by rename), ``keys``
(CacheKeys: params, digests, why a key changed) and ``executor`` (Executor: a stage in a child process, execute.py).
key(stage) = hash(stage id, digest of its code files, its resolved params as canonical JSON, the content digest of
every input artifact and of every file or folder a string param names)."""
from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from functools import cached_property, partial
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from . import __version__
from .context import SpecError, resolve_param_path
from .execute import RESULT, Job
from .files import RunsFolder, canonical_json, file_sha, folder_digest, read_json, text_digest, write_json
from .spec import (SOURCE_STAGE, Pipeline, Scene, build, check_overrides, code_files, defaults,
                   did_you_mean, load_params_class, load_pipeline, load_scene, module_available)

VERSION_PKGS = ("numpy", "torch", "pycolmap", "opencv-contrib-python-headless", "onnxruntime", "OpenImageIO",
                "pymeshlab", "scikit-image", "PyWavelets", "scipy", "dask")


@dataclass
class StageResult:
    stage: str
    state: str            # ran | cached | failed | skipped | not_implemented
    message: str = ""
    duration_s: float = 0.0


@dataclass
class StatusRow:
    """One line of ``runner status``: a stage's verdict (or failed: its last run failed after the receipt)."""
    stage: str
    state: str = ""
    reason: str = ""
    key: str = ""                        # the receipt's key, 12 hex digits
    duration_s: float | None = None
    finished: str | None = None
    peak_mem_mb: float | None = None


@dataclass
class KeyParts:   # the receipt holds them under these names
    code_digest: str
    code_files: dict[str, str]
    params: dict[str, Any]
    inputs: dict[str, str | None]   # input name -> digest (None = optional and absent)
    key: str                        # text_digest(stage, code, params, inputs)


class CacheKeys:
    """The params, digests and key parts of ``sr``'s stages."""
    def __init__(self, sr: SceneRun):
        self.sr = sr
        self._code: dict[str, tuple[str, dict]] = {}

    def params(self, stage: str) -> dict[str, Any]:
        """Resolved, type-checked params: Params defaults < pipeline.yaml < profile < scene.yaml (cached
        on disk by code digest + layers, so a fully cached run does not import every stage)."""
        sr = self.sr
        spec, profile = sr.pipe.stages[stage], sr.pipe.profiles[sr.profile]
        layers = [(spec.params, spec.where.under("params")),   # each layer's values, where they are written
                  (profile.get(stage) or {}, sr.pipe.where.under("profiles", sr.profile, stage)),
                  (sr.scene.config.get("params", {}).get(stage) or {}, sr.scene.where.under("params", stage))]
        cache = (sr.folder.root.parent / ".cache" / "params" / f"{stage}-"
                 f"{text_digest(self.code_digest(stage)[0], canonical_json([v for v, _ in layers]))[:32]}.json")
        if isinstance(hit := read_json(cache), dict) and "resolved" in hit:
            return hit["resolved"]
        try:
            cls = load_params_class(spec)
        except Exception as e:  # noqa: BLE001 - a stage that does not import is a clear error
            raise SpecError(f"{spec.where.at('run')}: stage {stage!r}: importing {spec.target} failed: "
                            f"{type(e).__name__}: {e}") from None
        resolved = defaults(cls)
        for values, where in layers:
            resolved.update(check_overrides(cls, values, stage, where))
        try:
            build(cls, resolved)
        except Exception as e:  # noqa: BLE001 - a required param without a value, Params.__post_init__ validation
            raise SpecError(f"{spec.where.at('params')}: stage {stage!r}: invalid params: {e}") from None
        cache.parent.mkdir(parents=True, exist_ok=True)
        write_json(cache, {"resolved": resolved})
        return resolved

    def code_digest(self, stage: str) -> tuple[str, dict[str, str]]:
        if stage not in self._code:
            spec, repo = self.sr.pipe.stages[stage], self.sr.repo
            per = {(r.relative_to(repo).as_posix() if (r := f.resolve()).is_relative_to(repo) else str(f)):
                   file_sha(f) for f in code_files(spec, repo)}
            extra = canonical_json([spec.kind, spec.target if spec.kind != "file" else "file"])
            self._code[stage] = (text_digest(extra, canonical_json(per)), per)
        return self._code[stage]

    @cached_property
    def scene_digest(self) -> str:
        """The scene folder's content (scene.yaml's keys count through the config, not the file, so
        a scene.yaml copy of a built-in scene shares the built-in's upstream cache)."""
        scene, runs = self.sr.scene, self.sr.folder.root
        cfg = {k: v for k, v in scene.config.items() if k not in ("params", "profile", "stages")}
        cache_path, d = runs / ".scene_digest.json", "none"
        if scene.dir.is_dir():
            cache = read_json(cache_path)
            _, _, new = folder_digest(scene.dir, cache if isinstance(cache, dict) else None)
            new.pop("scene.yaml", None)
            d = text_digest(*[f"{k}:{v[2]}" for k, v in sorted(new.items())]) if new else "none"
            if new != cache:
                runs.mkdir(parents=True, exist_ok=True)
                write_json(cache_path, new)
        return text_digest(canonical_json(cfg), d)

    def param_file_digests(self, params: dict[str, Any]) -> dict[str, str]:
        """Content digests of the files or folders string params name, so replacing such a file reruns the stage."""
        out: dict[str, str] = {}
        for k, v in params.items():
            vals = v if isinstance(v, list) else [v]
            for i, x in enumerate(vals):
                if isinstance(x, str) and x and len(x) <= 4096 and "\n" not in x:
                    if (p := resolve_param_path(x, self.sr.scene.dir, self.sr.repo)) is not None:
                        out[k if len(vals) == 1 else f"{k}[{i}]"] = folder_digest(p)[0]
        return out

    def key_parts(self, stage: str) -> tuple[KeyParts | None, str]:
        code, per = self.code_digest(stage)
        params = self.params(stage)
        inputs: dict[str, str | None] = {}
        for iname, ref in self.sr.pipe.stages[stage].inputs.items():   # each input's digest, from upstream receipts
            if ref.stage == SOURCE_STAGE:
                inputs[iname] = self.scene_digest
                continue
            up = self.sr.folder.receipt(ref.stage)
            if (o := (up or {}).get("outputs", {}).get(ref.output)) is None and not ref.optional:
                absent = "not run yet" if self.sr.available(ref.stage) else "not implemented yet"
                return None, f"needs {ref.label}, which is {absent if up is None else 'not in its receipt'}"
            inputs[iname] = o and o["digest"]   # None: optional and absent
        inputs.update({f"param:{k}": d for k, d in self.param_file_digests(params).items()})
        key = text_digest(stage, code, canonical_json(params), canonical_json(inputs))
        return KeyParts(code, per, params, inputs, key), ""

    def explain_diff(self, stage: str, kp: KeyParts, rec: dict) -> list[str]:
        """Why ``kp`` differs from the receipt ``rec``: code files, params and inputs, one line each."""
        out = []
        if kp.code_digest != rec.get("code_digest"):
            files = _changed(rec.get("code_files", {}), kp.code_files)
            out.append(f"code changed: {', '.join(files) or 'stage definition'}")
        old_p, refs = rec.get("params", {}), self.sr.pipe.stages[stage].inputs
        out += [f"param {k}: {json.dumps(old_p.get(k, '<unset>'))} -> {json.dumps(kp.params.get(k, '<unset>'))}"
                for k in _changed(old_p, kp.params)]
        return out + [f"input {k} ({refs[k].label if k in refs else k}) changed content"
                      for k in _changed(rec.get("inputs", {}), kp.inputs)]


def _changed(old: dict, new: dict) -> list[str]:
    """The keys set differently (or on one side only) in ``old`` and ``new``, sorted."""
    return sorted(k for k in old.keys() | new.keys() if k not in old or k not in new or old[k] != new[k])


def versions() -> dict[str, str]:
    from importlib import metadata
    out = {"python": platform.python_version(), "runner": __version__}
    for p in VERSION_PKGS:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[p] = metadata.version(p)
    return out


class Executor:
    """Runs a stage of ``sr`` in a child process (execute.py) in its scratch folder, checks it and publishes it."""
    def __init__(self, sr: SceneRun):
        self.sr = sr

    def execute(self, stage: str, kp: KeyParts, cached: set[str]) -> StageResult:
        """Run ``stage`` in a child process, check what it wrote, publish it or leave a failure marker."""
        sr, spec, scratch = self.sr, self.sr.pipe.stages[stage], self.sr.folder.scratch(stage)
        shutil.rmtree(scratch, ignore_errors=True)
        scratch.mkdir(parents=True)
        job = Job(repo=str(sr.repo), stage=stage, kind=spec.kind,
                  target=str(spec.target) if spec.kind == "file" else spec.target, params=kp.params,
                  inputs={i: str(p) if (p := sr.input_dir(stage, i)) else None for i in spec.inputs},
                  outputs={o: str(scratch / o) for o in spec.outputs},
                  checkpoint_dir=str(sr.folder.checkpoints(stage, kp.key)), scene=sr.scene.name,
                  scene_dir=str(sr.scene.dir), scene_config=sr.scene.config, profile=sr.profile,
                  gpu=bool(spec.resources.get("gpu")),
                  receipts={s: {**r, "cache_hit": s in cached} for s in sr.pipe.order if (r := sr.folder.receipt(s))})
        Path(job.checkpoint_dir).mkdir(parents=True, exist_ok=True)
        write_json(scratch / "_job.json", asdict(job))
        before = sr.folder.snapshot()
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
                sr.folder.publish(stage, self._receipt(stage, kp, res, start, duration, peak_mb))
                return StageResult(stage, "ran", "", duration)
            except OSError as e:  # disk full or unwritable runs/: nothing is published
                why = "disk full" if e.errno == 28 else "could not write"
                cause = f"{why} while publishing ({e.filename or e}); free space and rerun"
        sr.folder.fail(stage, kp.key, cause)
        return StageResult(stage, "failed", cause, duration)

    def _spawn(self, job_path: Path) -> tuple[int, float]:
        """(exit code, peak memory MB) of ``python -m runner.execute JOB``."""
        code_root, repo = str(Path(__file__).resolve().parents[1]), str(self.sr.repo)
        env = {"OMP_WAIT_POLICY": "PASSIVE",                 # spinning OpenMP threads stall when cores are shared
               "PYTHONHASHSEED": "0",                        # set and dict-of-set orders the same in every run (a
               **os.environ,                                 # TorchScript archive lists a module's constants so)
               "PYTHONPATH": os.pathsep.join(filter(None, [code_root, repo, os.environ.get("PYTHONPATH")]))}
        proc = subprocess.Popen([sys.executable, "-m", "runner.execute", str(job_path)], cwd=repo,
                                env=env, preexec_fn=_die_with_parent)
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except KeyboardInterrupt:
            proc.kill()
            proc.wait()
            raise
        return os.waitstatus_to_exitcode(status), usage.ru_maxrss / 1024.0

    def _stray_writes(self, before: dict) -> str | None:
        after = self.sr.folder.snapshot()
        if after == before:
            return None
        for rel in set(after) - set(before):   # files it created there are removed again
            (self.sr.folder.root / rel).unlink(missing_ok=True)
        changed = sorted(set(after.items()) ^ set(before.items()))
        return (f"wrote outside its output folders: runs/{self.sr.scene.name}/{changed[0][0]}; a stage may only "
                "write to ctx.output(...)")

    def _check_outputs(self, stage: str) -> str | None:
        from data_schemas.payload import ArtifactError, check_artifact   # numpy: not for the child
        for oname, schema in self.sr.pipe.stages[stage].outputs.items():
            folder = self.sr.folder.scratch(stage) / oname
            if not folder.exists():
                return f"exited 0 without writing its output {oname!r} ({schema})"
            try:
                check_artifact(folder, schema, f"{stage}.{oname}")
            except ArtifactError as e:
                return str(e)
        return None

    def _receipt(self, stage: str, kp: KeyParts, res: dict, start: float, duration: float, peak_mb: float) -> dict:
        spec, outputs = self.sr.pipe.stages[stage], {}
        for oname, schema in spec.outputs.items():
            d, fp, _ = folder_digest(self.sr.folder.scratch(stage) / oname)
            outputs[oname] = {"schema": schema, "digest": d, "files": fp}
        return {"stage": stage, **asdict(kp), "input_refs": {k: r.label for k, r in spec.inputs.items()},
                "outputs": outputs, "versions": versions(),
                "start": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(start)),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "finished_ts": time.time(),
                "duration_s": round(duration, 3), "peak_mem_mb": round(peak_mb, 1), "profile": self.sr.profile,
                "scene": self.sr.scene.name, "host": platform.node(), "resources": spec.resources,
                "extra": res.get("extra", {})}


def _die_with_parent() -> None:
    """In the child: get SIGKILL when the runner dies, so a killed run leaves no orphan writing."""
    import ctypes
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


class SceneRun:
    """One scene under one pipeline, its runs folder ``folder`` (runs/NAME), cache ``keys`` and ``executor``."""
    def __init__(self, repo: Path, name: str, profile: str | None = None, runs_root: Path | None = None,
                 scenes_root: Path | None = None):
        self.repo = Path(repo).resolve()
        self.scene: Scene = load_scene(self.repo, name, scenes_root)
        self.pipe: Pipeline = load_pipeline(self.repo, self.scene)
        for stage in self.scene.config.get("params") or {}:   # a misspelt stage's params would be ignored
            if stage not in self.pipe.stages:
                raise SpecError(f"{self.scene.where.at('params', stage)}: params for unknown stage {stage!r}"
                                f"{did_you_mean(stage, self.pipe.stages)}")
        self.profile = profile or self.scene.config.get("profile") or self.pipe.default_profile
        if self.profile not in self.pipe.profiles:
            raise SpecError(f"profile {self.profile!r} is not defined in pipeline.yaml profiles "
                            f"(known: {', '.join(sorted(self.pipe.profiles))})")
        self.folder = RunsFolder(Path(runs_root or os.environ.get("RUNNER_RUNS_DIR") or self.repo / "runs") / name)
        self.keys = CacheKeys(self)
        self.executor = Executor(self)

    def available(self, stage: str) -> bool:
        return module_available(self.pipe.stages[stage])

    def validate(self, stages: list[str] | None = None) -> None:
        """Resolve params of every implemented stage so bad params fail before anything runs."""
        for s in stages or self.pipe.order:
            if self.available(s):
                self.keys.params(s)

    def select(self, only=None, from_=None, until=None, force=None) -> list[str]:
        """Stages in DAG order in ``only``, ``from_`` or downstream, ``until`` or upstream (``force``: only checked)."""
        sel = set(self.pipe.order)
        for flag, names, grow in (("--only", only, lambda s: []), ("--from", from_, self.pipe.downstream),
                                  ("--until", until, self.pipe.upstream), ("--force", force, None)):
            for s in names or []:
                if s not in self.pipe.stages:
                    raise SpecError(f"{flag} {s}: unknown stage{did_you_mean(s, self.pipe.stages)}")
            if names and grow:
                sel &= {x for s in names for x in (s, *grow(s))}
        return [s for s in self.pipe.order if s in sel]

    def input_dir(self, stage: str, name: str) -> Path | None:
        """The published folder ``stage``'s input ``name`` reads (``scene.dir``: the scene's); None if unpublished."""
        ref = self.pipe.stages[stage].inputs[name]
        if ref.stage == SOURCE_STAGE:
            return self.scene.dir
        published = (self.folder.receipt(ref.stage) or {}).get("outputs", {})
        return self.folder.output_dir(ref.stage, ref.output) if ref.output in published else None

    def verdict(self, stage: str, blocked_by: Sequence[str] = ()) -> tuple[StatusRow, KeyParts | None]:
        """The one rule for a stage's state (and key parts): not_implemented; missing or stale, with why, while it
        cannot be keyed (an input from ``blocked_by`` or unpublished), its key or outputs changed; else done."""
        spec, rec = self.pipe.stages[stage], self.folder.receipt(stage) or {}
        row = partial(StatusRow, stage, key=rec.get("key", "")[:12],
                      **{k: rec.get(k) for k in ("duration_s", "finished", "peak_mem_mb")})
        if not self.available(stage):
            return row("not_implemented", f"not implemented yet (no module {spec.target})"), None
        blocked = f"upstream {', '.join(dict.fromkeys(blocked_by))} not done"
        kp, problem = (None, blocked) if blocked_by else self.keys.key_parts(stage)
        if kp is None or not rec:
            return row("stale" if rec else "missing", problem), kp
        if kp.key != rec["key"]:
            return row("stale", "; ".join(self.keys.explain_diff(stage, kp, rec)) or "key changed"), kp
        changed = self.folder.outputs_changed(stage, rec)
        return row("stale" if changed else "done", changed), kp

    def states(self) -> list[StatusRow]:
        """Every stage's state in DAG order; an input from a stage not done blocks (optional: unless unimplemented)."""
        rows: dict[str, StatusRow] = {}
        for s in self.pipe.order:
            up = [(r, rows[r.stage].state) for r in self.pipe.stages[s].inputs.values() if r.stage in rows]
            blocked = [r.stage for r, st in up if st != "done" and not (r.optional and st == "not_implemented")]
            row = rows[s] = self.verdict(s, blocked)[0]
            if row.state != "not_implemented" and (failed := self.folder.failure(s)):
                row.state, row.reason = "failed", failed.get("cause", "")
        return list(rows.values())

    def run_stage(self, stage: str, force: bool = False, before: Iterable[StageResult] = (),
                  on_start: Callable[[], None] = lambda: None) -> StageResult:
        """Run ``stage`` if stale (or forced), calling ``on_start`` first. Skipped when a required input
        comes from a stage that did not run or come from the cache in ``before`` (this run's results)."""
        got = {r.stage: r.state for r in before}
        ins = self.pipe.stages[stage].inputs.values()
        row, kp = self.verdict(stage, [r.stage for r in ins if got.get(r.stage, "ran") not in ("ran", "cached")
                                       and not r.optional])
        if kp is None:   # not implemented, or an input is not there
            return StageResult(stage, row.state if row.state == "not_implemented" else "skipped", row.reason)
        if row.state == "done" and not force:
            return StageResult(stage, "cached", "", row.duration_s or 0.0)
        on_start()
        return self.executor.execute(stage, kp, {s for s, st in got.items() if st == "cached"})
