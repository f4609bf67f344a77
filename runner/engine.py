"""Plan, cache keys, states, execution in a subprocess, validation and atomic publish.

Layout of a scene's runs folder::

    runs/NAME/<stage>/<output>/...    published outputs (one folder per declared output)
    runs/NAME/<stage>/_stage.json     receipt: key, code/params/input digests, output digests, timings
    runs/NAME/<stage>/log.txt         the stage's log (also kept when it fails)
    runs/NAME/.scratch/<stage>/       where a running stage writes; renamed into place when valid
    runs/NAME/.checkpoints/<stage>/<key>/   survives an interruption of the same key
    runs/NAME/.lock                   one run per scene
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from data_schemas.payload import ArtifactError, check_artifact

from . import __version__
from .digest import canonical_json, folder_digest, fingerprint, file_sha, text_digest
from .errors import RunError, SpecError
from .params import ParamError, build, check_overrides, defaults
from .scene import Scene, load_scene
from .spec import (SOURCE_STAGE, Pipeline, StageSpec, code_files, load_params_class, load_pipeline,
                   module_available, param_error_line)

RECEIPT = "_stage.json"
FAILED = "_failed.json"
VERSION_PKGS = ("numpy", "torch", "pycolmap", "opencv-contrib-python-headless", "onnxruntime", "OpenImageIO",
                "pymeshlab", "scikit-image", "PyWavelets", "scipy", "dask")


def _versions() -> dict[str, str]:
    from importlib import metadata
    out = {"python": platform.python_version(), "runner": __version__}
    for p in VERSION_PKGS:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            pass
    return out


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


@dataclass
class StageResult:
    stage: str
    state: str            # ran | cached | failed | skipped | not_implemented
    message: str = ""
    duration_s: float = 0.0


@dataclass
class KeyParts:
    code: str
    code_files: dict[str, str]
    params: dict[str, Any]
    inputs: dict[str, str | None]   # input name -> digest (None = optional and absent)
    key: str = ""


class SceneRun:
    """Everything about one scene under one pipeline: params, keys, states, execution."""

    def __init__(self, repo: Path, name: str, profile: str | None = None, runs_root: Path | None = None,
                 scenes_root: Path | None = None, pipeline_path: Path | None = None, echo=print):
        self.repo = Path(repo).resolve()
        self.scenes_root = scenes_root
        self.scene: Scene = load_scene(self.repo, name, scenes_root)
        cfg = self.scene.config
        self.pipe: Pipeline = load_pipeline(self.repo, pipeline_path, cfg.get("stages"), self.scene.lines,
                                            self.scene.label, self.scene.dir)
        self.profile = profile or cfg.get("profile") or self.pipe.default_profile
        if self.profile not in self.pipe.profiles:
            raise SpecError(f"profile {self.profile!r} is not defined in pipeline.yaml profiles "
                            f"(known: {', '.join(sorted(self.pipe.profiles))})")
        root = runs_root or Path(os.environ.get("RUNNER_RUNS_DIR", self.repo / "runs"))
        self.runs = Path(root) / name
        self.echo = echo
        self._params: dict[str, dict] = {}
        self._scene_digest: str | None = None
        self._code: dict[str, tuple[str, dict]] = {}
        self.this_run: dict[str, str] = {}   # stage -> ran / cached, for the report's stage table

    # -- params ------------------------------------------------------------------------------
    def _layers(self, spec: StageSpec) -> list[tuple[str, dict]]:
        scene_params = (self.scene.config.get("params") or {}).get(spec.name) or {}
        if not isinstance(scene_params, dict):
            raise SpecError(f"{self.scene.label}: params.{spec.name} must be a mapping of param: value")
        return [("pipeline", spec.params), ("profile", self.pipe.profiles[self.profile].get(spec.name) or {}),
                ("scene", scene_params)]

    def params(self, stage: str) -> dict[str, Any]:
        """Resolved, type-checked params (cached on disk by code digest + overrides, so a fully
        cached run does not import every stage)."""
        if stage in self._params:
            return self._params[stage]
        spec = self.pipe.stages[stage]
        layers = self._layers(spec)
        code, _ = self.code_digest(stage)
        ck = text_digest(code, canonical_json(layers))
        cache = self.runs.parent / ".cache" / "params" / f"{stage}-{ck[:32]}.json"
        hit = _read_json(cache)
        if isinstance(hit, dict) and "resolved" in hit:
            self._params[stage] = hit["resolved"]
            return hit["resolved"]
        try:
            cls = load_params_class(spec)
        except SpecError:
            raise  # already names file:line
        except Exception as e:  # noqa: BLE001 - a stage that does not import is a clear error
            raise SpecError(f"{spec.line('run')}: stage {stage!r}: importing {spec.target} failed: "
                            f"{type(e).__name__}: {e}") from None
        resolved = defaults(cls)
        for layer, values in layers:
            try:
                resolved.update(check_overrides(cls, values, stage))
            except ParamError as e:
                raise SpecError(f"{param_error_line(e, layer, spec, self.pipe, self.profile, self.scene.label, self.scene.lines)}: {e}") from None
        try:
            build(cls, resolved)
        except ParamError as e:
            raise SpecError(f"{spec.line('params')}: {e}") from None
        except Exception as e:  # noqa: BLE001 - Params.__post_init__ validation
            raise SpecError(f"{spec.line('params')}: stage {stage!r}: invalid params: {e}") from None
        cache.parent.mkdir(parents=True, exist_ok=True)
        _write_json(cache, {"resolved": resolved})
        self._params[stage] = resolved
        return resolved

    def available(self, stage: str) -> bool:
        return module_available(self.pipe.stages[stage])

    def validate(self, stages: list[str] | None = None) -> None:
        """Resolve params of every implemented stage so bad params fail before anything runs."""
        for s in stages or self.pipe.order:
            if self.available(s):
                self.params(s)

    # -- digests -----------------------------------------------------------------------------
    def code_digest(self, stage: str) -> tuple[str, dict[str, str]]:
        if stage not in self._code:
            spec = self.pipe.stages[stage]
            files = code_files(spec, self.repo)
            per = {}
            for f in files:
                try:
                    rel = f.resolve().relative_to(self.repo).as_posix()
                except ValueError:
                    rel = str(f)
                per[rel] = file_sha(f)
            extra = canonical_json([spec.kind, spec.target if spec.kind != "file" else "file"])
            self._code[stage] = (text_digest(extra, canonical_json(per)), per)
        return self._code[stage]

    def scene_digest(self) -> str:
        if self._scene_digest is None:
            cfg = {k: v for k, v in self.scene.config.items() if k not in ("params", "profile", "stages")}
            cache_path = self.runs / ".scene_digest.json"
            cache = _read_json(cache_path) if cache_path.exists() else None
            d, fp, new = ("none", {}, {})
            if self.scene.dir.is_dir():
                d, fp, new = folder_digest(self.scene.dir, cache if isinstance(cache, dict) else None)
                new.pop("scene.yaml", None)
                # a folder holding only scene.yaml digests like no folder (its keys are in cfg), so a
                # scene.yaml copy of a built-in scene shares the built-in's upstream cache (bench variants)
                d = text_digest(*[f"{k}:{v[2]}" for k, v in sorted(new.items())]) if new else "none"
                if new != cache:
                    self.runs.mkdir(parents=True, exist_ok=True)
                    _write_json(cache_path, new)
            self._scene_digest = text_digest(canonical_json(cfg), d)
        return self._scene_digest

    def stage_dir(self, stage: str) -> Path:
        return self.runs / stage

    def output_dir(self, stage: str, output: str) -> Path:
        """Where ``stage`` publishes its output ``output`` (whether or not it has run)."""
        return self.stage_dir(stage) / output

    def receipt(self, stage: str) -> dict | None:
        r = _read_json(self.stage_dir(stage) / RECEIPT)
        return r if isinstance(r, dict) and r.get("key") else None

    def outputs_intact(self, stage: str, receipt: dict) -> tuple[bool, str]:
        """Published outputs still match the receipt (fingerprint; content hash when it differs)."""
        for name, o in receipt.get("outputs", {}).items():
            folder = self.stage_dir(stage) / name
            fp = fingerprint(folder)
            if fp == o.get("files"):
                continue
            if not folder.exists():
                return False, f"output {name} is missing"
            d, _, _ = folder_digest(folder)
            if d != o.get("digest"):
                return False, f"output {name} was modified after publishing"
        return True, ""

    def input_digest(self, stage: str, iname: str, fresh: dict[str, dict]) -> tuple[str | None, str]:
        """(digest or None if absent, problem) of one input, from upstream receipts."""
        ref = self.pipe.stages[stage].inputs[iname]
        if ref.stage == SOURCE_STAGE:
            return self.scene_digest(), ""
        up = fresh.get(ref.stage) or self.receipt(ref.stage)
        if up is None:
            if ref.optional and not self.available(ref.stage):
                return None, ""
            why = "not implemented yet" if not self.available(ref.stage) else "not run yet"
            return None, f"needs {ref.stage}.{ref.output}, which is {why}"
        o = up.get("outputs", {}).get(ref.output)
        if o is None:
            return None, f"needs {ref.stage}.{ref.output}, which {ref.stage}'s receipt does not list"
        return o["digest"], ""

    def key_parts(self, stage: str, fresh: dict[str, dict] | None = None) -> tuple[KeyParts | None, str]:
        fresh = fresh or {}
        code, per = self.code_digest(stage)
        params = self.params(stage)
        inputs: dict[str, str | None] = {}
        for iname, ref in self.pipe.stages[stage].inputs.items():
            d, problem = self.input_digest(stage, iname, fresh)
            if problem:
                if ref.optional:
                    d = None
                else:
                    return None, problem
            inputs[iname] = d
        for pname, digest in self.param_file_digests(params).items():   # model files, pretrained folders
            inputs[f"param:{pname}"] = digest
        kp = KeyParts(code, per, params, inputs)
        kp.key = text_digest(stage, code, canonical_json(params), canonical_json(inputs))
        return kp, ""

    def param_file_digests(self, params: dict[str, Any]) -> dict[str, str]:
        """Content digests of files or folders that string params name (ONNX models, pretrained
        weights, extra depth folders), so replacing such a file reruns the stage. Paths resolve
        against the scene folder first, then the repository."""
        out: dict[str, str] = {}
        for k, v in params.items():
            vals = v if isinstance(v, list) else [v]
            for i, x in enumerate(vals):
                if not isinstance(x, str) or not x or len(x) > 4096 or "\n" in x:
                    continue
                for base in (self.scene.dir, self.repo):
                    p = Path(x) if Path(x).is_absolute() else base / x
                    try:
                        exists = p.exists() and p.resolve() != base.resolve()
                    except OSError:
                        exists = False
                    if exists:
                        d, _, _ = folder_digest(p)
                        out[k if len(vals) == 1 else f"{k}[{i}]"] = d
                        break
        return out

    # -- states ------------------------------------------------------------------------------
    def states(self) -> list[dict]:
        """done / stale / missing / failed / not_implemented per stage, in DAG order."""
        rows = []
        state_of: dict[str, str] = {}
        for s in self.pipe.order:
            rec = self.receipt(s)
            failed = _read_json(self.stage_dir(s) / FAILED)
            row = {"stage": s, "state": "", "reason": "", "key": (rec or {}).get("key", "")[:12],
                   "duration_s": (rec or {}).get("duration_s"), "finished": (rec or {}).get("finished"),
                   "peak_mem_mb": (rec or {}).get("peak_mem_mb")}
            if not self.available(s):
                row["state"], row["reason"] = "not_implemented", f"module {self.pipe.stages[s].target} not found"
            else:
                ups = [r.stage for r in self.pipe.stages[s].inputs.values() if r.stage != SOURCE_STAGE
                       and not (r.optional and state_of.get(r.stage) == "not_implemented")]
                bad_up = list(dict.fromkeys(u for u in ups if state_of.get(u) != "done"))
                kp, problem = (None, "") if bad_up else self.key_parts(s)
                if failed and (not rec or failed.get("time", 0) > rec.get("finished_ts", 0)):
                    row["state"], row["reason"] = "failed", failed.get("cause", "")
                elif rec is None:
                    row["state"] = "missing"
                    row["reason"] = f"upstream {', '.join(bad_up)} not done" if bad_up else problem
                elif bad_up:
                    row["state"], row["reason"] = "stale", f"upstream {', '.join(bad_up)} not done"
                elif kp is None:
                    row["state"], row["reason"] = "stale", problem
                elif kp.key != rec["key"]:
                    row["state"], row["reason"] = "stale", "; ".join(self.explain_diff(s, kp, rec)) or "key changed"
                else:
                    ok, why = self.outputs_intact(s, rec)
                    row["state"], row["reason"] = ("done", "") if ok else ("stale", why)
            state_of[s] = row["state"]
            rows.append(row)
        return rows

    def explain_diff(self, stage: str, kp: KeyParts, rec: dict) -> list[str]:
        out = []
        if kp.code != rec.get("code_digest"):
            old = rec.get("code_files", {})
            changed = sorted(f for f in set(old) | set(kp.code_files) if old.get(f) != kp.code_files.get(f))
            out.append(f"code changed: {', '.join(changed) or 'stage definition'}")
        old_p = rec.get("params", {})
        for k in sorted(set(old_p) | set(kp.params)):
            if old_p.get(k, "<unset>") != kp.params.get(k, "<unset>"):
                out.append(f"param {k}: {json.dumps(old_p.get(k, '<unset>'))} -> {json.dumps(kp.params.get(k, '<unset>'))}")
        old_i = rec.get("inputs", {})
        for k in sorted(set(old_i) | set(kp.inputs)):
            if old_i.get(k) != kp.inputs.get(k):
                ref = self.pipe.stages[stage].inputs.get(k)
                src = ref.label if ref else k
                out.append(f"input {k} ({src}) changed content")
        return out

    # -- selection ---------------------------------------------------------------------------
    def select(self, only=None, from_=None, until=None) -> list[str]:
        names = set(self.pipe.order)
        for flag, v in (("--only", only), ("--from", from_), ("--until", until)):
            for s in (v or []):
                if s not in self.pipe.stages:
                    from .params import did_you_mean
                    raise SpecError(f"{flag} {s}: unknown stage{did_you_mean(s, self.pipe.stages)}")
        sel = set(names)
        if only:
            sel = set(only)
        if from_:
            f = set()
            for s in from_:
                f |= {s} | self.pipe.downstream(s)
            sel &= f
        if until:
            u = set()
            for s in until:
                u |= {s} | self.pipe.upstream(s)
            sel &= u
        return [s for s in self.pipe.order if s in sel]

    # -- execution ---------------------------------------------------------------------------
    def run_stage(self, stage: str, force: bool = False, fresh: dict[str, dict] | None = None,
                  selected: bool = True) -> StageResult:
        """Run one stage if stale (or forced); returns what happened."""
        spec = self.pipe.stages[stage]
        if not self.available(stage):
            return StageResult(stage, "not_implemented", f"not implemented yet (no module {spec.target})")
        kp, problem = self.key_parts(stage, fresh)
        if kp is None:
            return StageResult(stage, "skipped", problem)
        rec = self.receipt(stage)
        if rec and rec["key"] == kp.key and not force:
            ok, _ = self.outputs_intact(stage, rec)
            if ok:
                return StageResult(stage, "cached", "", rec.get("duration_s", 0.0))
        return self._execute(stage, kp)

    def _input_paths(self, stage: str, kp: KeyParts) -> dict[str, str | None]:
        out = {}
        for iname, ref in self.pipe.stages[stage].inputs.items():
            if ref.stage == SOURCE_STAGE:
                out[iname] = str(self.scene.dir)
            elif kp.inputs.get(iname) is None:
                out[iname] = None
            else:
                out[iname] = str(self.output_dir(ref.stage, ref.output))
        return out

    def _execute(self, stage: str, kp: KeyParts) -> StageResult:
        spec = self.pipe.stages[stage]
        scratch = self.runs / ".scratch" / stage
        if scratch.exists():
            shutil.rmtree(scratch)
        scratch.mkdir(parents=True)
        ck = self.runs / ".checkpoints" / stage / kp.key[:16]
        ck.mkdir(parents=True, exist_ok=True)
        log_path = scratch / "log.txt"
        result_path = scratch / "_result.json"
        receipts = {s: {**r, "state": "done", "cache_hit": self.this_run.get(s) == "cached"}
                    for s in self.pipe.order if (r := self.receipt(s))}
        job = {
            "repo": str(self.repo), "stage": stage, "kind": spec.kind,
            "target": str(spec.target) if spec.kind == "file" else spec.target,
            "params": kp.params, "inputs": self._input_paths(stage, kp),
            "outputs": {o: str(scratch / o) for o in spec.outputs}, "checkpoint_dir": str(ck),
            "scene": {"name": self.scene.name, "dir": str(self.scene.dir), "config": self.scene.config,
                      "profile": self.profile},
            "gpu": bool(spec.resources.get("gpu")), "log": str(log_path), "result": str(result_path),
            "receipts": receipts,
        }
        job_path = scratch / "_job.json"
        _write_json(job_path, job)
        before = self._snapshot_outside(stage)
        start, t0 = time.time(), time.monotonic()
        env = dict(os.environ)
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")   # spinning OpenMP threads stall when cores are shared
        code_root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([code_root, str(self.repo)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        proc = subprocess.Popen([sys.executable, "-m", "runner.worker", str(job_path)], cwd=str(self.repo),
                                env=env, preexec_fn=_die_with_parent)
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except KeyboardInterrupt:
            proc.kill()
            proc.wait()
            raise
        proc.returncode = os.waitstatus_to_exitcode(status)
        duration = time.monotonic() - t0
        peak_mb = usage.ru_maxrss / 1024.0
        res = _read_json(result_path) or {}
        cause = None
        if proc.returncode != 0 or not res.get("ok"):
            cause = res.get("cause") or (f"killed by signal {-proc.returncode}" if proc.returncode < 0
                                         else f"exited with code {proc.returncode}")
        else:
            after = self._snapshot_outside(stage)
            if after != before:
                changed = sorted(set(after.items()) ^ set(before.items()))
                cause = f"wrote outside its output folders: {changed[0][0]}; a stage may only write to ctx.output(...)"
                for rel in set(after) - set(before):   # files it created there are removed again
                    (self.runs / rel.split("/", 2)[2]).unlink(missing_ok=True)
        if cause is None:
            for oname, schema in spec.outputs.items():
                folder = scratch / oname
                if not folder.exists():
                    cause = f"exited 0 without writing its output {oname!r} ({schema})"
                    break
                try:
                    check_artifact(folder, schema, f"{stage}.{oname}")
                except ArtifactError as e:
                    cause = str(e)
                    break
        if cause is not None:
            return self._fail(stage, kp, cause, log_path, duration)
        try:
            outputs = {}
            for oname, schema in spec.outputs.items():
                d, fp, _ = folder_digest(scratch / oname)
                outputs[oname] = {"schema": schema, "digest": d, "files": fp}
            for junk in (job_path, result_path):
                junk.unlink(missing_ok=True)
            receipt = {
                "stage": stage, "key": kp.key, "code_digest": kp.code, "code_files": kp.code_files,
                "params": kp.params, "inputs": kp.inputs,
                "input_refs": {k: r.label for k, r in spec.inputs.items()}, "outputs": outputs,
                "versions": _versions(), "start": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(start)),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "finished_ts": time.time(),
                "duration_s": round(duration, 3), "peak_mem_mb": round(peak_mb, 1), "profile": self.profile,
                "scene": self.scene.name, "host": platform.node(), "resources": spec.resources,
                "extra": res.get("extra", {}),
            }
            _write_json(scratch / RECEIPT, receipt)
            self._publish(stage, scratch)
            shutil.rmtree(self.runs / ".checkpoints" / stage, ignore_errors=True)
        except OSError as e:  # disk full or unwritable runs/: nothing is published
            why = "disk full" if e.errno == 28 else "could not write"
            return self._fail(stage, kp, f"{why} while publishing ({e.filename or e}); free space and rerun", log_path, duration)
        return StageResult(stage, "ran", "", duration)

    def _snapshot_outside(self, stage: str) -> dict:
        """Fingerprint of the scene's published stages (not scratch/checkpoints) to catch stray writes."""
        snap = {}
        if self.runs.is_dir():
            for d in self.runs.iterdir():
                if d.name.startswith(".") or not d.is_dir():
                    continue
                for rel, v in fingerprint(d).items():
                    snap[f"runs/{self.scene.name}/{d.name}/{rel}"] = tuple(v)
        return snap

    def _publish(self, stage: str, scratch: Path) -> None:
        final = self.stage_dir(stage)
        trash = self.runs / ".trash" / f"{stage}-{os.getpid()}-{time.monotonic_ns()}"
        if final.exists():
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.rename(final, trash)          # a kill here leaves no stage folder: 'missing', rerun
        if os.environ.get("RUNNER_TEST_PUBLISH_PAUSE"):   # lets the kill soak hit mid-publish
            time.sleep(float(os.environ["RUNNER_TEST_PUBLISH_PAUSE"]))
        os.rename(scratch, final)
        _fsync_dir(final.parent)
        if trash.exists():
            shutil.rmtree(trash, ignore_errors=True)

    def _fail(self, stage: str, kp: KeyParts, cause: str, log_path: Path, duration: float) -> StageResult:
        d = self.stage_dir(stage)
        d.mkdir(parents=True, exist_ok=True)
        if log_path.exists():
            shutil.copyfile(log_path, d / "log.txt")
        _write_json(d / FAILED, {"stage": stage, "key": kp.key, "cause": cause, "time": time.time()})
        shutil.rmtree(log_path.parent, ignore_errors=True)
        return StageResult(stage, "failed", cause, duration)

    def clean(self, stage: str | None = None) -> list[str]:
        removed = []
        targets = [self.stage_dir(stage)] if stage else [self.runs]
        if stage:
            targets += [self.runs / ".scratch" / stage, self.runs / ".checkpoints" / stage]
        for t in targets:
            if t.exists():
                shutil.rmtree(t)
                removed.append(str(t))
        return removed


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def _die_with_parent() -> None:
    """In the child: get SIGKILL when the runner dies, so a killed run leaves no orphan writing."""
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class RunSummary:
    results: list[StageResult] = field(default_factory=list)

    @property
    def failed(self) -> list[StageResult]:
        return [r for r in self.results if r.state == "failed"]
