"""What tools outside the runner (bench/run.py) ask of a scene's runs, not to rebuild DAG order or cache layout."""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Iterable

from .engine import SceneRun
from .spec import SOURCE_STAGE


def stage_order(sr: SceneRun) -> list[str]:
    """Every stage of the scene's pipeline in DAG (topological) order."""
    return list(sr.pipe.order)


def upstream_stages(sr: SceneRun, stage: str) -> list[str]:
    """The stages ``stage`` depends on, directly or not, in DAG order (``stage`` itself excluded)."""
    up = sr.pipe.upstream(stage)
    return [s for s in sr.pipe.order if s in up]


def unaffected_stages(sr: SceneRun, changed: Iterable[str]) -> list[str]:
    """Stages, in DAG order, that neither are in ``changed`` nor read (directly or not) from one."""
    hit = set().union(*({s} | sr.pipe.downstream(s) for s in changed if s in sr.pipe.stages))
    return [s for s in sr.pipe.order if s not in hit]


def input_dir(sr: SceneRun, stage: str, name: str) -> Path | None:
    """The published folder ``stage``'s input ``name`` reads (``scene.dir``: the scene folder); None if unpublished."""
    ref = sr.pipe.stages[stage].inputs[name]
    if ref.stage == SOURCE_STAGE:
        return sr.scene.dir
    return sr.output_dir(ref.stage, ref.output) if sr.receipt(ref.stage) else None


def adopt_stage(src: SceneRun, dst: SceneRun, stage: str) -> bool:
    """Copy ``src``'s published ``stage`` into ``dst``'s runs, mtimes kept so the receipt's fingerprints match and
    ``dst`` sees it cached when it computes the same key; False when ``src`` has not published ``stage``."""
    rec = src.receipt(stage)
    if rec is None:
        return False
    target = dst.stage_dir(stage)
    if target.exists():
        if dst.receipt(stage) == rec:
            return True
        shutil.rmtree(target)
    shutil.copytree(src.stage_dir(stage), target, copy_function=shutil.copy2)
    return True
