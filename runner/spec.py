"""The pipeline DAG: load pipeline.yaml (+ stages added in scene.yaml), validate it before anything
runs, and resolve each stage's params. Every error names ``file:LINE`` and the fix."""
from __future__ import annotations

import graphlib
import importlib.util
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import SpecError
from .params import ParamError, did_you_mean
from .yamlio import Lines, line_of, load_yaml

STAGE_KEYS = {"run", "command", "description", "inputs", "outputs", "params", "resources", "code"}
TOP_KEYS = {"version", "default_profile", "stages", "profiles"}
NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
SOURCE_STAGE = "scene"          # pseudo-stage: the scene folder
SOURCE_OUTPUTS = {"dir": "scene_dir"}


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
    label: str                  # "pipeline.yaml" or "scene.yaml"
    lines: Lines = field(repr=False, default_factory=dict)
    base: tuple = ()            # key path of this stage in its file
    code: list[str] = field(default_factory=list)

    def line(self, *path) -> str:
        return f"{self.label}:{line_of(self.lines, self.base + tuple(path))}"


@dataclass
class Pipeline:
    repo: Path
    stages: dict[str, StageSpec]
    order: list[str]
    profiles: dict[str, dict]
    profile_lines: Lines
    default_profile: str
    schemas: set[str]

    def producers(self) -> dict[tuple[str, str], str]:
        return {(s.name, o): s.name for s in self.stages.values() for o in s.outputs}

    def downstream(self, name: str) -> set[str]:
        out, todo = set(), [name]
        while todo:
            n = todo.pop()
            for s in self.stages.values():
                if s.name not in out and any(r.stage == n for r in s.inputs.values()):
                    out.add(s.name)
                    todo.append(s.name)
        return out

    def upstream(self, name: str) -> set[str]:
        out, todo = set(), [name]
        while todo:
            n = todo.pop()
            for r in self.stages[n].inputs.values():
                if r.stage != SOURCE_STAGE and r.stage not in out:
                    out.add(r.stage)
                    todo.append(r.stage)
        return out


def module_available(spec: StageSpec) -> bool:
    """Whether the code of a stage exists (module importable by spec / file present)."""
    if spec.kind == "module":
        try:
            return importlib.util.find_spec(spec.target) is not None
        except (ModuleNotFoundError, ValueError):
            return False
    if spec.kind == "file":
        return Path(spec.target).is_file()
    return True


def code_files(spec: StageSpec, repo: Path) -> list[Path]:
    """Source files whose digest is part of the stage's cache key."""
    files: list[Path] = []
    if spec.kind == "module":
        try:
            ms = importlib.util.find_spec(spec.target)
        except (ModuleNotFoundError, ValueError):
            ms = None
        if ms is not None and ms.origin:
            origin = Path(ms.origin)
            if origin.name == "__init__.py":
                files += sorted(p for p in origin.parent.rglob("*.py") if "__pycache__" not in p.parts)
            else:
                files.append(origin)
        common = Path(ms.origin).parents[0 if Path(ms.origin).name != "__init__.py" else 1] / "common" \
            if ms is not None and ms.origin else repo / "stages" / "common"
        if common.is_dir():
            files += _common_deps(files, common)
    elif spec.kind == "file":
        files.append(Path(spec.target))
    else:
        for a in spec.target:
            p = (repo / a) if not Path(a).is_absolute() else Path(a)
            if "{" not in a and p.is_file():
                files.append(p)
    for extra in spec.code:
        p = repo / extra
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    seen, out = set(), []
    for f in files:
        if f.resolve() not in seen:
            seen.add(f.resolve())
            out.append(f)
    return out


def _common_deps(files: list[Path], common: Path) -> list[Path]:
    """The stages/common modules that ``files`` import, transitively (so editing one shared helper
    reruns only the stages that use it)."""
    import ast
    seen: set[Path] = set()
    todo = list(files)
    while todo:
        f = todo.pop()
        try:
            tree = ast.parse(f.read_text())
        except (OSError, SyntaxError):
            continue
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if mod.endswith("common") or ".common." in f".{mod}." or (node.level and f.parent == common):
                    sub = mod.split("common", 1)[1].lstrip(".") if "common" in mod else mod
                    if sub:
                        names.add(sub.split(".")[0])
                    else:
                        names |= {a.name for a in node.names}
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if ".common." in f".{a.name}.":
                        names.add(a.name.split("common.", 1)[1].split(".")[0])
        for n in names:
            p = common / f"{n}.py"
            if p.is_file() and p not in seen:
                seen.add(p)
                todo.append(p)
    return sorted(seen)


def _parse_stage(name: str, raw: Any, label: str, lines: Lines, base: tuple, repo: Path,
                 scene_dir: Path | None) -> StageSpec:
    where = f"{label}:{line_of(lines, base)}"
    if not NAME_RE.match(name):
        raise SpecError(f"{where}: stage name {name!r} must be letters, digits and _")
    if not isinstance(raw, dict):
        raise SpecError(f"{where}: stage {name!r} must be a mapping with run/inputs/outputs")
    for k in raw:
        if k not in STAGE_KEYS:
            raise SpecError(f"{label}:{line_of(lines, base + (k,))}: stage {name!r}: unknown key {k!r}{did_you_mean(k, STAGE_KEYS)}")
    if ("run" in raw) == ("command" in raw):
        raise SpecError(f"{where}: stage {name!r} needs exactly one of 'run: module.or.file.py' or 'command: [argv...]'")
    if "run" in raw:
        run = raw["run"]
        if not isinstance(run, str) or not run:
            raise SpecError(f"{label}:{line_of(lines, base + ('run',))}: stage {name!r}: run must be a module path or ./file.py")
        if run.endswith(".py") or "/" in run:
            root = scene_dir if (label.endswith("scene.yaml") and scene_dir) else repo
            kind, target = "file", (root / run).resolve()
        else:
            kind, target = "module", run
    else:
        cmd = raw["command"]
        if not isinstance(cmd, list) or not cmd or not all(isinstance(a, (str, int, float)) for a in cmd):
            raise SpecError(f"{label}:{line_of(lines, base + ('command',))}: stage {name!r}: command must be a list of "
                            "strings (argv, no shell string), e.g. [python, x.py, '{in.images}', '{out.images}']")
        kind, target = "command", [str(a) for a in cmd]
    inputs: dict[str, InputRef] = {}
    raw_in = raw.get("inputs") or {}
    if not isinstance(raw_in, dict):
        raise SpecError(f"{label}:{line_of(lines, base + ('inputs',))}: stage {name!r}: inputs must be a mapping name: stage.output")
    for iname, ref in raw_in.items():
        ln = f"{label}:{line_of(lines, base + ('inputs', iname))}"
        if not isinstance(ref, str) or ref.count(".") != 1:
            raise SpecError(f"{ln}: stage {name!r} input {iname!r}: expected 'stage.output' (optional: 'stage.output?'), got {ref!r}")
        opt = ref.endswith("?")
        st, out = ref.rstrip("?").split(".")
        inputs[iname] = InputRef(st, out, opt)
    outputs = raw.get("outputs") or {}
    if not isinstance(outputs, dict) or not all(isinstance(v, str) for v in outputs.values()):
        raise SpecError(f"{label}:{line_of(lines, base + ('outputs',))}: stage {name!r}: outputs must map name: schema")
    params = raw.get("params") or {}
    if not isinstance(params, dict):
        raise SpecError(f"{label}:{line_of(lines, base + ('params',))}: stage {name!r}: params must be a mapping")
    res = raw.get("resources") or {}
    if not isinstance(res, dict):
        raise SpecError(f"{label}:{line_of(lines, base + ('resources',))}: stage {name!r}: resources must be a mapping, e.g. {{cpus: 2, gpu: 1}}")
    code = raw.get("code") or []
    desc = raw.get("description") or ""
    return StageSpec(name, kind, target, str(desc), inputs, dict(outputs), dict(params), dict(res),
                     label, lines, base, list(code))


def load_pipeline(repo: Path, pipeline_path: Path | None = None, scene_stages: dict | None = None,
                  scene_lines: Lines | None = None, scene_label: str = "scene.yaml",
                  scene_dir: Path | None = None) -> Pipeline:
    """Load and validate the DAG. ``scene_stages`` (scene.yaml ``stages:``) add or replace stages."""
    path = pipeline_path or repo / "pipeline.yaml"
    label = path.name
    if not path.is_file():
        raise SpecError(f"{path}: pipeline file not found; run from the repository root")
    data, lines = load_yaml(path, label)
    if not isinstance(data, dict) or "stages" not in data:
        raise SpecError(f"{label}:1: expected a mapping with 'stages:'")
    for k in data:
        if k not in TOP_KEYS:
            raise SpecError(f"{label}:{line_of(lines, (k,))}: unknown top-level key {k!r}{did_you_mean(k, TOP_KEYS)}")
    if not isinstance(data["stages"], dict) or not data["stages"]:
        raise SpecError(f"{label}:{line_of(lines, ('stages',))}: 'stages' must be a non-empty mapping")
    stages: dict[str, StageSpec] = {}
    for name, raw in data["stages"].items():
        stages[name] = _parse_stage(name, raw, label, lines, ("stages", name), repo, scene_dir)
    if scene_stages:
        if not isinstance(scene_stages, dict):
            raise SpecError(f"{scene_label}:{line_of(scene_lines or {}, ('stages',))}: 'stages' must be a mapping")
        for name, raw in scene_stages.items():
            base = ("stages", name)
            if name in stages and isinstance(raw, dict) and set(raw) <= {"inputs", "params", "resources"}:
                # rewire or re-param an existing stage
                s = stages[name]
                new = _parse_stage(name, {"run": "x", **raw}, scene_label, scene_lines or {}, base, repo, scene_dir)
                if "inputs" in raw:
                    s.inputs = {**s.inputs, **new.inputs}
                    s.label, s.lines, s.base = scene_label, scene_lines or {}, base
                if "params" in raw:
                    s.params = {**s.params, **new.params}
                if "resources" in raw:
                    s.resources = {**s.resources, **new.resources}
            else:
                stages[name] = _parse_stage(name, raw, scene_label, scene_lines or {}, base, repo, scene_dir)

    schema_dir = repo / "data_schemas"
    schemas = {p.name[: -len(".schema.json")] for p in schema_dir.glob("*.schema.json")}
    # outputs typed by known schemas
    for s in stages.values():
        for o, sch in s.outputs.items():
            if sch not in schemas:
                raise SpecError(f"{s.line('outputs', o)}: stage {s.name!r} output {o!r}: unknown schema {sch!r}{did_you_mean(sch, schemas)}")
    # inputs refer to existing stage outputs
    for s in stages.values():
        for iname, ref in s.inputs.items():
            ln = s.line("inputs", iname)
            if ref.stage == SOURCE_STAGE:
                if ref.output not in SOURCE_OUTPUTS:
                    raise SpecError(f"{ln}: stage {s.name!r} input {iname!r}: 'scene' offers only 'scene.dir'")
                continue
            if ref.stage not in stages:
                raise SpecError(f"{ln}: stage {s.name!r} input {iname!r} refers to unknown stage {ref.stage!r}"
                                f"{did_you_mean(ref.stage, list(stages) + [SOURCE_STAGE])}")
            outs = stages[ref.stage].outputs
            if ref.output not in outs:
                cands = [f"{ref.stage}.{o}" for o in outs]
                raise SpecError(f"{ln}: stage {s.name!r} input {iname!r} refers to {ref.stage}.{ref.output}: no such output"
                                f"{did_you_mean(f'{ref.stage}.{ref.output}', cands)}")
    # cycles
    ts = graphlib.TopologicalSorter({s.name: {r.stage for r in s.inputs.values() if r.stage != SOURCE_STAGE}
                                     for s in stages.values()})
    try:
        order = list(ts.static_order())
    except graphlib.CycleError as e:
        cyc = e.args[1]
        first = stages[cyc[0]]
        raise SpecError(f"{first.line('inputs')}: the stages form a cycle {' -> '.join(cyc)}; "
                        "rewire one of these inputs to an upstream stage") from None
    # profiles
    profiles = data.get("profiles") or {}
    if not isinstance(profiles, dict):
        raise SpecError(f"{label}:{line_of(lines, ('profiles',))}: 'profiles' must map profile -> stage -> params")
    for pname, pst in profiles.items():
        pst = pst or {}
        profiles[pname] = pst
        if not isinstance(pst, dict):
            raise SpecError(f"{label}:{line_of(lines, ('profiles', pname))}: profile {pname!r} must map stage -> params")
        for st in pst:
            if st not in stages:
                raise SpecError(f"{label}:{line_of(lines, ('profiles', pname, st))}: profile {pname!r} names unknown stage "
                                f"{st!r}{did_you_mean(st, stages)}")
    default_profile = data.get("default_profile") or "quick"
    if default_profile not in profiles:
        profiles.setdefault(default_profile, {})
    return Pipeline(repo, stages, order, profiles, lines, default_profile, schemas)


def load_params_class(spec: StageSpec):
    """Import the stage and return its Params dataclass (or None for command stages)."""
    if spec.kind == "command":
        return None
    mod = import_stage(spec)
    return getattr(mod, "Params", None)


def import_stage(spec: StageSpec):
    if spec.kind == "module":
        import importlib
        return importlib.import_module(spec.target)
    import importlib.util as iu
    path = Path(spec.target)
    ms = iu.spec_from_file_location(f"custom_stage_{spec.name}", path)
    if ms is None or ms.loader is None:
        raise SpecError(f"{spec.line('run')}: cannot load {path}")
    mod = iu.module_from_spec(ms)
    sys.modules[ms.name] = mod
    ms.loader.exec_module(mod)
    return mod


def param_error_line(e: ParamError, layer: str, spec: StageSpec, pipe: Pipeline, profile: str,
                     scene_label: str, scene_lines: Lines) -> str:
    if layer == "pipeline":
        return spec.line("params", e.key) if e.key else spec.line("params")
    if layer == "profile":
        return f"pipeline.yaml:{line_of(pipe.profile_lines, ('profiles', profile, spec.name, e.key))}"
    return f"{scene_label}:{line_of(scene_lines, ('params', spec.name, e.key))}"
