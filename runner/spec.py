"""What a user writes, validated before anything runs: pipeline.yaml (the DAG), scene.yaml and the
built-in scenes (runner/builtin_scenes.yaml). YAML is loaded safely with the line of every key, so
every error names ``file:LINE`` and the fix. Stage params are checked against the stage's frozen ``Params``
dataclass (CacheKeys.params layers them): unknown keys refused with "did you mean", values type-checked (int,
float, bool, str, ``X | None``, ``Literal``, ``tuple``/``list``) and normalised to canonical JSON values."""
from __future__ import annotations

import ast
import contextlib
import dataclasses
import difflib
import graphlib
import importlib
import importlib.util
import inspect
import re
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Union, get_args, get_origin

import yaml

from .context import SpecError, within

_PLAIN_TAGS = {"tag:yaml.org,2002:map", "tag:yaml.org,2002:seq", "tag:yaml.org,2002:omap"}


@dataclass(frozen=True)
class Where:
    """A YAML file as errors name it, the line of every key path in it, and the key path a part of it
    starts at: ``Where("scene.yaml", lines).at("params", "sdf")`` is ``"scene.yaml:12"``."""
    label: str
    lines: dict[tuple, int] = field(default_factory=dict, repr=False)
    base: tuple = ()

    def at(self, *path) -> str:
        """``label:LINE`` of the deepest known prefix of ``base + path`` ('?' for LINE when none)."""
        p = self.base + path
        while p and p not in self.lines:
            p = p[:-1]
        return f"{self.label}:{self.lines.get(p, '?')}"

    def under(self, *path) -> Where:
        return Where(self.label, self.lines, self.base + path)


def load_yaml(path: Path, label: str) -> tuple[Any, Where]:
    """Parse ``path`` safely, with the line of every key path (e.g. ("stages", "depth", "inputs")); refuse
    Python-object tags, merge keys, duplicate and non-string keys with ``label:LINE``."""
    loader = yaml.SafeLoader(Path(path).read_text())
    lines: dict[tuple, int] = {}

    def refuse(n: yaml.Node, what: str) -> SpecError:
        return SpecError(f"{label}:{n.start_mark.line + 1}: {what}")

    def scalar(n: yaml.Node) -> Any:
        if not isinstance(n, yaml.ScalarNode):
            raise refuse(n, "a key must be a plain scalar")
        try:
            return loader.construct_object(n, deep=True)
        except yaml.constructor.ConstructorError:
            raise refuse(n, f"YAML tag {n.tag!r} is not allowed (only plain safe YAML; remove the tag)") from None

    def conv(n: yaml.Node, p: tuple) -> Any:
        lines.setdefault(p, n.start_mark.line + 1)
        if isinstance(n, yaml.ScalarNode):
            return scalar(n)
        if n.tag not in _PLAIN_TAGS:
            raise refuse(n, f"YAML tag {n.tag!r} is not allowed (only plain safe YAML; remove the tag)")
        if isinstance(n, yaml.SequenceNode):
            return [conv(v, p + (i,)) for i, v in enumerate(n.value)]
        out: dict = {}
        for k, v in n.value:
            if k.tag == "tag:yaml.org,2002:merge":
                raise refuse(k, "YAML merge keys (<<) are not supported; write the keys out")
            key = scalar(k)
            if not isinstance(key, str):
                raise refuse(k, f"key {key!r} must be a string")
            if key in out:
                raise refuse(k, f"duplicate key {key!r}; keep one")
            lines[p + (key,)] = k.start_mark.line + 1
            out[key] = conv(v, p + (key,))
        return out

    try:
        node = loader.get_single_node()
        return (None if node is None else conv(node, ())), Where(label, lines)
    except yaml.YAMLError as e:   # a syntax error (tags and keys are refused above, with their line)
        mark = getattr(e, "problem_mark", None)
        raise SpecError(f"{label}:{mark.line + 1 if mark else '?'}: invalid YAML: {getattr(e, 'problem', e)}; "
                        "fix the syntax") from None
    finally:
        loader.dispose()


SCENE_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")
BUILTINS = "runner/builtin_scenes.yaml"
SCENE_KEYS = {
    "source", "poses", "cameras", "masks", "gt_mesh", "gt_cameras", "profile", "params", "stages",
    "bounds", "intrinsics", "camera_model", "gt_depth", "dtu_crop", "description",
    # synthetic scenes (the built-in renderer: a built-in object, or your own mesh file)
    "object", "mesh", "up", "elevation", "views", "resolution", "seed", "distractors", "background",
}
PATH_KEYS = ("cameras", "masks", "gt_mesh", "gt_cameras", "gt_depth", "mesh")


@dataclass
class Scene:
    name: str
    dir: Path
    config: dict[str, Any]
    where: Where = Where("scene.yaml")   # the file the config comes from, as errors name it


def load_scene(repo: Path, name: str, scenes_root: Path | None = None) -> Scene:
    """Resolve a scene by name and validate its scene.yaml keys and paths."""
    if not isinstance(name, str) or not SCENE_NAME_RE.match(name):
        raise SpecError(f"scene name {name!r}: use letters, digits, '-' and '_' only (no '/', '..' or spaces)")
    root = scenes_root or repo / "scenes"
    sdir = root / name
    if (sdir / "scene.yaml").is_file():
        data, where = load_yaml(sdir / "scene.yaml", f"scenes/{name}/scene.yaml")
    else:
        builtins, bwhere = load_yaml(repo / BUILTINS, BUILTINS) if (repo / BUILTINS).is_file() else ({}, None)
        builtins = builtins or {}
        if name in builtins:
            data, where = builtins[name], bwhere.under(name)
        elif (sdir / "images").is_dir():
            data, where = {}, Where(f"scenes/{name}/scene.yaml")
        else:
            known = sorted([*builtins, *(p.name for p in root.glob("*") if p.is_dir())])   # no folder: no names
            raise SpecError(f"scene {name!r}: no scenes/{name}/images/ folder, scenes/{name}/scene.yaml or built-in "
                            f"scene of that name{did_you_mean(name, known)}; put photos in scenes/{name}/images/")
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise SpecError(f"{where.label}:1: a scene.yaml must be a mapping of keys (source, poses, params, ...)")
    for k in data:
        if k not in SCENE_KEYS:
            raise SpecError(f"{where.at(k)}: unknown key {k!r}{did_you_mean(k, SCENE_KEYS)}")
    for k in PATH_KEYS:
        rel = data.get(k)
        if rel is not None and (not isinstance(rel, str) or Path(rel).is_absolute() or within(sdir, rel) is None):
            raise SpecError(f"{where.at(k)}: {k}: {rel!r} points outside the scene folder; "
                            f"use a path relative to scenes/{name}/ that stays inside it")
    if "params" in data and not isinstance(data["params"], dict):
        raise SpecError(f"{where.at('params')}: params must map stage -> {{param: value}}")
    return Scene(name, sdir, data, where)


TOP_KEYS = {"version", "default_profile", "stages", "profiles"}
STAGE_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
SOURCE_STAGE = "scene"          # pseudo-stage: the scene folder, whose one output is scene.dir
STAGE_KEYS = {  # key: (type, what a value must be)
    "run": (str, "a module path or ./file.py"),
    "command": (list, "a list of strings (argv, no shell string), e.g. [python, x.py, '{in.images}', '{out.images}']"),
    "description": (str, "a string"), "code": (list, "a list of paths whose code is part of the key"),
    "inputs": (dict, "a mapping name: stage.output"), "outputs": (dict, "a mapping name: schema"),
    "params": (dict, "a mapping"), "resources": (dict, "a mapping, e.g. {cpus: 2, gpu: 1}"),
}


@dataclass(frozen=True)
class InputRef:
    stage: str
    output: str
    optional: bool

    @property
    def label(self) -> str:
        return f"{self.stage}.{self.output}" + ("?" if self.optional else "")


@dataclass
class StageSpec:
    name: str
    kind: str                   # "module" | "file" | "command"
    target: Any                 # module name, file Path, or argv list
    description: str
    inputs: dict[str, InputRef]
    outputs: dict[str, str]     # output name -> schema name
    params: dict[str, Any]      # the pipeline.yaml (or scene.yaml) layer
    resources: dict[str, Any]
    where: Where                # this stage's entry in pipeline.yaml or scene.yaml
    code: list[str] = field(default_factory=list)


@dataclass
class Pipeline:
    stages: dict[str, StageSpec]
    order: list[str]                # DAG (topological) order
    profiles: dict[str, dict]
    where: Where                    # pipeline.yaml, where the profiles are
    default_profile: str

    def upstream(self, name: str) -> list[str]:
        """The stages ``name`` reads from, directly or not, in DAG order."""
        direct = {r.stage for r in self.stages[name].inputs.values() if r.stage != SOURCE_STAGE}
        up = direct.union(*map(self.upstream, direct))
        return [s for s in self.order if s in up]

    def downstream(self, name: str) -> list[str]:
        """The stages that read from ``name``, directly or not, in DAG order."""
        return [s for s in self.order if name in self.upstream(s)]

    def unaffected(self, changed: Iterable[str]) -> list[str]:
        """The stages, in DAG order, that neither are in ``changed`` nor read (directly or not) from one."""
        hit = {h for s in changed if s in self.stages for h in (s, *self.downstream(s))}
        return [s for s in self.order if s not in hit]


def _find_spec(target: str):
    with contextlib.suppress(ModuleNotFoundError, ValueError):
        return importlib.util.find_spec(target)
    return None


def module_available(spec: StageSpec) -> bool:
    """Whether the code of a stage exists (module importable by spec / file present)."""
    if spec.kind == "module":
        return _find_spec(spec.target) is not None
    return Path(spec.target).is_file() if spec.kind == "file" else True


def code_files(spec: StageSpec, repo: Path) -> list[Path]:
    """Source files whose digest is part of the stage's cache key: the stage's module (its whole
    package), the stages/common modules it imports, and the files its ``code:`` names."""
    files: list[Path] = []
    if spec.kind == "command":
        files += [p for a in spec.target if "{" not in a and (p := repo / a).is_file()]
    elif spec.kind == "file":
        files.append(Path(spec.target))
    elif (ms := _find_spec(spec.target)) is not None and ms.origin:
        origin = Path(ms.origin)
        pkg = origin.name == "__init__.py"
        files += sorted(p for p in origin.parent.rglob("*.py") if "__pycache__" not in p.parts) if pkg else [origin]
        if (common := origin.parents[1 if pkg else 0] / "common").is_dir():
            files += _common_deps(files, common)
    for extra in spec.code:
        p = repo / extra
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    return list({f.resolve(): f for f in files}.values())


def _common_deps(files: list[Path], common: Path) -> list[Path]:
    """The stages/common modules that ``files`` import, transitively (so editing one shared helper
    reruns only the stages that use it)."""
    seen: set[Path] = set()
    todo = list(files)
    while todo:
        f = todo.pop()
        try:
            tree = ast.parse(f.read_text())
        except (OSError, SyntaxError):
            continue
        # every imported name, dotted in full (a relative import inside common/ starts at "common")
        dotted = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        dotted += [".".join(filter(None, ("common" if n.level and f.parent == common else "", n.module, a.name)))
                   for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names]
        names = {m[1] for d in dotted if (m := re.search(r"(?:^|\.)common\.(\w+)", d))}
        new = [p for n in names if (p := common / f"{n}.py").is_file() and p not in seen]
        seen.update(new)
        todo += new
    return sorted(seen)


def _parse_stage(name: str, raw: Any, where: Where, root: Path) -> StageSpec:
    """One stage entry, at ``where``; ``root`` is the folder a ``run: file.py`` is relative to."""
    at = where.at
    if not STAGE_NAME_RE.match(name):
        raise SpecError(f"{at()}: stage name {name!r} must be letters, digits and _")
    if not isinstance(raw, dict):
        raise SpecError(f"{at()}: stage {name!r} must be a mapping with run/inputs/outputs")
    for k, v in raw.items():
        if k not in STAGE_KEYS:
            raise SpecError(f"{at(k)}: stage {name!r}: unknown key {k!r}{did_you_mean(k, STAGE_KEYS)}")
        typ, what = STAGE_KEYS[k]
        if v is not None and not isinstance(v, typ) or k in ("run", "command") and not v:
            raise SpecError(f"{at(k)}: stage {name!r}: {k} must be {what}")
    if ("run" in raw) == ("command" in raw):
        raise SpecError(f"{at()}: stage {name!r} needs exactly one of 'run: module.or.file.py' or 'command: [argv...]'")
    if "command" in raw:
        if not all(isinstance(a, (str, int, float)) for a in raw["command"]):
            raise SpecError(f"{at('command')}: stage {name!r}: command must be {STAGE_KEYS['command'][1]}")
        kind, target = "command", [str(a) for a in raw["command"]]
    elif raw["run"].endswith(".py") or "/" in raw["run"]:
        kind, target = "file", (root / raw["run"]).resolve()
    else:
        kind, target = "module", raw["run"]
    inputs: dict[str, InputRef] = {}
    for iname, ref in (raw.get("inputs") or {}).items():
        if not isinstance(ref, str) or ref.count(".") != 1:
            raise SpecError(f"{at('inputs', iname)}: stage {name!r} input {iname!r}: expected 'stage.output' "
                            f"(optional: 'stage.output?'), got {ref!r}")
        inputs[iname] = InputRef(*ref.rstrip("?").split("."), optional=ref.endswith("?"))
    outputs = raw.get("outputs") or {}
    if not all(isinstance(v, str) for v in outputs.values()):
        raise SpecError(f"{at('outputs')}: stage {name!r}: outputs must map name: schema")
    return StageSpec(name, kind, target, str(raw.get("description") or ""), inputs, dict(outputs),
                     dict(raw.get("params") or {}), dict(raw.get("resources") or {}), where,
                     list(raw.get("code") or []))


def _merge_scene_stages(stages: dict[str, StageSpec], scene_stages: Any, where: Where, root: Path) -> None:
    """scene.yaml ``stages:`` add stages, replace them, or rewire / re-param an existing one."""
    if not isinstance(scene_stages, dict):
        raise SpecError(f"{where.at('stages')}: 'stages' must be a mapping")
    for name, raw in scene_stages.items():
        if not (name in stages and isinstance(raw, dict) and set(raw) <= {"inputs", "params", "resources"}):
            stages[name] = _parse_stage(name, raw, where.under("stages", name), root)
            continue
        s, new = stages[name], _parse_stage(name, {"run": "x", **raw}, where.under("stages", name), root)
        if "inputs" in raw:
            s.inputs, s.where = {**s.inputs, **new.inputs}, new.where
        s.params, s.resources = {**s.params, **new.params}, {**s.resources, **new.resources}


def _check_wiring(stages: dict[str, StageSpec], schemas: set[str]) -> list[str]:
    """Outputs typed by known schemas, inputs naming existing outputs, no cycle; the DAG order."""
    for s in stages.values():
        for o, sch in s.outputs.items():
            if sch not in schemas:
                raise SpecError(f"{s.where.at('outputs', o)}: stage {s.name!r} output {o!r}: unknown schema {sch!r}"
                                f"{did_you_mean(sch, schemas)}")
        for iname, ref in s.inputs.items():
            where = f"{s.where.at('inputs', iname)}: stage {s.name!r} input {iname!r}"
            if ref.stage == SOURCE_STAGE:
                if ref.output != "dir":
                    raise SpecError(f"{where}: 'scene' offers only 'scene.dir'")
            elif ref.stage not in stages:
                raise SpecError(f"{where} refers to unknown stage {ref.stage!r}"
                                f"{did_you_mean(ref.stage, list(stages) + [SOURCE_STAGE])}")
            elif ref.output not in stages[ref.stage].outputs:
                cands = [f"{ref.stage}.{o}" for o in stages[ref.stage].outputs]
                raise SpecError(f"{where} refers to {ref.stage}.{ref.output}: no such output"
                                f"{did_you_mean(f'{ref.stage}.{ref.output}', cands)}")
    ts = graphlib.TopologicalSorter({s.name: {r.stage for r in s.inputs.values() if r.stage != SOURCE_STAGE}
                                     for s in stages.values()})
    try:
        return list(ts.static_order())
    except graphlib.CycleError as e:
        cyc = e.args[1]
        raise SpecError(f"{stages[cyc[0]].where.at('inputs')}: the stages form a cycle {' -> '.join(cyc)}; "
                        "rewire one of these inputs to an upstream stage") from None


def load_pipeline(repo: Path, scene: Scene | None = None) -> Pipeline:
    """Load and validate the DAG; the ``stages:`` of ``scene``'s scene.yaml add or replace stages."""
    path = repo / "pipeline.yaml"
    if not path.is_file():
        raise SpecError(f"{path}: pipeline file not found; run from the repository root")
    data, where = load_yaml(path, "pipeline.yaml")
    if not isinstance(data, dict) or "stages" not in data:
        raise SpecError("pipeline.yaml:1: expected a mapping with 'stages:'")
    for k in data:
        if k not in TOP_KEYS:
            raise SpecError(f"{where.at(k)}: unknown top-level key {k!r}{did_you_mean(k, TOP_KEYS)}")
    if not isinstance(data["stages"], dict) or not data["stages"]:
        raise SpecError(f"{where.at('stages')}: 'stages' must be a non-empty mapping")
    stages = {name: _parse_stage(name, raw, where.under("stages", name), repo) for name, raw in data["stages"].items()}
    if scene is not None and scene.config.get("stages"):
        root = scene.dir if scene.where.label.endswith("scene.yaml") else repo   # a built-in scene has no folder
        _merge_scene_stages(stages, scene.config["stages"], scene.where, root)
    schemas = {p.name[: -len(".schema.json")] for p in (repo / "data_schemas").glob("*.schema.json")}
    order = _check_wiring(stages, schemas)
    profiles = data.get("profiles") or {}
    if not isinstance(profiles, dict):
        raise SpecError(f"{where.at('profiles')}: 'profiles' must map profile -> stage -> params")
    for pname in profiles:
        pst = profiles[pname] = profiles[pname] or {}
        if not isinstance(pst, dict):
            raise SpecError(f"{where.at('profiles', pname)}: profile {pname!r} must map stage -> params")
        for st in pst:
            if st not in stages:
                raise SpecError(f"{where.at('profiles', pname, st)}: profile {pname!r} names unknown stage "
                                f"{st!r}{did_you_mean(st, stages)}")
    default_profile = data.get("default_profile") or "quick"
    profiles.setdefault(default_profile, {})
    return Pipeline(stages, order, profiles, where, default_profile)


def load_params_class(spec: StageSpec):
    """Import the stage and return its Params dataclass (or None for command stages)."""
    return None if spec.kind == "command" else getattr(import_stage(spec.kind, spec.target, spec.name), "Params", None)


def import_stage(kind: str, target: str | Path, name: str):
    """The stage's module: ``target`` imported by name (kind ``module``) or loaded from its file."""
    if kind == "module":
        return importlib.import_module(target)
    ms = importlib.util.spec_from_file_location(f"custom_stage_{name}", target)
    if ms is None or ms.loader is None:
        raise ImportError(f"{target} is not a loadable Python file")
    mod = importlib.util.module_from_spec(ms)
    sys.modules[ms.name] = mod
    ms.loader.exec_module(mod)
    return mod


# -- stage params against the stage's Params dataclass ------------------------------------------
def did_you_mean(name: str, options) -> str:
    m = difflib.get_close_matches(str(name), [str(o) for o in options], n=1, cutoff=0.5)
    return f"; did you mean {m[0]!r}?" if m else f"; known: {', '.join(sorted(map(str, options))) or 'none'}"


def _type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


SCALARS = {  # type: (accepts, what the message says is expected)
    bool: (lambda v: isinstance(v, bool), "true/false"),
    int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
    str: (lambda v: isinstance(v, str), "a string"),
    type(None): (lambda v: v is None, "null"),
}


def check_value(value: Any, hint: Any, where: str) -> Any:
    """Return ``value`` converted to the JSON-canonical form of ``hint`` or raise TypeError."""
    origin, args = get_origin(hint), get_args(hint)
    if hint is Any:
        return value
    if origin in (Union, types.UnionType):
        for h in args:
            with contextlib.suppress(TypeError):
                return check_value(value, h, where)
        raise TypeError(f"{where}: expected {_type_name(hint)}, got {value!r}")
    if origin is Literal:
        if value in args and type(value) in {type(a) for a in args}:
            return value
        quote = " (YAML reads a bare on/off as a boolean: quote it)" if isinstance(value, bool) and "on" in args else ""
        raise TypeError(f"{where}: expected one of {list(args)}, got {value!r}{quote}")
    if hint in SCALARS:
        ok, what = SCALARS[hint]
        if not ok(value):
            raise TypeError(f"{where}: expected {what}, got {value!r}")
        return float(value) if hint is float else value
    if origin in (tuple, list) or hint in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise TypeError(f"{where}: expected {len(args)} items, got {len(value)}")
            return [check_value(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        return [check_value(v, args[0] if args else Any, f"{where}[{i}]") for i, v in enumerate(value)]
    raise TypeError(f"{where}: unsupported Params type {_type_name(hint)}")


def field_docs(params_cls: type | None) -> dict[str, str]:
    """The first line of the docstring under each dataclass field (the string literal after it); {} for None."""
    try:
        body = ast.parse(inspect.getsource(params_cls)).body[0].body   # the source of a class is its one statement
    except (OSError, TypeError, SyntaxError):
        return {}
    return {a.target.id: b.value.value.strip().splitlines()[0] for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def _default(f: dataclasses.Field) -> Any:
    """A field's default (its factory's value), or MISSING when it has none."""
    return f.default if f.default_factory is dataclasses.MISSING else f.default_factory()


def defaults(params_cls: type | None) -> dict[str, Any]:
    """Default values of every field as canonical JSON values."""
    if params_cls is None:
        return {}
    hints = typing.get_type_hints(params_cls)
    return {f.name: check_value(d, hints[f.name], f.name) for f in dataclasses.fields(params_cls)
            if (d := _default(f)) is not dataclasses.MISSING}


def check_overrides(params_cls: type | None, overrides: dict, stage: str, where: Where) -> dict[str, Any]:
    """One layer of overrides, written at ``where``, as canonical values; a SpecError names the key's line."""
    if not isinstance(overrides, dict):
        raise SpecError(f"{where.at()}: params of stage {stage!r} must be a mapping, got {overrides!r}")
    if params_cls is None:  # stages without a Params dataclass (shell commands) take free params
        return dict(overrides)
    hints, out = typing.get_type_hints(params_cls), {}
    for k, v in overrides.items():
        if k not in hints:
            raise SpecError(f"{where.at(k)}: stage {stage!r} has no param {k!r}{did_you_mean(k, hints)}")
        try:
            out[k] = check_value(v, hints[k], f"{stage}.{k}")
        except TypeError as e:
            raise SpecError(f"{where.at(k)}: {e}") from None
    return out


def _is_tuple(h: Any) -> bool:
    return h is not None and any(x is tuple or get_origin(x) is tuple for x in (h, *get_args(h)))


def build(params_cls: type | None, resolved: dict[str, Any]) -> Any:
    """Instantiate the Params dataclass from resolved canonical values (lists -> tuples)."""
    if params_cls is None:
        return dict(resolved)
    hints = typing.get_type_hints(params_cls)
    kw = {k: tuple(v) if isinstance(v, list) and _is_tuple(hints.get(k)) else v for k, v in resolved.items()}
    for f in dataclasses.fields(params_cls):
        if f.name not in kw and _default(f) is dataclasses.MISSING:
            raise SpecError(f"required param {f.name!r} has no value; set it in pipeline.yaml or scene.yaml")
    return params_cls(**kw)
