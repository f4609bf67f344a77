"""Scenes: ``scenes/NAME/`` (images/, optional scene.yaml) or a built-in scene (runner/builtin_scenes.yaml)."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .context import within
from .errors import SpecError
from .params import did_you_mean
from .yamlio import Lines, line_of, load_yaml

NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")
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
    lines: Lines = field(default_factory=dict)
    label: str = "scene.yaml"       # the file the config comes from, as errors name it


def load_scene(repo: Path, name: str, scenes_root: Path | None = None) -> Scene:
    """Resolve a scene by name and validate its scene.yaml keys and paths."""
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise SpecError(f"scene name {name!r}: use letters, digits, '-' and '_' only (no '/', '..' or spaces)")
    root = scenes_root or repo / "scenes"
    sdir, label = root / name, f"scenes/{name}/scene.yaml"
    if (sdir / "scene.yaml").is_file():
        data, lines = load_yaml(sdir / "scene.yaml", label)
    else:
        builtins, blines = load_yaml(repo / BUILTINS, BUILTINS) if (repo / BUILTINS).is_file() else ({}, {})
        builtins = builtins or {}
        if name in builtins:
            data, label = builtins[name], BUILTINS
            lines = {k[1:]: v for k, v in blines.items() if k[:1] == (name,)}
        elif (sdir / "images").is_dir():
            data, lines = {}, {}
        else:
            known = sorted(list(builtins) + [p.name for p in root.glob("*") if p.is_dir()]) if root.is_dir() else sorted(builtins)
            raise SpecError(f"scene {name!r}: no scenes/{name}/images/ folder, no scenes/{name}/scene.yaml and no "
                            f"built-in scene of that name{did_you_mean(name, known)}; put photos in scenes/{name}/images/")
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise SpecError(f"{label}:1: a scene.yaml must be a mapping of keys (source, poses, params, ...)")
    for k in data:
        if k not in SCENE_KEYS:
            raise SpecError(f"{label}:{line_of(lines, (k,))}: unknown key {k!r}{did_you_mean(k, SCENE_KEYS)}")
    for k in PATH_KEYS:
        rel = data.get(k)
        if rel is not None and (not isinstance(rel, str) or Path(rel).is_absolute() or within(sdir, rel) is None):
            raise SpecError(f"{label}:{line_of(lines, (k,))}: {k}: {rel!r} points outside the scene folder; "
                            f"use a path relative to scenes/{name}/ that stays inside it")
    if "params" in data and not isinstance(data["params"], dict):
        raise SpecError(f"{label}:{line_of(lines, ('params',))}: params must map stage -> {{param: value}}")
    return Scene(name, sdir, data, lines, label)
