"""The stage context, the only door a stage has to its inputs, outputs and the scene: a stage builds
no paths of its own (``ctx.checkpoint_dir`` survives an interrupted run of the same key). The errors
the runner reports as one line (no traceback) are here too."""
from __future__ import annotations

import json
import logging
import operator
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any, Iterable, Iterator, Mapping, TypeVar

T = TypeVar("T")


class StageInputError(Exception):
    """Bad input for a stage: the message is one line that names the file or field and the fix."""


class SpecError(Exception):
    """pipeline.yaml / scene.yaml is invalid: the message names FILE:LINE and the fix."""


class RunError(Exception):
    """A run could not proceed (lock held, stage failed, upstream missing)."""


def within(root: Path, rel: str | Path) -> Path | None:
    """``root / rel`` resolved, or None when it leaves ``root``."""
    p, r = (Path(root) / rel).resolve(), Path(root).resolve()
    return p if p == r or r in p.parents else None


def resolve_param_path(value: str, scene_dir: Path, repo: Path) -> Path | None:
    """The one rule for params naming a file or folder: ``~`` expanded, absolute as is, relative in the scene folder
    then the repository, never leaving the folder it is found in; None when nothing exists there."""
    p = Path(value).expanduser()
    for base in ([None] if p.is_absolute() else [Path(scene_dir).resolve(), Path(repo).resolve()]):
        try:
            q = (p if base is None else base / p).resolve()
            if q.exists() and (base is None or base in q.parents):
                return q
        except OSError:
            return None
    return None


@dataclass(frozen=True)
class SceneInfo:
    """Read-only facts about the scene being processed."""
    name: str
    dir: Path                            # scenes/NAME; may not exist for a purely synthetic scene
    config: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))   # scene.yaml, read-only
    profile: str = "quick"

    def path(self, rel: str, what: str = "path") -> Path:
        """Resolve a scene.yaml path relative to the scene folder; refuse one that leaves it."""
        if not isinstance(rel, str) or not rel:
            raise StageInputError(f"scene.yaml: {what} must be a non-empty relative path, got {rel!r}")
        if (p := within(self.dir, rel)) is None:
            raise StageInputError(f"scene.yaml: {what} {rel!r} points outside the scene folder {self.dir}; "
                                  "put the file inside the scene folder and use a relative path")
        return p


@dataclass
class StageContext:
    """What ``run(ctx, params)`` receives. Built by the runner (or by tests via ``for_test``).
    ``console`` is the terminal (the runner's stderr); the process's own stdout and stderr go to log.txt."""
    stage: str
    scene: SceneInfo
    inputs: Mapping[str, Path | None]    # declared input -> folder (None: optional and absent); read by input()
    outputs: Mapping[str, Path]          # declared output -> folder; written through output()
    checkpoint_dir: Path
    device: str = "cpu"
    log: logging.Logger | None = None
    receipts: Mapping[str, dict] = field(default_factory=dict)   # the published stages' _stage.json, read-only
    progress_every_s: float = 10.0
    console: IO[str] | None = None
    repo: Path | None = None
    stage_dir: Path | None = None        # the folder the outputs are published in (None: timings only logged)

    def __post_init__(self) -> None:
        self.log = self.log or logging.getLogger(f"stage.{self.stage}")
        self.receipts = MappingProxyType(dict(self.receipts))
        self.repo = Path(self.repo) if self.repo else Path.cwd()

    def input(self, name: str) -> Path:
        """Folder of a declared input (KeyError if undeclared, StageInputError if optional and absent)."""
        if name not in self.inputs:
            raise KeyError(f"stage {self.stage!r} declares no input {name!r}; declared: {sorted(self.inputs)}")
        if (p := self.inputs[name]) is None:
            raise StageInputError(f"stage {self.stage}: optional input {name!r} is not available")
        return p

    def has_input(self, name: str) -> bool:
        """True when the (possibly optional) input exists for this run."""
        return self.inputs.get(name) is not None

    def optional_input(self, name: str) -> Path | None:
        """Folder of an optional input (declared ``stage.output?``), None when it is absent."""
        return self.input(name) if self.has_input(name) else None

    def output(self, name: str) -> Path:
        """Folder to write a declared output artifact into (created on first use)."""
        if name not in self.outputs:
            raise KeyError(f"stage {self.stage!r} declares no output {name!r}; declared: {sorted(self.outputs)}")
        p = self.outputs[name]
        p.mkdir(parents=True, exist_ok=True)
        return p

    def write_timings(self, seconds: Mapping[str, Any]) -> None:
        """How long the stage's parts took, into ``<stage>/timings.json`` beside the receipt (merged with
        what the stage wrote before). It is no artifact: outputs hold what was computed, not how long it
        took, so a rerun that computes the same bytes keeps its downstream cached."""
        self.log.info("timings %s", json.dumps(dict(seconds), sort_keys=True))
        if self.stage_dir is None:
            return
        path = Path(self.stage_dir) / "timings.json"
        old = json.loads(path.read_text()) if path.exists() else {}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**old, **seconds}, indent=1, sort_keys=True) + "\n")

    def param_path(self, value: str, what: str) -> Path:
        """A path param resolved by ``resolve_param_path``; refused in one line when it does not exist."""
        p = resolve_param_path(value, self.scene.dir, self.repo) if isinstance(value, str) and value else None
        if p is None:
            leaves = isinstance(value, str) and ".." in Path(value).parts and not Path(value).is_absolute()
            why = "points outside the scene folder" if leaves else \
                f"not found (looked in the scene folder {self.scene.dir} and in {self.repo})"
            raise StageInputError(f"{what}: {value!r} {why}; give an existing path, absolute or relative to the "
                                  "scene folder")
        return p

    def progress(self, iterable: Iterable[T], desc: str = "", total: int | None = None) -> Iterator[T]:
        """Iterate with progress: one tqdm bar on a terminal console; otherwise a line in the log every
        ``progress_every_s`` and on the console every minute (only loops that long show there)."""
        total = total if total is not None else (operator.length_hint(iterable) or None)
        con = self.console
        if con is not None and con.isatty() and os.environ.get("RUNNER_NO_TQDM") != "1":
            from tqdm import tqdm
            iterable = tqdm(iterable, desc=f"{self.stage}: {desc}", total=total, leave=False, file=con)
        t0 = last = last_con = time.monotonic()
        for i, item in enumerate(iterable):
            yield item
            now = time.monotonic()
            if now - last < self.progress_every_s:
                continue
            last, done = now, i + 1
            line = (f"{desc} {done}/{total} ({100 * done / total:.0f}%) ETA {(now - t0) / done * (total - done):.0f}s"
                    if total else f"{desc} {done}")
            self.log.info("%s", line)
            if con is not None and not con.isatty() and now - last_con >= 60.0:
                last_con = now
                print(f"  [{self.stage}] {line}", file=con, flush=True)

    @classmethod
    def for_test(cls, tmp: Path, inputs: Mapping[str, Path | None] | None = None,
                 outputs: Iterable[str] = (), stage: str = "test", scene_dir: Path | None = None,
                 scene_config: Mapping[str, Any] | None = None) -> "StageContext":
        """A context over plain folders, for calling ``run(ctx, params)`` from a test."""
        tmp = Path(tmp)
        scene = SceneInfo(name="test", dir=Path(scene_dir or tmp / "scene"),
                          config=MappingProxyType(dict(scene_config or {})))
        outs = {n: tmp / "out" / n for n in outputs}
        (ck := tmp / "checkpoints").mkdir(parents=True, exist_ok=True)
        return cls(stage, scene, dict(inputs or {}), outs, ck, progress_every_s=5.0, stage_dir=tmp / "out")


def pick_device(allow_gpu: bool) -> str:
    """``cuda`` when the stage allows a GPU and torch sees one, else ``cpu``."""
    if not allow_gpu or os.environ.get("RUNNER_DEVICE") == "cpu":
        return "cpu"
    try:
        import torch
        return "cuda" if torch.cuda.is_available() else "cpu"
    except Exception:  # torch missing or broken: a CPU stage can still run
        return "cpu"
