"""One scene under one pipeline: ``SceneRun`` plans; ``Executor`` (a stage in a subprocess) and ``RunsFolder``
(receipts, publish by rename; execute.py) do the rest. key(stage) = hash(stage id, digest of its code files, its
resolved params as canonical JSON, the content digest of every input artifact and of every file or folder a string
param names); ``verdict`` is the one rule for a stage's state that status, run and explain tell."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import cached_property, partial
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from .context import SpecError, resolve_param_path
from .execute import Executor, RunsFolder, StageResult
from .files import canonical_json, file_sha, folder_digest, read_json, text_digest, write_json
from .spec import (SOURCE_STAGE, ParamError, Pipeline, Scene, Where, build, check_overrides, code_files, defaults,
                   did_you_mean, load_params_class, load_pipeline, load_scene, module_available)


@dataclass
class KeyParts:
    code: str
    code_files: dict[str, str]
    params: dict[str, Any]
    inputs: dict[str, str | None]   # input name -> digest (None = optional and absent)
    key: str                        # text_digest(stage, code, params, inputs)


@dataclass
class StatusRow:
    """A stage's state against its receipt, one line of ``runner status``: not_implemented, missing (never
    published), stale or done, with why; failed (in status) when its last run failed after the receipt."""
    stage: str
    state: str = ""
    reason: str = ""
    key: str = ""                        # the receipt's key, 12 hex digits
    duration_s: float | None = None
    finished: str | None = None
    peak_mem_mb: float | None = None


class SceneRun:
    def __init__(self, repo: Path, name: str, profile: str | None = None, runs_root: Path | None = None,
                 scenes_root: Path | None = None):
        self.repo = Path(repo).resolve()
        self.scene: Scene = load_scene(self.repo, name, scenes_root)
        self.pipe: Pipeline = load_pipeline(self.repo, self.scene)
        self.profile = profile or self.scene.config.get("profile") or self.pipe.default_profile
        if self.profile not in self.pipe.profiles:
            raise SpecError(f"profile {self.profile!r} is not defined in pipeline.yaml profiles "
                            f"(known: {', '.join(sorted(self.pipe.profiles))})")
        root = runs_root or Path(os.environ.get("RUNNER_RUNS_DIR", self.repo / "runs"))
        self.runs = Path(root) / name
        self.folder = RunsFolder(self.runs)
        self.executor = Executor(self.repo, self.scene, self.pipe, self.profile, self.folder)
        self._params: dict[str, dict] = {}
        self._code: dict[str, tuple[str, dict]] = {}
        f = self.folder   # its answers, under the names the CLI, bench and tests use
        self.stage_dir, self.receipt, self.output_dir, self.clean = f.stage_dir, f.receipt, f.output_dir, f.clean

    def available(self, stage: str) -> bool:
        return module_available(self.pipe.stages[stage])

    def validate(self, stages: list[str] | None = None) -> None:
        """Resolve params of every implemented stage so bad params fail before anything runs."""
        for s in stages or self.pipe.order:
            if self.available(s):
                self.params(s)

    def select(self, only=None, from_=None, until=None) -> list[str]:
        """Stages in DAG order that are in ``only``, ``from_`` or downstream, ``until`` or upstream (each given)."""
        sel = set(self.pipe.order)
        for flag, names, grow in (("--only", only, lambda s: []), ("--from", from_, self.pipe.downstream),
                                  ("--until", until, self.pipe.upstream)):
            for s in names or []:
                if s not in self.pipe.stages:
                    raise SpecError(f"{flag} {s}: unknown stage{did_you_mean(s, self.pipe.stages)}")
            if names:
                sel &= {x for s in names for x in (s, *grow(s))}
        return [s for s in self.pipe.order if s in sel]

    def input_dir(self, stage: str, name: str) -> Path | None:
        """The published folder ``stage``'s input ``name`` reads (the scene folder for ``scene.dir``); None if
        unpublished."""
        ref = self.pipe.stages[stage].inputs[name]
        if ref.stage == SOURCE_STAGE:
            return self.scene.dir
        return self.output_dir(ref.stage, ref.output) if self.receipt(ref.stage) else None

    # -- the cache key ------------------------------------------------------------------------
    def params(self, stage: str) -> dict[str, Any]:
        """Resolved, type-checked params: Params defaults < pipeline.yaml < profile < scene.yaml (cached
        on disk by code digest + layers, so a fully cached run does not import every stage)."""
        if stage not in self._params:
            spec, in_scene = self.pipe.stages[stage], self.scene.where.under("params", stage)
            scene_params = (self.scene.config.get("params") or {}).get(stage) or {}   # check_overrides checks it
            in_profile = self.pipe.where.under("profiles", self.profile, stage)
            layers = [(spec.params, spec.where.under("params")),   # each layer's values, where they are written
                      (self.pipe.profiles[self.profile].get(stage) or {}, in_profile), (scene_params, in_scene)]
            cache = (self.runs.parent / ".cache" / "params" / f"{stage}-"
                     f"{text_digest(self.code_digest(stage)[0], canonical_json([v for v, _ in layers]))[:32]}.json")
            hit = read_json(cache)
            self._params[stage] = hit["resolved"] if isinstance(hit, dict) and "resolved" in hit \
                else self._resolve(stage, layers, cache)
        return self._params[stage]

    def _resolve(self, stage: str, layers: list[tuple[dict, Where]], cache: Path) -> dict[str, Any]:
        spec = self.pipe.stages[stage]
        try:
            cls = load_params_class(spec)
        except Exception as e:  # noqa: BLE001 - a stage that does not import is a clear error
            raise SpecError(f"{spec.where.at('run')}: stage {stage!r}: importing {spec.target} failed: "
                            f"{type(e).__name__}: {e}") from None
        resolved = defaults(cls)
        for values, where in layers:
            try:
                resolved.update(check_overrides(cls, values, stage))
            except ParamError as e:
                raise SpecError(f"{where.at(e.key)}: {e}") from None
        try:
            build(cls, resolved)
        except ParamError as e:
            raise SpecError(f"{spec.where.at('params')}: {e}") from None
        except Exception as e:  # noqa: BLE001 - Params.__post_init__ validation
            raise SpecError(f"{spec.where.at('params')}: stage {stage!r}: invalid params: {e}") from None
        cache.parent.mkdir(parents=True, exist_ok=True)
        write_json(cache, {"resolved": resolved})
        return resolved

    def code_digest(self, stage: str) -> tuple[str, dict[str, str]]:
        if stage not in self._code:
            spec = self.pipe.stages[stage]
            per = {(r.relative_to(self.repo).as_posix() if (r := f.resolve()).is_relative_to(self.repo) else str(f)):
                   file_sha(f) for f in code_files(spec, self.repo)}
            extra = canonical_json([spec.kind, spec.target if spec.kind != "file" else "file"])
            self._code[stage] = (text_digest(extra, canonical_json(per)), per)
        return self._code[stage]

    @cached_property
    def scene_digest(self) -> str:
        """The scene folder's content (scene.yaml's keys count through the config, not the file, so
        a scene.yaml copy of a built-in scene shares the built-in's upstream cache)."""
        cfg = {k: v for k, v in self.scene.config.items() if k not in ("params", "profile", "stages")}
        cache_path, d = self.runs / ".scene_digest.json", "none"
        if self.scene.dir.is_dir():
            cache = read_json(cache_path)
            _, _, new = folder_digest(self.scene.dir, cache if isinstance(cache, dict) else None)
            new.pop("scene.yaml", None)
            d = text_digest(*[f"{k}:{v[2]}" for k, v in sorted(new.items())]) if new else "none"
            if new != cache:
                self.runs.mkdir(parents=True, exist_ok=True)
                write_json(cache_path, new)
        return text_digest(canonical_json(cfg), d)

    def input_digest(self, stage: str, iname: str) -> tuple[str | None, str]:
        """(digest or None if absent, problem) of one input, from upstream receipts."""
        ref = self.pipe.stages[stage].inputs[iname]
        if ref.stage == SOURCE_STAGE:
            return self.scene_digest, ""
        if (up := self.receipt(ref.stage)) is None:
            absent = "not run yet" if self.available(ref.stage) else "not implemented yet"
            return None, f"needs {ref.stage}.{ref.output}, which is {absent}"
        o = up.get("outputs", {}).get(ref.output)
        if o is None:
            return None, f"needs {ref.stage}.{ref.output}, which {ref.stage}'s receipt does not list"
        return o["digest"], ""

    def param_file_digests(self, params: dict[str, Any]) -> dict[str, str]:
        """Content digests of the files or folders string params name, so replacing such a file reruns the stage."""
        out: dict[str, str] = {}
        for k, v in params.items():
            vals = v if isinstance(v, list) else [v]
            for i, x in enumerate(vals):
                if isinstance(x, str) and x and len(x) <= 4096 and "\n" not in x:
                    p = resolve_param_path(x, self.scene.dir, self.repo)
                    if p is not None:
                        out[k if len(vals) == 1 else f"{k}[{i}]"] = folder_digest(p)[0]
        return out

    def key_parts(self, stage: str) -> tuple[KeyParts | None, str]:
        code, per = self.code_digest(stage)
        params = self.params(stage)
        inputs: dict[str, str | None] = {}
        for iname, ref in self.pipe.stages[stage].inputs.items():
            d, problem = self.input_digest(stage, iname)
            if problem and not ref.optional:
                return None, problem
            inputs[iname] = None if problem else d
        inputs.update({f"param:{k}": d for k, d in self.param_file_digests(params).items()})
        key = text_digest(stage, code, canonical_json(params), canonical_json(inputs))
        return KeyParts(code, per, params, inputs, key), ""

    def explain_diff(self, stage: str, kp: KeyParts, rec: dict) -> list[str]:
        """Why ``kp`` differs from the receipt ``rec``: code files, params and inputs, one line each."""
        out = []
        if kp.code != rec.get("code_digest"):
            files = _changed(rec.get("code_files", {}), kp.code_files)
            out.append(f"code changed: {', '.join(files) or 'stage definition'}")
        old_p, refs = rec.get("params", {}), self.pipe.stages[stage].inputs
        out += [f"param {k}: {json.dumps(old_p.get(k, '<unset>'))} -> {json.dumps(kp.params.get(k, '<unset>'))}"
                for k in _changed(old_p, kp.params)]
        return out + [f"input {k} ({refs[k].label if k in refs else k}) changed content"
                      for k in _changed(rec.get("inputs", {}), kp.inputs)]

    # -- state and running --------------------------------------------------------------------
    def verdict(self, stage: str, blocked_by: Sequence[str] = ()) -> tuple[StatusRow, KeyParts | None]:
        """The one rule for a stage's state (and its key parts): not_implemented without its code; missing or
        stale, with why, while it cannot be keyed (an input from a stage in ``blocked_by``, or unpublished
        upstream); stale when its receipt stands for another key or its outputs changed after publishing; else done."""
        spec, rec = self.pipe.stages[stage], self.receipt(stage) or {}
        row = partial(StatusRow, stage, key=rec.get("key", "")[:12],
                      **{k: rec.get(k) for k in ("duration_s", "finished", "peak_mem_mb")})
        if not self.available(stage):
            return row("not_implemented", f"not implemented yet (no module {spec.target})"), None
        if blocked_by:
            kp, problem = None, f"upstream {', '.join(dict.fromkeys(blocked_by))} not done"
        else:
            kp, problem = self.key_parts(stage)
        if kp is None or not rec:
            return row("stale" if rec else "missing", problem), kp
        if kp.key != rec["key"]:
            return row("stale", "; ".join(self.explain_diff(stage, kp, rec)) or "key changed"), kp
        changed = self.folder.outputs_changed(stage, rec)
        return row("stale" if changed else "done", changed), kp

    def states(self) -> list[StatusRow]:
        """The state of every stage, in DAG order (an input from a stage not done blocks, an optional one
        unless that stage is not implemented)."""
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
        receipts = {s: {**r, "state": "done", "cache_hit": got.get(s) == "cached"}   # for the report's stage table
                    for s in self.pipe.order if (r := self.receipt(s))}
        return self.executor.execute(stage, kp, receipts)


def _changed(old: dict, new: dict) -> list[str]:
    """The keys set differently (or on one side only) in ``old`` and ``new``, sorted."""
    return sorted(k for k in old.keys() | new.keys() if k not in old or k not in new or old[k] != new[k])
