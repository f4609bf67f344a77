"""Dask executor: each stage invocation is a Dask task; scenes and independent stages run in parallel.

Locally a ``LocalCluster`` on 127.0.0.1 (no dashboard); with ``DASK_SCHEDULER_ADDRESS`` an existing
cluster (e.g. dask-jobqueue workers on SLURM). Stage ``resources`` (``gpu: 1``) become Dask worker
resources when the cluster's workers advertise them. The driver holds each scene's lock; workers
publish atomically into ``runs/`` (which must be on storage all workers see).
"""
from __future__ import annotations

import os
from pathlib import Path

from .engine import DONE, RunSummary, SceneRun, StageResult


def _run_stage_task(repo: str, name: str, profile: str | None, stage: str, force: bool, runs_root: str,
                    scenes_root: str | None, *upstream: StageResult) -> StageResult:
    sr = SceneRun(Path(repo), name, profile=profile, runs_root=Path(runs_root),
                  scenes_root=Path(scenes_root) if scenes_root else None)
    return sr.blocked(stage, {u.stage for u in upstream if u.state not in DONE}) or sr.run_stage(stage, force=force)


def _client():
    from dask.distributed import Client, LocalCluster
    addr = os.environ.get("DASK_SCHEDULER_ADDRESS")
    if addr:
        return Client(addr), None
    n = int(os.environ.get("DASK_WORKERS", "2"))
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None)
    return Client(cluster), cluster


def run_dask(repo: Path, runs: list[tuple[SceneRun, list[str]]], force: set[str], profile: str | None) -> list[RunSummary]:
    client, cluster = _client()
    try:
        have = set()
        for w in client.scheduler_info().get("workers", {}).values():
            have |= set((w.get("resources") or {}).keys())
        all_futs = []
        for sr, stages in runs:
            futs: dict = {}
            for s in stages:
                spec = sr.pipe.stages[s]
                deps = [futs[r.stage] for r in spec.inputs.values() if r.stage in futs]
                res = {k: float(v) for k, v in spec.resources.items() if k in have and k != "cpus"}
                futs[s] = client.submit(_run_stage_task, str(repo), sr.scene.name, profile, s, s in force,
                                        str(sr.runs.parent), sr.scenes_root and str(sr.scenes_root), *deps, key=f"{sr.scene.name}-{s}-{os.getpid()}",
                                        resources=res or None, pure=False)
            all_futs.append((sr, stages, futs))
        out = []
        for sr, stages, futs in all_futs:
            summ = RunSummary()
            for i, s in enumerate(stages, 1):
                r = futs[s].result()
                summ.results.append(r)
                print(f"[{i}/{len(stages)}] {sr.scene.name}/{s}: {r.state}" + (f" ({r.message})" if r.message else ""),
                      flush=True)
            out.append(summ)
        return out
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
