"""One scene under one pipeline: ``SceneRun`` plans; ``CacheKeys`` (keys.py: params, digests, why a key changed),
``Executor`` (a stage in a subprocess) and ``RunsFolder`` (receipts, publish by rename; execute.py) do the rest."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .errors import SpecError
from .execute import Executor, RunsFolder, StageResult
from .keys import CacheKeys, KeyParts
from .params import did_you_mean
from .spec import SOURCE_STAGE, Pipeline, Scene, load_pipeline, load_scene, module_available

DONE = ("ran", "cached")   # the results a downstream stage may build on


@dataclass
class StatusRow:
    """One line of ``runner status``: done / stale / missing / failed / not_implemented."""
    stage: str
    state: str = ""
    reason: str = ""
    key: str = ""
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
        self.keys = CacheKeys(self.repo, self.scene, self.pipe, self.profile, self.folder)
        self.executor = Executor(self.repo, self.scene, self.pipe, self.profile, self.folder)
        self.this_run: dict[str, str] = {}   # stage -> ran / cached, for the report's stage table
        # the parts' answers, under the names the CLI, bench and tests use
        self.params, self.key_parts, self.explain_diff = self.keys.params, self.keys.key_parts, self.keys.explain_diff
        self.stage_dir, self.receipt, self.output_dir = self.folder.stage_dir, self.folder.receipt, self.folder.output_dir
        self.clean = self.folder.clean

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
        for flag, names, grow in (("--only", only, lambda s: set()), ("--from", from_, self.pipe.downstream),
                                  ("--until", until, self.pipe.upstream)):
            for s in names or []:
                if s not in self.pipe.stages:
                    raise SpecError(f"{flag} {s}: unknown stage{did_you_mean(s, self.pipe.stages)}")
            if names:
                sel &= set().union(*({s} | grow(s) for s in names))
        return [s for s in self.pipe.order if s in sel]

    def states(self) -> list[StatusRow]:
        """The state of every stage, in DAG order."""
        rows: dict[str, StatusRow] = {}
        for s in self.pipe.order:
            rec = self.receipt(s) or {}
            rows[s] = StatusRow(s, *self._state(s, rec or None, rows), key=rec.get("key", "")[:12],
                                **{k: rec.get(k) for k in ("duration_s", "finished", "peak_mem_mb")})
        return list(rows.values())

    def _state(self, s: str, rec: dict | None, rows: dict[str, StatusRow]) -> tuple[str, str]:
        spec = self.pipe.stages[s]
        if not self.available(s):
            return "not_implemented", f"module {spec.target} not found"
        if failed := self.folder.failure(s):
            return "failed", failed.get("cause", "")
        not_done = [r.stage for r in spec.inputs.values() if r.stage != SOURCE_STAGE and rows[r.stage].state != "done"
                    and not (r.optional and rows[r.stage].state == "not_implemented")]
        kp, problem = (None, f"upstream {', '.join(dict.fromkeys(not_done))} not done") if not_done else self.key_parts(s)
        if rec is None or kp is None:
            return ("missing" if rec is None else "stale"), problem
        why = self.why_stale(s, kp, rec)
        return ("stale", why) if why else ("done", "")

    def why_stale(self, stage: str, kp: KeyParts, rec: dict) -> str:
        """Why the receipt ``rec`` does not stand for ``kp`` (a key change, then outputs), '' when it does."""
        if kp.key != rec["key"]:
            return "; ".join(self.explain_diff(stage, kp, rec)) or "key changed"
        return self.folder.outputs_changed(stage, rec)

    def run_stage(self, stage: str, force: bool = False, incomplete: set[str] = frozenset(),
                  on_start: Callable[[], None] = lambda: None) -> StageResult:
        """Run ``stage`` if stale (or forced), calling ``on_start`` first. Skipped when a required
        input comes from a stage in ``incomplete`` (one that did not run or come from the cache now)."""
        spec, rec = self.pipe.stages[stage], self.receipt(stage)
        needs = [r.stage for r in spec.inputs.values() if r.stage in incomplete and not r.optional]
        kp, problem = (None, "") if needs or not self.available(stage) else self.key_parts(stage)
        if needs:
            res = StageResult(stage, "skipped", f"needs {needs[0]}, which did not complete")
        elif not self.available(stage):
            res = StageResult(stage, "not_implemented", f"not implemented yet (no module {spec.target})")
        elif kp is None:
            res = StageResult(stage, "skipped", problem)
        elif rec and not force and not self.why_stale(stage, kp, rec):
            res = StageResult(stage, "cached", "", rec.get("duration_s", 0.0))
        else:
            on_start()
            receipts = {s: {**r, "state": "done", "cache_hit": self.this_run.get(s) == "cached"}
                        for s in self.pipe.order if (r := self.receipt(s))}
            res = self.executor.execute(stage, kp, receipts)
        self.this_run[stage] = res.state
        return res
