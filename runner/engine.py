"""One scene under one pipeline: which stages to run, their states, and running them.

The parts, one job each: ``CacheKeys`` (keys.py: params, digests, keys, why a key changed),
``Executor`` (execute.py: a stage in a subprocess, validation) and ``RunsFolder`` (execute.py: the
runs folder, receipts, publish by rename). ``SceneRun`` plans with them.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .errors import SpecError
from .execute import Executor, RunsFolder, StageResult
from .keys import CacheKeys, KeyParts
from .params import did_you_mean
from .scene import Scene, load_scene
from .spec import SOURCE_STAGE, Pipeline, load_pipeline, module_available

__all__ = ["SceneRun", "StageResult", "StatusRow", "RunSummary", "KeyParts"]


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

    def __getitem__(self, name: str) -> Any:   # rows read by key (bench/run.py) keep working
        return getattr(self, name)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class RunSummary:
    results: list[StageResult] = field(default_factory=list)

    @property
    def failed(self) -> list[StageResult]:
        return [r for r in self.results if r.state == "failed"]


class SceneRun:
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
        self.folder = RunsFolder(self.runs, name)
        self.keys = CacheKeys(self.repo, self.scene, self.pipe, self.profile, self.folder)
        self.executor = Executor(self.repo, self.scene, self.pipe, self.profile, self.folder)
        self.this_run: dict[str, str] = {}   # stage -> ran / cached, for the report's stage table
        # the parts' answers, under the names the CLI, bench and tests use
        self.params, self.key_parts, self.explain_diff = self.keys.params, self.keys.key_parts, self.keys.explain_diff
        self.code_digest, self.stage_dir, self.receipt = self.keys.code_digest, self.folder.stage_dir, self.folder.receipt
        self.output_dir = self.folder.output_dir
        self.outputs_intact, self.clean = self.folder.outputs_intact, self.folder.clean

    def available(self, stage: str) -> bool:
        return module_available(self.pipe.stages[stage])

    def validate(self, stages: list[str] | None = None) -> None:
        """Resolve params of every implemented stage so bad params fail before anything runs."""
        for s in stages or self.pipe.order:
            if self.available(s):
                self.params(s)

    def select(self, only=None, from_=None, until=None) -> list[str]:
        """Stages in DAG order: ``only`` these, ``from_`` these and their downstream, ``until`` these
        and their upstream (intersected)."""
        sel = set(self.pipe.order)
        for flag, names in (("--only", only), ("--from", from_), ("--until", until)):
            for s in names or []:
                if s not in self.pipe.stages:
                    raise SpecError(f"{flag} {s}: unknown stage{did_you_mean(s, self.pipe.stages)}")
            if names:
                grow = {"--only": lambda s: set(), "--from": self.pipe.downstream, "--until": self.pipe.upstream}[flag]
                sel &= set().union(*({s} | grow(s) for s in names))
        return [s for s in self.pipe.order if s in sel]

    def states(self) -> list[StatusRow]:
        """The state of every stage, in DAG order."""
        rows: list[StatusRow] = []
        state_of: dict[str, str] = {}
        for s in self.pipe.order:
            rec = self.receipt(s) or {}
            row = StatusRow(s, key=rec.get("key", "")[:12], duration_s=rec.get("duration_s"),
                            finished=rec.get("finished"), peak_mem_mb=rec.get("peak_mem_mb"))
            row.state, row.reason = self._state(s, rec or None, state_of)
            state_of[s] = row.state
            rows.append(row)
        return rows

    def _state(self, s: str, rec: dict | None, state_of: dict[str, str]) -> tuple[str, str]:
        if not self.available(s):
            return "not_implemented", f"module {self.pipe.stages[s].target} not found"
        ups = [r.stage for r in self.pipe.stages[s].inputs.values() if r.stage != SOURCE_STAGE
               and not (r.optional and state_of.get(r.stage) == "not_implemented")]
        bad_up = list(dict.fromkeys(u for u in ups if state_of.get(u) != "done"))
        failed = self.folder.failure(s)
        if failed:
            return "failed", failed.get("cause", "")
        if bad_up:
            return ("missing" if rec is None else "stale"), f"upstream {', '.join(bad_up)} not done"
        kp, problem = self.key_parts(s)
        if rec is None or kp is None:
            return ("missing" if rec is None else "stale"), problem
        if kp.key != rec["key"]:
            return "stale", "; ".join(self.explain_diff(s, kp, rec)) or "key changed"
        ok, why = self.outputs_intact(s, rec)
        return ("done", "") if ok else ("stale", why)

    def plan_stage(self, stage: str, force: bool = False,
                   fresh: dict[str, dict] | None = None) -> StageResult | KeyParts:
        """What running ``stage`` means now: a StageResult when nothing has to run (cached, skipped,
        not implemented), else the KeyParts to execute."""
        if not self.available(stage):
            return StageResult(stage, "not_implemented", f"not implemented yet (no module {self.pipe.stages[stage].target})")
        kp, problem = self.key_parts(stage, fresh)
        if kp is None:
            return StageResult(stage, "skipped", problem)
        rec = self.receipt(stage)
        if rec and rec["key"] == kp.key and not force and self.outputs_intact(stage, rec)[0]:
            return StageResult(stage, "cached", "", rec.get("duration_s", 0.0))
        return kp

    def execute(self, stage: str, kp: KeyParts) -> StageResult:
        receipts = {s: {**r, "state": "done", "cache_hit": self.this_run.get(s) == "cached"}
                    for s in self.pipe.order if (r := self.receipt(s))}
        return self.executor.execute(stage, kp, receipts)

    def run_stage(self, stage: str, force: bool = False, fresh: dict[str, dict] | None = None) -> StageResult:
        """Run one stage if stale (or forced); returns what happened."""
        plan = self.plan_stage(stage, force, fresh)
        return plan if isinstance(plan, StageResult) else self.execute(stage, plan)
