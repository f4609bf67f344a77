"""The SfM cascade: try harder before failing, one logged try per step, stop at the first good model.

Steps (``Params.cascade`` picks and orders them; each reuses what an earlier one built):
- ``first``: the stage's own options (what bare pycolmap would do, plus the stage's SIFT threshold);
- ``wider``: with retrieval or sequential matching only, twice the neighbours per image (pycolmap
  matches only the new pairs), so a pair graph cut by the matching scheme is mended before blaming photos;
- ``relaxed``: the incremental mapper with relaxed initial-pair and absolute-pose thresholds
  (``colmap.RELAXED``);
- ``tuned``: SIFT tuned for small images (first octave upsampled 4x on images <= 640 px,
  domain-size pooling, affine shape, >= 8192 features) with guided matching and a 1.5 px
  verification threshold on small images, in a second database; ``tuned_relaxed``: the same with
  the relaxed thresholds;
- ``learned``: only with ``features_onnx`` and ``matcher_onnx`` (the user's ALIKED/SuperPoint and
  LightGlue ONNX files, learned.py), their keypoints and matches in a third database;
- ``global``: pycolmap's global mapper (GLOMAP) on the latest database;
- ``leftovers`` (Lowe's ratio 0.85), then ``leftovers_wide`` (0.9): start from the best model so far and
  register the images it left out (``colmap.continue_mapping``): every pair with such an image is
  matched again with the looser ratio test, a RANSAC least inlier share of 0.1 instead of 0.25 and,
  on small images, a 1 px verification threshold against the extra false matches; the model is
  re-triangulated and pycolmap's incremental mapper continues from it with the relaxed thresholds.
  Views over the whole sphere lie 40-55 deg apart and see the object differently: their few
  matches that pass the 0.8 ratio test leave them out, or pose them on so few points that the
  outlier filter leaves them under 12. Only the left-out images' pairs get the looser matching; a
  whole database matched at 0.9 gave wrong models (0 of 19 within 5 deg of the truth on the bust);
- ``merge``: partial models of one try that share >= 3 images, joined into one (``colmap.merge_models``).

Each try's largest model is outlier-filtered and bundle-adjusted (``colmap.refine``) before it is
counted. A try that registers ``ceil(target_fraction x images)`` images ends the cascade; otherwise
the try with the most registered images wins. Every try's models leave out images that observe
fewer than 12 points, after mapping and again after each round of the outlier filter (the global
mapper, a relaxed threshold or a merge can pose an image on a handful of matches, and the filter
can leave it fewer), so a try's count is what it delivers. The largest model also leaves out the images
whose verified pairs contradict their poses (``colmap.drop_inconsistent_images``: a view posed on a
dozen near-planar points can take the flipped pose those points also fit; sphere vase, top view
36-44 deg off), so such a try counts them as missing and the cascade goes on. Every try is an ``Attempt`` record (registered count, model sizes, median reprojection
error, seconds), logged as it finishes, stored in the camera_set's stats and named in the failure
message. Tries and their models are checkpointed in the work folder, so a killed run
resumes after the last finished try.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import pycolmap

from . import colmap, learned
from .colmap import RELAXED, CameraGroup, SfmOptions, SfmResult
from .learned import LearnedModels

log_ = logging.getLogger("stage.sfm")


@dataclass(frozen=True)
class Step:
    name: str
    what: str                          # one phrase for the log and the error message
    database: str = "base"             # base | tuned | learned | latest: which feature/match database it maps
    mapper: str | None = None          # None: the stage's mapper; incremental | global
    relaxed: bool = False              # relaxed incremental-mapper thresholds
    widen: bool = False                # twice the retrieval/sequential neighbours first
    merge: bool = False                # merge the partial models of an earlier try
    leftovers: float = 0.0             # > 0: register the best model's left-out images, their pairs at this ratio


STEPS: dict[str, Step] = {s.name: s for s in (
    Step("first", "the stage's options"),
    Step("wider", "twice the matching neighbours", widen=True),
    Step("relaxed", "relaxed init/abs-pose thresholds", mapper="incremental", relaxed=True),
    Step("tuned", "small-image SIFT + guided matching", database="tuned", mapper="incremental"),
    Step("tuned_relaxed", "small-image SIFT, relaxed thresholds", database="tuned", mapper="incremental", relaxed=True),
    Step("learned", "learned features + matcher (ONNX)", database="learned", mapper="incremental"),
    Step("global", "global mapper (GLOMAP)", database="latest", mapper="global"),
    Step("leftovers", "left-out images' pairs matched again at ratio 0.85, mapping continued", relaxed=True,
         leftovers=0.85),
    Step("leftovers_wide", "left-out images' pairs matched again at ratio 0.9, mapping continued", relaxed=True,
         leftovers=0.9),
    Step("merge", "partial models merged where they share images", merge=True),
)}
DEFAULT_CASCADE = ("first", "wider", "relaxed", "tuned", "tuned_relaxed", "learned", "global", "leftovers",
                   "leftovers_wide", "merge")
LEFTOVER_MIN_INLIER_RATIO = 0.1   # RANSAC's least inlier share for the left-out images' pairs (COLMAP: 0.25)
LEFTOVER_VERIFY_PX = 1.0          # their verification threshold on small images (the tuned database: 1.5)


@dataclass(frozen=True)
class Attempt:
    """One try of the cascade and what it gave."""
    step: str
    what: str
    registered: int                    # images in the try's largest (or merged) model
    images: int
    model_sizes: tuple[int, ...]       # registered images per model, largest first
    median_error_px: float | None      # median reprojection error of that model's points
    seconds: float                     # the try's own work, refinement of its largest model included
    skipped: str = ""                  # why the step did not run ("" when it ran)
    refine: dict = field(default_factory=dict)  # colmap.refine's figures for the largest model, and refine_s

    def line(self) -> str:
        if self.skipped:
            return f"sfm try {self.step}: skipped ({self.skipped})"
        parts = f" in models of {list(self.model_sizes)}" if len(self.model_sizes) > 1 else ""
        err = "" if self.median_error_px is None else f", median reprojection error {self.median_error_px:.2f} px"
        return f"sfm try {self.step} ({self.what}): {self.registered} of {self.images} registered{parts}{err}, " \
               f"{self.seconds:.1f} s"

    def short(self) -> str:
        return f"{self.step} skipped" if self.skipped else f"{self.step} {self.registered}"


@dataclass(frozen=True)
class Plan:
    steps: tuple[str, ...] = DEFAULT_CASCADE
    target_fraction: float = 0.95      # a try registering this share of the images ends the cascade
    small_images: bool = False         # images <= 640 px: the tuned SIFT upsamples 4x and verifies at 1.5 px
    learned: LearnedModels | None = None  # the user's ONNX features + matcher for the ``learned`` try


def check_steps(steps: Sequence[str]) -> tuple[str, ...]:
    """The cascade's step names, checked; raises ValueError naming the unknown one."""
    bad = [s for s in steps if s not in STEPS]
    if bad or not steps:
        raise ValueError(f"unknown step {bad[0]!r}" if bad else "no steps")
    return tuple(steps)


def step_options(step: Step, opts: SfmOptions, small: bool, latest: SfmOptions | None = None) -> SfmOptions:
    """The options one step runs with: the stage's (or, for ``database: latest``, those the latest
    database was built with), changed where the step says."""
    if step.database == "latest" and latest is not None:
        opts = latest
    if step.database == "tuned":
        opts = replace(opts, first_octave=-2 if small else opts.first_octave, domain_size_pooling=True,
                       estimate_affine_shape=True, max_num_features=max(8192, opts.max_num_features),
                       guided_matching=True, verify_max_error=1.5 if small else opts.verify_max_error)
    if step.widen or step.database == "tuned":
        opts = replace(opts, retrieval_neighbors=2 * opts.retrieval_neighbors,
                       sequential_overlap=2 * opts.sequential_overlap)
    if step.relaxed:
        opts = replace(opts, thresholds=RELAXED)
    return replace(opts, mapper=step.mapper or opts.mapper)


def _database(folder: Path, image_dir: Path, groups: Sequence[CameraGroup], opts: SfmOptions, marker: str,
              timings: dict, log: logging.Logger) -> Path:
    """Features and matches in ``folder/database.db`` (resumable: ``*.done`` markers)."""
    folder.mkdir(parents=True, exist_ok=True)
    db = folder / "database.db"
    if not colmap.is_done(folder, "extract"):
        t = time.perf_counter()
        colmap.extract(db, image_dir, groups, opts)
        colmap.mark_done(folder, "extract")
        timings[f"{marker}extract_s"] = time.perf_counter() - t
        log.info("features of %d images in %.1fs", sum(len(g.names) for g in groups), timings[f"{marker}extract_s"])
    done = f"match_{opts.matching}_{opts.retrieval_neighbors}_{opts.sequential_overlap}"
    if not colmap.is_done(folder, "match") or (opts.matching != "exhaustive" and not colmap.is_done(folder, done)):
        t = time.perf_counter()
        if not colmap.is_done(folder, "match"):  # a run killed mid-matching: match every pair again, as a fresh run
            colmap.clear_matches(db)              # does (pycolmap resuming the pairs left gave other poses)
        colmap.match(db, opts, folder)
        colmap.mark_done(folder, "match")
        colmap.mark_done(folder, done)
        timings[f"{marker}match_s"] = timings.get(f"{marker}match_s", 0.0) + time.perf_counter() - t
        log.info("%s matching in %.1fs", opts.matching, time.perf_counter() - t)
    return db


def _save(folder: Path, att: Attempt, models: Sequence[pycolmap.Reconstruction], db: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    for k, m in enumerate(models):
        (folder / "models" / str(k)).mkdir(parents=True)
        m.write_binary(str(folder / "models" / str(k)))
    (folder / "attempt.json").write_text(json.dumps({**asdict(att), "database": str(db)}) + "\n")


def _load(folder: Path) -> tuple[Attempt, list[pycolmap.Reconstruction], Path] | None:
    f = folder / "attempt.json"
    if not f.exists():
        return None
    d = json.loads(f.read_text())
    db = Path(d.pop("database"))
    att = Attempt(**{**d, "model_sizes": tuple(d["model_sizes"])})
    n = len(list((folder / "models").glob("*"))) if (folder / "models").exists() else 0
    return att, [pycolmap.Reconstruction(str(folder / "models" / str(k))) for k in range(n)], db


def _best(tries: list[tuple[Attempt, list, Path]]) -> int | None:
    """Index of the try with the most registered images (the earliest of equals), None without one."""
    ok = [k for k, (a, ms, _) in enumerate(tries) if ms and a.registered]
    return max(ok, key=lambda k: (tries[k][0].registered, -k)) if ok else None


def _leftover_options(step: Step, built: SfmOptions, small: bool) -> SfmOptions:
    """How the left-out images' pairs are matched: as their database was, with the looser ratio test,
    the lower RANSAC inlier share, 1 px verification on small images, and the relaxed mapper thresholds."""
    return replace(built, match_max_ratio=step.leftovers, verify_min_inlier_ratio=LEFTOVER_MIN_INLIER_RATIO,
                   verify_max_error=LEFTOVER_VERIFY_PX if small else built.verify_max_error, thresholds=RELAXED,
                   mapper="incremental")


def _run_step(step: Step, opts: SfmOptions, db: Path, image_dir: Path, work: Path,
              earlier: list[tuple[Attempt, list, Path]]) -> tuple[list[pycolmap.Reconstruction], str]:
    """(models largest first, why skipped or "")."""
    if step.merge:
        multi = [(a, ms, d) for a, ms, d in earlier if len(ms) > 1]
        if not multi:
            return [], "no try left several partial models"
        a, ms, d = max(multi, key=lambda x: len({ms_.images[i].name for ms_ in x[1] for i in ms_.reg_image_ids()}))
        merged = colmap.merge_models([pycolmap.Reconstruction(m) for m in ms], d, image_dir, work / "merge", opts)
        if merged is None:
            return [], f"the models of try {a.step} share < 3 images"
        colmap.drop_weak_images(merged)
        return [merged], ""
    scratch = work / "mapping"
    shutil.rmtree(scratch, ignore_errors=True)
    models = colmap.map_images(db, image_dir, scratch, opts)
    shutil.rmtree(scratch, ignore_errors=True)
    return models, ""


def _why_not(step: Step, opts: SfmOptions, plan: Plan) -> str:
    """Why ``step`` cannot map anything here ("" when it can; the leftover steps are checked in run_cascade)."""
    if step.widen and opts.matching == "exhaustive":
        return "matching is exhaustive already"
    if step.database == "learned" and plan.learned is None:
        return "no sfm.features_onnx / sfm.matcher_onnx given"
    return ""


def _step_database(step: Step, opts: SfmOptions, plan: Plan, image_dir: Path, groups: Sequence[CameraGroup],
                   work: Path, db: Path, timings: dict, log: logging.Logger) -> Path:
    """The database ``step`` maps, built or extended first where it needs that."""
    if step.database == "latest" and db.exists():  # built (and matched) by an earlier try
        return db
    if step.database == "learned":
        return _learned_database(work / "learned", image_dir, groups, opts, plan, work / "database.db", timings, log)
    where = work / "tuned" if step.database == "tuned" else work
    return _database(where, image_dir, groups, opts, "tuned_" if step.database == "tuned" else "", timings, log)


def _learned_database(folder: Path, image_dir: Path, groups: Sequence[CameraGroup], opts: SfmOptions, plan: Plan,
                      base: Path, timings: dict, log: logging.Logger) -> Path:
    db = folder / "database.db"
    if not colmap.is_done(folder, "learned"):
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        t = time.perf_counter()
        pairs = None
        if opts.matching != "exhaustive":  # the pairs the base database's matching chose
            names, edges = colmap.verified_pairs(base, min_inliers=0)
            pairs = [(names[i], names[j]) for i, j in edges]
        readers = [(g.names, colmap.reader_options(g, opts, image_dir)) for g in groups]
        n = learned.build_database(db, image_dir, [x for g in groups for x in g.names], readers, plan.learned,
                                   pairs, opts.num_threads, opts.seed)
        colmap.mark_done(folder, "learned")
        timings["learned_s"] = time.perf_counter() - t
        log.info("learned features and matches of %d pairs in %.1fs", n, timings["learned_s"])
    return db


def _static(db: Path) -> bool:
    """True when the verified pairs of ``db`` show no camera movement (``PairGraph.shows_no_movement``: no other features can help)."""
    return (colmap.pair_graph(db) if db.exists() else colmap.PairGraph()).shows_no_movement()


def run_cascade(image_dir: Path, groups: Sequence[CameraGroup], work: Path, opts: SfmOptions,
                plan: Plan = Plan(), log: logging.Logger = log_) -> SfmResult:
    """Run the plan's steps until one registers the target share; refine and return the best model."""
    work.mkdir(parents=True, exist_ok=True)
    names = [n for g in groups for n in g.names]
    need = max(3, math.ceil(plan.target_fraction * len(names)))
    if (work / "cascade.json").exists() and (work / "model" / "images.bin").exists():
        return _resume(work, names)
    timings: dict[str, float] = {}
    tries: list[tuple[Attempt, list, Path]] = []
    db, latest = work / "database.db", None
    built: dict[str, SfmOptions] = {}  # database path -> the options it was built with
    for k, name in enumerate(plan.steps):
        step = STEPS[name]
        folder = work / "tries" / f"{k:02d}_{name}"
        o = step_options(step, opts, plan.small_images, latest)
        why = "" if step.merge or step.leftovers else _why_not(step, o, plan)
        maps = not step.merge and not step.leftovers and not why
        if maps:
            latest = replace(o, mapper=opts.mapper, thresholds=opts.thresholds)
        done = _load(folder)
        if done is None:
            t = time.perf_counter()
            if maps:
                db = _step_database(step, o, plan, image_dir, groups, work, db, timings, log)
                built.setdefault(str(db), latest)
            if step.leftovers:
                models, why, copy = _leftovers(step, tries, built, plan, image_dir, work / name, log)
                db = copy or db
            else:
                models, why = ([], why) if why else _run_step(step, o, db, image_dir, work, tries)
            refined = _refine_largest(models, o, db) if models else {}
            top = models[0] if models else None
            att = Attempt(name, step.what, top.num_reg_images() if top else 0, len(names),
                          tuple(m.num_reg_images() for m in models), colmap.median_error(top) if top else None,
                          round(time.perf_counter() - t, 2), why, refined)
            _save(folder, att, models, db)
            done = (att, models, db)
        db = done[2]
        if maps:
            built.setdefault(str(db), latest)
        k0 = _best(tries)
        if step.leftovers and k0 is not None and str(tries[k0][2]) in built:  # the copy holds the same features
            built.setdefault(str(db), built[str(tries[k0][2])])
        tries.append(done)
        log.info(done[0].line())
        if done[0].registered >= need:
            break
        if k == 0 and _static(db):
            log.info("sfm: every matched pair shows no camera movement; no other try can help")
            break
    return _finish(work, names, tries, timings)


def _leftovers(step: Step, tries: list[tuple[Attempt, list, Path]], built: dict[str, SfmOptions], plan: Plan,
               image_dir: Path, work: Path, log: logging.Logger) -> tuple[list[pycolmap.Reconstruction], str, Path | None]:
    """The leftover step: (its model or none, why skipped or "", the database copy it mapped or None)."""
    k = _best(tries)
    if k is None:
        return [], "no earlier model to start from", None
    att, models, db = tries[k]
    if db.parent.name == "learned" or str(db) not in built:
        return [], f"the best model (try {att.step}) has no SIFT database of this run", None
    if att.registered >= att.images:
        return [], "every image is registered", None
    start = pycolmap.Reconstruction(models[0])
    rec, db2, pairs = colmap.continue_mapping(start, db, image_dir, work, _leftover_options(step, built[str(db)],
                                                                                            plan.small_images))
    if rec is None or rec.num_reg_images() == 0:
        return [], "", db2
    log.info("sfm try %s: started from try %s (%d registered), %d pairs matched again", step.name, att.step,
              att.registered, pairs)
    return [rec], "", db2


def _refine_largest(models: list[pycolmap.Reconstruction], opts: SfmOptions, db: Path) -> dict:
    """``colmap.refine`` on the largest model (in place; ``models`` re-sorted, largest first); its figures."""
    t = time.perf_counter()
    out = colmap.refine(models[0], opts, bool(colmap.known_camera_ids(db)), db)
    models.sort(key=lambda r: r.num_reg_images(), reverse=True)
    return {**out, "refine_s": round(time.perf_counter() - t, 2)}


def _finish(work: Path, names: list[str], tries: list[tuple[Attempt, list, Path]], timings: dict) -> SfmResult:
    """Checkpoint the best try's (refined) model as ``work/model`` and return the result."""
    best = max(range(len(tries)), key=lambda k: (tries[k][0].registered, -k))
    att, models, db = tries[best]
    rec = models[0] if models else pycolmap.Reconstruction()
    timings.update(att.refine)
    timings["cascade_s"] = sum(a.seconds for a, _, _ in tries)
    shutil.rmtree(work / "model", ignore_errors=True)
    (work / "model").mkdir()
    rec.write_binary(str(work / "model"))
    # the verified pair graph, for the failure message; not needed when every image registered
    graph = colmap.pair_graph(db) if att.registered < len(names) and db.exists() else colmap.PairGraph()
    (work / "cascade.json").write_text(json.dumps({"attempts": [asdict(a) for a, _, _ in tries], "chosen": best,
                                                   "graph": asdict(graph), "timings": timings}) + "\n")
    # the model read back, as a resumed run reads it: the same points in the same order, the same sums
    return _result(pycolmap.Reconstruction(str(work / "model")), names, [a for a, _, _ in tries], best, graph, timings)


def _resume(work: Path, names: list[str]) -> SfmResult:
    d = json.loads((work / "cascade.json").read_text())
    atts = [Attempt(**{**a, "model_sizes": tuple(a["model_sizes"])}) for a in d["attempts"]]
    keep = {k: v for k, v in d["timings"].items() if not k.endswith(("extract_s", "match_s"))}
    graph = colmap.PairGraph(**{**d["graph"], "groups": tuple(d["graph"]["groups"])})
    return _result(pycolmap.Reconstruction(str(work / "model")), names, atts, d["chosen"], graph, keep)


def _result(rec: pycolmap.Reconstruction, names: list[str], atts: list[Attempt], chosen: int,
            graph: colmap.PairGraph, timings: dict) -> SfmResult:
    reg = sorted(rec.images[i].name for i in rec.reg_image_ids())
    return SfmResult(rec, reg, sorted(set(names) - set(reg)), list(atts[chosen].model_sizes), timings, atts, graph,
                     chosen)


def failure_reason(res: SfmResult, matching: str, neighbors: int) -> str:
    """Why the images did not come together, from the verified pair graph: the photos (exhaustive
    matching found no link between the groups), the matching scheme (it never compared them), or the mapper."""
    groups = list(res.graph.groups)
    if groups and max(groups) == 1:
        return ("no image pair has 15 verified matches: take more overlapping photos of one textured scene from "
                "varied viewpoints (not identical shots), or give a larger max_image_size")
    if res.graph.shows_no_movement():
        return ("every matched pair shows no camera movement (identical shots, or a camera turning on one spot): "
                "take overlapping photos of one textured scene from varied viewpoints")
    if len(groups) > 1 and matching == "exhaustive":
        return (f"the matched pairs form {len(groups)} groups of {groups} images with no matches between them "
                "(unrelated scenes, or groups without overlap); put one scene per scenes/NAME/images/ folder or add "
                "photos that link the groups")
    if len(groups) > 1:
        how = f"{neighbors} nearest images each" if matching == "retrieval" else "neighbouring frames"
        return (f"{matching} matching ({how}) left the pair graph in {len(groups)} groups of {groups} images; "
                "set sfm.matching: exhaustive or raise sfm.retrieval_neighbors")
    return ("the images are linked by matches but the mapper could not chain them (wide baselines, little texture "
            "or small images); take more overlapping photos from closer viewpoints or give a larger max_image_size")


def tries_summary(res: SfmResult) -> str:
    """``first 2, relaxed 4, ...``: what each try registered."""
    return ", ".join(a.short() for a in res.attempts)
