"""What a stage's cache key is made of, and why it changed: key(stage) = hash(stage id, digest of its code
files, its resolved params as canonical JSON, the content digest of every input artifact and of every file or
folder a string param names)."""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from .context import resolve_param_path
from .errors import SpecError
from .files import canonical_json, file_sha, folder_digest, read_json, text_digest, write_json
from .execute import RunsFolder
from .params import ParamError, build, check_overrides, defaults
from .spec import SOURCE_STAGE, Pipeline, Scene, Where, code_files, load_params_class, module_available


@dataclass
class KeyParts:
    code: str
    code_files: dict[str, str]
    params: dict[str, Any]
    inputs: dict[str, str | None]   # input name -> digest (None = optional and absent)
    key: str                        # text_digest(stage, code, params, inputs)


class CacheKeys:
    def __init__(self, repo: Path, scene: Scene, pipe: Pipeline, profile: str, runs: RunsFolder):
        self.repo, self.scene, self.pipe, self.profile, self.runs = repo, scene, pipe, profile, runs
        self._params: dict[str, dict] = {}
        self._code: dict[str, tuple[str, dict]] = {}

    def params(self, stage: str) -> dict[str, Any]:
        """Resolved, type-checked params: Params defaults < pipeline.yaml < profile < scene.yaml (cached
        on disk by code digest + layers, so a fully cached run does not import every stage)."""
        if stage not in self._params:
            spec, in_scene = self.pipe.stages[stage], self.scene.where.under("params", stage)
            scene_params = (self.scene.config.get("params") or {}).get(stage) or {}
            if not isinstance(scene_params, dict):
                raise SpecError(f"{in_scene.at()}: params.{stage} must be a mapping of param: value")
            in_profile = self.pipe.where.under("profiles", self.profile, stage)
            layers = [(spec.params, spec.where.under("params")),   # each layer's values, where they are written
                      (self.pipe.profiles[self.profile].get(stage) or {}, in_profile), (scene_params, in_scene)]
            cache = (self.runs.root.parent / ".cache" / "params" / f"{stage}-"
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
        cache_path, d = self.runs.root / ".scene_digest.json", "none"
        if self.scene.dir.is_dir():
            cache = read_json(cache_path)
            _, _, new = folder_digest(self.scene.dir, cache if isinstance(cache, dict) else None)
            new.pop("scene.yaml", None)
            d = text_digest(*[f"{k}:{v[2]}" for k, v in sorted(new.items())]) if new else "none"
            if new != cache:
                self.runs.root.mkdir(parents=True, exist_ok=True)
                write_json(cache_path, new)
        return text_digest(canonical_json(cfg), d)

    def input_digest(self, stage: str, iname: str) -> tuple[str | None, str]:
        """(digest or None if absent, problem) of one input, from upstream receipts."""
        ref = self.pipe.stages[stage].inputs[iname]
        if ref.stage == SOURCE_STAGE:
            return self.scene_digest, ""
        up = self.runs.receipt(ref.stage)
        available = module_available(self.pipe.stages[ref.stage])
        if up is None:
            absent = "not run yet" if available else "not implemented yet"
            return None, "" if ref.optional and not available else f"needs {ref.stage}.{ref.output}, which is {absent}"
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
            out.append(f"code changed: {', '.join(_changed(rec.get('code_files', {}), kp.code_files)) or 'stage definition'}")
        old_p, refs = rec.get("params", {}), self.pipe.stages[stage].inputs
        out += [f"param {k}: {json.dumps(old_p.get(k, '<unset>'))} -> {json.dumps(kp.params.get(k, '<unset>'))}"
                for k in _changed(old_p, kp.params)]
        return out + [f"input {k} ({refs[k].label if k in refs else k}) changed content"
                      for k in _changed(rec.get("inputs", {}), kp.inputs)]


def _changed(old: dict, new: dict) -> list[str]:
    """The keys set differently (or on one side only) in ``old`` and ``new``, sorted."""
    return sorted(k for k in old.keys() | new.keys() if k not in old or k not in new or old[k] != new[k])
