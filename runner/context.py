"""The stage context: the only door a stage has to its inputs, outputs and the scene.

A stage never builds paths of its own: it asks ``ctx.input(name)`` for a declared input artifact
(a read-only folder), ``ctx.output(name)`` for a declared output folder inside the stage's scratch
space, and ``ctx.checkpoint_dir`` for a folder that survives an interrupted run of the same key.
"""
from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Iterable, Iterator, Mapping, TypeVar

T = TypeVar("T")


class StageInputError(Exception):
    """Bad input for a stage: the message is one line that names the file or field and the fix."""


@dataclass(frozen=True)
class SceneInfo:
    """Read-only facts about the scene being processed."""

    name: str
    #: scene folder (scenes/NAME); may not exist for a purely synthetic scene
    dir: Path
    #: the parsed scene.yaml (read-only mapping; empty when there is none)
    config: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    profile: str = "quick"

    def path(self, rel: str, what: str = "path") -> Path:
        """Resolve a scene.yaml path relative to the scene folder; refuse one that leaves it."""
        if not isinstance(rel, str) or not rel:
            raise StageInputError(f"scene.yaml: {what} must be a non-empty relative path, got {rel!r}")
        p = (self.dir / rel).resolve()
        root = self.dir.resolve()
        if p != root and root not in p.parents:
            raise StageInputError(
                f"scene.yaml: {what} {rel!r} points outside the scene folder {self.dir}; "
                "put the file inside the scene folder and use a relative path")
        return p


class StageContext:
    """What ``run(ctx, params)`` receives. Built by the runner (or by tests via ``for_test``)."""

    def __init__(self, stage: str, scene: SceneInfo, inputs: Mapping[str, Path | None],
                 outputs: Mapping[str, Path], checkpoint_dir: Path, device: str = "cpu",
                 log: logging.Logger | None = None, receipts: Mapping[str, dict] | None = None,
                 progress_every_s: float = 10.0):
        self.stage = stage
        self.scene = scene
        self._inputs = dict(inputs)
        self._outputs = dict(outputs)
        self.checkpoint_dir = checkpoint_dir
        self.device = device
        self.log = log or logging.getLogger(f"stage.{stage}")
        self._receipts = MappingProxyType(dict(receipts or {}))
        self._progress_every_s = progress_every_s

    # -- artifacts ---------------------------------------------------------------------------
    def input(self, name: str) -> Path:
        """Folder of a declared input artifact. Raises KeyError for an undeclared name and
        StageInputError for an optional input that is absent (use ``has_input`` first)."""
        if name not in self._inputs:
            raise KeyError(f"stage {self.stage!r} declares no input {name!r}; declared: {sorted(self._inputs)}")
        p = self._inputs[name]
        if p is None:
            raise StageInputError(f"stage {self.stage}: optional input {name!r} is not available")
        return p

    def has_input(self, name: str) -> bool:
        """True when the (possibly optional) input exists for this run."""
        return self._inputs.get(name) is not None

    def output(self, name: str) -> Path:
        """Folder to write a declared output artifact into (created on first use)."""
        if name not in self._outputs:
            raise KeyError(f"stage {self.stage!r} declares no output {name!r}; declared: {sorted(self._outputs)}")
        p = self._outputs[name]
        p.mkdir(parents=True, exist_ok=True)
        return p

    def receipts(self) -> Mapping[str, dict]:
        """Receipts (``_stage.json`` contents) of the scene's published stages, read-only."""
        return self._receipts

    # -- progress ----------------------------------------------------------------------------
    def progress(self, iterable: Iterable[T], desc: str = "", total: int | None = None) -> Iterator[T]:
        """Iterate with progress: a tqdm bar with ETA on a terminal, periodic log lines otherwise."""
        if total is None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        if sys.stderr.isatty() and os.environ.get("RUNNER_NO_TQDM") != "1":
            from tqdm import tqdm
            yield from tqdm(iterable, desc=f"{self.stage}: {desc}", total=total, leave=False)
            return
        t0 = last = time.monotonic()
        for i, item in enumerate(iterable):
            yield item
            now = time.monotonic()
            if now - last >= self._progress_every_s:
                last = now
                done = i + 1
                if total:
                    eta = (now - t0) / done * (total - done)
                    self.log.info("%s %d/%d (%.0f%%) ETA %.0fs", desc, done, total, 100 * done / total, eta)
                else:
                    self.log.info("%s %d", desc, done)

    # -- tests -------------------------------------------------------------------------------
    @classmethod
    def for_test(cls, tmp: Path, inputs: Mapping[str, Path | None] | None = None,
                 outputs: Iterable[str] = (), stage: str = "test", scene_dir: Path | None = None,
                 scene_config: Mapping[str, Any] | None = None, profile: str = "quick",
                 receipts: Mapping[str, dict] | None = None) -> "StageContext":
        """A context over plain folders, for calling ``run(ctx, params)`` from a test."""
        tmp = Path(tmp)
        scene = SceneInfo(name="test", dir=Path(scene_dir or tmp / "scene"),
                          config=MappingProxyType(dict(scene_config or {})), profile=profile)
        outs = {n: tmp / "out" / n for n in outputs}
        ck = tmp / "checkpoints"
        ck.mkdir(parents=True, exist_ok=True)
        return cls(stage, scene, dict(inputs or {}), outs, ck, device="cpu", receipts=receipts,
                   progress_every_s=5.0)


def pick_device(allow_gpu: bool) -> str:
    """``cuda`` when the stage allows a GPU and torch sees one, else ``cpu``."""
    if not allow_gpu or os.environ.get("RUNNER_DEVICE") == "cpu":
        return "cpu"
    try:
        import torch
        return "cuda" if torch.cuda.is_available() else "cpu"
    except Exception:  # torch missing or broken: a CPU stage can still run
        return "cpu"
