"""Kill soak (``make soak``; slow): SIGKILL the runner at >= 20 moments spread over all stages of a
small demo (including mid-checkpoint-write and mid-publish), resume each time, and check that no
published output is ever partial and the final outputs match an uninterrupted run."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from data_schemas.payload import check_artifact
from stages.common.cameras import read_camera_set
from stages.evaluate.poses import camera_alignment, match_cameras, pose_errors

REPO = Path(__file__).resolve().parents[1]
SCENE = """source: synthetic
object: vase
views: 24
resolution: 256
seed: 0
params:
  sfm: {num_threads: 1}
  wavelet_ae: {steps: 120, checkpoint_every: 20}
  sdf: {warm_steps: 80, warm_points: 4096, iterations: 240, rays: 256, patch_rays: 256, checkpoint_every: 20}
  mesh: {resolution: 96}
"""
TRAINING = {"wavelet_ae", "sdf"}
N_KILLS = int(os.environ.get("SOAK_KILLS", "20"))


def _env(tmp: Path, runs: str, pause: float = 0.0) -> dict:
    env = dict(os.environ)
    env.update(RUNNER_RUNS_DIR=str(tmp / runs), RUNNER_SCENES_DIR=str(tmp / "scenes"), RUNNER_NO_TQDM="1")
    if pause:
        env["RUNNER_TEST_PUBLISH_PAUSE"] = str(pause)
    return env


def _run(tmp: Path, runs: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runner", "run", "soak"], cwd=REPO, env=_env(tmp, runs),
                          capture_output=True, text=True, timeout=1800)


def _check_published(runs: Path) -> list[str]:
    """Every stage folder with a receipt holds complete, valid outputs matching the receipt."""
    problems = []
    for d in sorted(p for p in runs.iterdir() if p.is_dir() and not p.name.startswith(".")):
        rec_path = d / "_stage.json"
        if not rec_path.exists():
            continue
        rec = json.loads(rec_path.read_text())
        for name, o in rec["outputs"].items():
            try:
                check_artifact(d / name, o["schema"], f"{d.name}.{name}")
            except Exception as e:  # noqa: BLE001
                problems.append(f"{d.name}.{name}: {e}")
    return problems


def _collect_resumes(runs: Path, into: set[str]) -> None:
    """Add the 'resumed ... from checkpoint' lines in the training stages' logs (running or published)."""
    for s in TRAINING:
        for f in (runs / s / "log.txt", runs / ".scratch" / s / "log.txt"):
            if f.is_file():
                into.update(f"{s}: {l.strip()}" for l in f.read_text().splitlines() if "resumed" in l)


@pytest.mark.slow
def test_kill_soak(tmp_path):
    (tmp_path / "scenes/soak").mkdir(parents=True)
    (tmp_path / "scenes/soak/scene.yaml").write_text(SCENE)
    ref = _run(tmp_path, "ref")
    assert ref.returncode == 0, ref.stdout + ref.stderr
    ref_runs = tmp_path / "ref/soak"
    status = json.loads(subprocess.run([sys.executable, "-m", "runner", "status", "soak", "--json"], cwd=REPO,
                                       env=_env(tmp_path, "ref"), capture_output=True, text=True).stdout)["stages"]
    assert all(s["state"] == "done" for s in status), "edit no stage code while the soak runs"
    names = [s["stage"] for s in status]
    dur = {s["stage"]: max(s["duration_s"] or 0.5, 0.5) for s in status}
    rng = random.Random(0)
    kill_runs = tmp_path / "kill/soak"
    plan = []  # (stage, mode) spread over all stages, then the special moments
    while len(plan) < N_KILLS - 4:
        plan += [(s, "mid") for s in names]
    plan = plan[: N_KILLS - 4] + [("sdf", "checkpoint"), ("wavelet_ae", "checkpoint"), ("depth", "publish"),
                                  ("sdf", "publish")]
    log, lost = [], []   # lost: (training stage, seconds since its last checkpoint) per kill
    resumed: set[str] = set()  # 'resumed from checkpoint' lines of every attempt
    for stage, mode in plan:
        status = json.loads(subprocess.run([sys.executable, "-m", "runner", "status", "soak", "--json"], cwd=REPO,
                                           env=_env(tmp_path, "kill"), capture_output=True, text=True).stdout)
        if all(s["state"] == "done" for s in status["stages"] if s["stage"] in names):
            # everything finished: force the stage so there is something to interrupt
            subprocess.run([sys.executable, "-m", "runner", "clean", "soak", "--stage", stage], cwd=REPO,
                           env=_env(tmp_path, "kill"), capture_output=True)
        p = subprocess.Popen([sys.executable, "-m", "runner", "run", "soak"], cwd=REPO,
                             env=_env(tmp_path, "kill", pause=1.0 if mode == "publish" else 0.0),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        scratch = kill_runs / ".scratch" / stage
        deadline = time.time() + 600
        hit = False
        while time.time() < deadline and p.poll() is None:
            if mode == "mid" and (scratch / "_job.json").exists():
                time.sleep(rng.uniform(0.1, 0.9) * dur[stage])
                hit = True
                break
            if mode == "checkpoint" and any((kill_runs / ".checkpoints" / stage).rglob("*.tmp")):
                hit = True
                break
            if mode == "publish" and any((kill_runs / ".trash").glob(f"{stage}-*")) and not (kill_runs / stage).exists():
                hit = True
                break
            time.sleep(0.005)
        if p.poll() is None:
            if stage in TRAINING:  # steps since the last checkpoint are lost: estimate them from its age
                ck = list((kill_runs / ".checkpoints" / stage).rglob("*.pt")) if kill_runs.exists() else []
                age = time.time() - max(c.stat().st_mtime for c in ck) if ck else None
                lost.append((stage, age))
            p.send_signal(signal.SIGKILL)
        p.wait()
        time.sleep(0.2)
        problems = _check_published(kill_runs) if kill_runs.exists() else []
        assert not problems, problems
        _collect_resumes(kill_runs, resumed)
        log.append((stage, mode, hit))
    final = _run(tmp_path, "kill")
    assert final.returncode == 0, final.stdout + final.stderr
    assert not _check_published(kill_runs)
    hits = sum(h for _, _, h in log)
    print(f"\nkills: {len(log)}, at the intended moment: {hits}; per stage:",
          {s: sum(1 for x, _, h in log if x == s and h) for s in names})
    assert len(log) >= 20 and hits >= 0.6 * len(log)   # sub-second stages (masks) are often missed
    same, differ = [], []
    for s in names:
        a = json.loads((ref_runs / s / "_stage.json").read_text())["outputs"]
        b = json.loads((kill_runs / s / "_stage.json").read_text())["outputs"]
        (same if {k: v["digest"] for k, v in a.items()} == {k: v["digest"] for k, v in b.items()} else differ).append(s)
    print("bit-equal:", same, "differ:", differ)
    assert "ingest" in same, f"ingest is deterministic but differs after resume: {differ}"
    if "sfm" not in same:  # multi-threaded SfM is not bit-equal run to run: judge both against the GT cameras
        gt = read_camera_set(ref_runs / "ingest/gt", "cameras.json")[0]
        errs = {}
        for tag, runs in (("reference", ref_runs), ("resumed", kill_runs)):
            cams, _, _ = read_camera_set(runs / "sfm/cameras")
            pairs = match_cameras(cams, gt)
            errs[tag] = pose_errors(pairs, camera_alignment(pairs)[0], radius=1.0)
            errs[tag]["registered"] = len(cams)
        ca, _, _ = read_camera_set(ref_runs / "sfm/cameras")
        cb, _, _ = read_camera_set(kill_runs / "sfm/cameras")
        pairs = match_cameras(cb, ca)
        d = pose_errors(pairs, camera_alignment(pairs, keep=1.0)[0], radius=1.0)
        print("sfm not bit-equal; vs GT (reference / resumed): registered "
              f"{errs['reference']['registered']} / {errs['resumed']['registered']}, median rotation error "
              f"{errs['reference']['rot_deg_median']:.3f} / {errs['resumed']['rot_deg_median']:.3f} deg, median centre "
              f"error {100 * errs['reference']['center_err_spread_median']:.3f} / "
              f"{100 * errs['resumed']['center_err_spread_median']:.3f}% of the spread; resumed vs reference after "
              f"Sim(3): max rotation {d['rot_deg_max']:.3f} deg, median centre {100 * d['center_err_spread_median']:.3f}%")
        r, k = errs["reference"], errs["resumed"]
        assert k["registered"] >= r["registered"] - 1
        assert k["rot_deg_median"] <= max(2 * r["rot_deg_median"], r["rot_deg_median"] + 0.1)
        assert k["center_err_spread_median"] <= max(2 * r["center_err_spread_median"], 0.005)
    else:
        assert {"masks", "depth"} <= set(same), f"deterministic stages differ after resume: {differ}"
    ma = json.loads((ref_runs / "evaluate/metrics/metrics.json").read_text())
    mb = json.loads((kill_runs / "evaluate/metrics/metrics.json").read_text())
    print("chamfer_rel ref / resumed:", ma.get("chamfer_rel"), mb.get("chamfer_rel"))
    if ma.get("chamfer_rel") and mb.get("chamfer_rel"):
        # the fit amplifies a last-digit change: two sdf seeds of one scene differ by up to 31 % in
        # chamfer (the tower, docs/detail_history.md 2026-12-24). Resumed on bit-equal inputs the sdf
        # must land within 10 %; where an upstream stage is not bit-equal, within that spread
        inputs_equal = {"sfm", "masks", "depth", "wavelet_ae"} <= set(same)
        tol = 0.1 if inputs_equal else 0.5
        print(f"sdf inputs bit-equal: {inputs_equal}; chamfer tolerance {tol:.0%}")
        assert abs(ma["chamfer_rel"] - mb["chamfer_rel"]) <= tol * ma["chamfer_rel"] + 1e-4
    _collect_resumes(kill_runs, resumed)
    print(f"training attempts that resumed from a checkpoint: {len(resumed)}")
    for line in sorted(resumed):
        print("  ", line)
    assert any(l.startswith("sdf") for l in resumed), "no sdf attempt resumed from its checkpoint"
    for s in sorted(TRAINING):
        rec = json.loads((ref_runs / s / "_stage.json").read_text())
        steps = rec["params"].get("steps") or rec["params"]["iterations"] + rec["params"]["warm_steps"]
        rate = steps / max(rec["duration_s"], 1e-9)
        ages = [a for x, a in lost if x == s and a is not None]
        every = rec["params"]["checkpoint_every"]
        est = sum(min(a * rate, every) for a in ages)
        print(f"{s}: {len(ages)} kill(s) mid-training with a checkpoint on disk; steps redone ~{est:.0f} "
              f"(<= {every} per kill; {rate:.1f} steps/s in the reference run incl. setup)")
