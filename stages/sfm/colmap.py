"""pycolmap SfM: SIFT extraction, matching, incremental/global mapping, model merging, undistortion.

The feature/match database and the mapped models live in a work folder (the stage's checkpoint
folder): pycolmap skips images whose features are in the database and pairs already matched, so a
killed run resumes without re-extracting. Camera groups: one pycolmap camera per group (images of
one EXIF camera/size); a group with known K is a fixed PINHOLE camera (held constant in bundle
adjustment), others use ``camera_model`` with a focal prior. Matching: exhaustive, sequential
(video), or retrieval: a vocabulary tree built from the scene's own SIFT descriptors by pycolmap's
``VisualIndex`` (nothing downloaded), then pycolmap's vocab-tree matcher over each image's nearest
images; a pair graph that falls apart into groups is mended by matching across the groups.
"""
from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

log_ = logging.getLogger("stage.sfm")


@dataclass(frozen=True)
class CameraGroup:
    names: tuple[str, ...]            # image file names (relative to the image folder)
    K: np.ndarray | None = None       # known pinhole intrinsics, else estimated
    focal_px: float | None = None     # focal prior in pixels (EXIF), else 1.2 * max(w, h)


@dataclass(frozen=True)
class MapperThresholds:
    """Incremental mapper thresholds, named as in pycolmap's IncrementalMapperOptions (defaults: COLMAP's)."""
    init_min_num_inliers: int = 100
    init_min_tri_angle: float = 16.0
    abs_pose_min_num_inliers: int = 30
    abs_pose_min_inlier_ratio: float = 0.25
    min_model_size: int = 10


RELAXED = MapperThresholds(init_min_num_inliers=30, init_min_tri_angle=8.0, abs_pose_min_num_inliers=12,
                           abs_pose_min_inlier_ratio=0.1, min_model_size=3)


@dataclass(frozen=True)
class SfmOptions:
    max_image_size: int = 1200
    max_num_features: int = 4096
    camera_model: str = "SIMPLE_RADIAL"
    matching: str = "exhaustive"      # exhaustive | sequential | retrieval
    sequential_overlap: int = 10
    mapper: str = "incremental"       # incremental | global
    refine_principal_point: bool = False
    num_threads: int = -1
    seed: int = 0
    peak_threshold: float = 0.02 / 3   # SIFT DoG threshold (COLMAP's default); lower: more features
    guided_matching: bool = False
    domain_size_pooling: bool = False
    estimate_affine_shape: bool = False
    first_octave: int = -1            # -1: SIFT upsamples the image 2x first (COLMAP's default); -2: 4x
    verify_max_error: float = 4.0     # RANSAC threshold of the two-view verification, pixels
    verify_min_inlier_ratio: float = 0.25  # RANSAC: least inlier share of a pair's matches (COLMAP's default)
    match_max_ratio: float = 0.8      # SIFT matching: Lowe's ratio test (COLMAP's default)
    retrieval_neighbors: int = 30     # retrieval: images matched per image
    refine_outlier_factor: float = 2.0  # after mapping: drop points with error > this x median, re-run BA; 0: off
    refine_rounds: int = 3
    thresholds: MapperThresholds = field(default_factory=MapperThresholds)


@dataclass
class SfmResult:
    reconstruction: pycolmap.Reconstruction
    registered: list[str]             # image names
    unregistered: list[str]
    model_sizes: list[int]            # registered images per model of the chosen try, largest first
    timings: dict[str, float]
    attempts: list = field(default_factory=list)   # cascade.Attempt per try, in order
    graph: "PairGraph" = field(default_factory=lambda: PairGraph())  # of the chosen try's database
    chosen: int = 0                   # index of the try whose model this is


def is_done(work: Path, step: str) -> bool:
    return (work / f"{step}.done").exists()


def mark_done(work: Path, step: str) -> None:
    (work / f"{step}.done").write_text("ok\n")


def extract(db: Path, image_dir: Path, groups: Sequence[CameraGroup], opts: SfmOptions) -> None:
    """SIFT features of every image into ``db``, one camera per group."""
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = opts.max_image_size
    eo.sift.max_num_features = opts.max_num_features
    eo.sift.peak_threshold = opts.peak_threshold
    eo.sift.first_octave = opts.first_octave
    eo.sift.domain_size_pooling = opts.domain_size_pooling
    eo.sift.estimate_affine_shape = opts.estimate_affine_shape
    eo.num_threads = opts.num_threads
    readers = [reader_options(g, opts, image_dir) for g in groups]  # (a focal prior reads an image)
    pycolmap.Database.open(db).close()  # import_images wants the tables in place
    for g, ro in zip(groups, readers):  # image ids in name order first: the extractor's threads number them as they finish
        pycolmap.import_images(db, image_dir, pycolmap.CameraMode.SINGLE, list(g.names), ro)
    for g, ro in zip(groups, readers):
        pycolmap.extract_features(db, image_dir, image_names=list(g.names), camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=ro, extraction_options=eo,
                                  device=pycolmap.Device.auto)


def reader_options(g: CameraGroup, opts: SfmOptions, image_dir: Path) -> pycolmap.ImageReaderOptions:
    """The group's camera: fixed PINHOLE with its known K, else ``opts.camera_model`` with its focal prior."""
    ro = pycolmap.ImageReaderOptions()
    if g.K is not None:
        K = np.asarray(g.K, dtype=np.float64)
        ro.camera_model = "PINHOLE"
        ro.camera_params = ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    else:
        ro.camera_model = opts.camera_model
        if g.focal_px:
            ro.camera_params = _params_with_focal(opts.camera_model, float(g.focal_px), image_dir / g.names[0])
    return ro


def _params_with_focal(model: str, f: float, sample: Path) -> str:
    import cv2
    h, w = cv2.imread(str(sample), cv2.IMREAD_UNCHANGED).shape[:2]
    cam = pycolmap.Camera.create_from_model_name(1, model, f, w, h)
    return ",".join(repr(float(v)) for v in cam.params)


def _matching_options(opts: SfmOptions) -> tuple[pycolmap.FeatureMatchingOptions, pycolmap.TwoViewGeometryOptions]:
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opts.num_threads
    mo.guided_matching = opts.guided_matching
    mo.sift.max_ratio = opts.match_max_ratio
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.max_error = opts.verify_max_error
    vo.ransac.min_inlier_ratio = opts.verify_min_inlier_ratio
    # seeded per pair: with pycolmap's -1 each matcher thread's RANSAC draws continue from the pairs
    # that thread verified before, so the inliers (and the poses) depended on the thread count and,
    # after a kill mid-matching, on which pairs the resumed run had left to do (0.85 deg, soak demo)
    vo.ransac.random_seed = opts.seed
    return mo, vo


def clear_matches(db: Path) -> None:
    """Drop every pair's matches and verified geometry from ``db`` (the features stay)."""
    d = pycolmap.Database.open(db)
    try:
        d.clear_matches()
        d.clear_two_view_geometries()
    finally:
        d.close()


def match(db: Path, opts: SfmOptions, work: Path | None = None) -> None:
    """Match and verify image pairs into ``db`` (``work``: where retrieval keeps its vocabulary tree)."""
    mo, vo = _matching_options(opts)
    dev = pycolmap.Device.auto
    if opts.matching == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = opts.sequential_overlap
        po.quadratic_overlap = True  # links frames 2^k apart too: loop-ish overlap without a vocabulary tree
        pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, verification_options=vo, device=dev)
    elif opts.matching == "retrieval":
        po = pycolmap.VocabTreePairingOptions()
        po.vocab_tree_path = str(build_vocab_tree(db, Path(work or Path(db).parent) / "vocab_tree.bin", opts.num_threads))
        po.num_images = opts.retrieval_neighbors
        po.num_threads = opts.num_threads
        pycolmap.match_vocabtree(db, matching_options=mo, pairing_options=po, verification_options=vo, device=dev)
        link_groups(db, opts)
    else:
        pycolmap.match_exhaustive(db, matching_options=mo, verification_options=vo, device=dev)


def build_vocab_tree(db: Path, path: Path, num_threads: int = -1, words_per_image: int = 4,
                     train_per_word: int = 32) -> Path:
    """A vocabulary tree of the scene's own SIFT descriptors (pycolmap ``VisualIndex``), written to ``path``:
    ~``words_per_image`` words per image (256..4096), 10 k-means rounds on ``train_per_word`` samples per word
    (200 images: 1024 words from 33k descriptors)."""
    if path.exists():
        return path
    d = pycolmap.Database.open(db)
    try:
        per = [d.read_descriptors(im.image_id).data for im in d.read_all_images()]
    finally:
        d.close()
    words = int(np.clip(2 ** round(np.log2(max(1, words_per_image * len(per)))), 256, 4096))
    rng = np.random.default_rng(0)
    take = max(1, words * train_per_word // max(1, len(per)))
    sample = np.concatenate([x[rng.permutation(len(x))[:take]] for x in per if len(x)]).astype(np.float32)
    index = pycolmap.VisualIndex.create(sample.shape[1], 64)
    bo = pycolmap.VisualIndex.BuildOptions()
    bo.num_visual_words, bo.num_iterations, bo.num_rounds, bo.num_threads = words, 10, 1, num_threads
    index.build(bo, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, sample))
    tmp = path.with_suffix(".part")
    index.write(str(tmp))
    tmp.replace(path)
    return path


@dataclass(frozen=True)
class PairGraph:
    """A database's verified pair graph: image counts of its connected groups (largest first), its pairs,
    and how many of them show no camera movement (identical shots, or a camera turning on one spot)."""
    groups: tuple[int, ...] = ()
    pairs: int = 0
    static_pairs: int = 0

    def shows_no_movement(self) -> bool:
        """Every verified pair is static and they link most of the images (>= 3, >= half): one static
        pair among 20 wide-baseline views (the tower over the sphere) says nothing about the others."""
        linked = self.groups[0] if self.groups else 0
        return self.pairs > 0 and self.static_pairs == self.pairs and linked >= max(3, sum(self.groups) / 2)


STATIC = (pycolmap.TwoViewGeometryConfiguration.PANORAMIC, pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC)


def pair_graph(db: Path, min_inliers: int = 15) -> PairGraph:
    """The verified pair graph of ``db`` (pairs with >= ``min_inliers`` inlier matches)."""
    d = pycolmap.Database.open(db)
    try:
        ims = sorted(d.read_all_images(), key=lambda im: im.image_id)
        pos = {im.image_id: k for k, im in enumerate(ims)}
        pair_ids, geoms = d.read_two_view_geometries()
    finally:
        d.close()
    kept = [(p, g) for p, g in zip(pair_ids, geoms) if len(g.inlier_matches) >= min_inliers]
    edges = [tuple(pos[i] for i in pycolmap.pair_id_to_image_pair(p)) for p, _ in kept]
    return PairGraph(tuple(len(g) for g in graph_groups(len(ims), edges)), len(kept),
                     sum(g.config in STATIC for _, g in kept))


def verified_pairs(db: Path, min_inliers: int = 15) -> tuple[list[str], list[tuple[int, int]]]:
    """(image names by index, verified pairs as index pairs with >= ``min_inliers`` inlier matches)."""
    d = pycolmap.Database.open(db)
    try:
        ims = sorted(d.read_all_images(), key=lambda im: im.image_id)
        pos = {im.image_id: k for k, im in enumerate(ims)}
        pair_ids, counts = d.read_two_view_geometry_num_inliers()
    finally:
        d.close()
    edges = [tuple(pos[i] for i in pycolmap.pair_id_to_image_pair(p)) for p, c in zip(pair_ids, counts) if c >= min_inliers]
    return [im.name for im in ims], edges


def graph_groups(n: int, edges: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Connected groups of ``n`` nodes under ``edges`` (largest first)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    _, lab = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False)
    return sorted((np.flatnonzero(lab == k).tolist() for k in np.unique(lab)), key=len, reverse=True)


def link_groups(db: Path, opts: SfmOptions, per_group: int = 8, rounds: int = 3) -> None:
    """Where retrieval left the verified pair graph in several groups, match ``per_group`` images of each
    smaller group against as many of every other group (pycolmap's matcher on imported pairs)."""
    mo, vo = _matching_options(opts)
    for _ in range(rounds):
        names, edges = verified_pairs(db)
        groups = graph_groups(len(names), edges)
        if len(groups) < 2:
            return
        rng = np.random.default_rng(len(edges))
        picks = [[names[i] for i in rng.permutation(g)[:per_group]] for g in groups]
        pairs = {(a, b) for k, ga in enumerate(picks) for gb in picks[k + 1:] for a in ga for b in gb}
        path = Path(db).with_name("link_pairs.txt")
        path.write_text("".join(f"{a} {b}\n" for a, b in sorted(pairs)))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(path)
        pycolmap.match_image_pairs(db, matching_options=mo, pairing_options=po, verification_options=vo,
                                   device=pycolmap.Device.auto)


def known_camera_ids(db: Path) -> set[int]:
    """Database ids of the fixed PINHOLE cameras (known K)."""
    d = pycolmap.Database.open(db)
    try:
        return {c.camera_id for c in d.read_all_cameras() if c.model.name == "PINHOLE" and c.has_prior_focal_length}
    finally:
        d.close()


def map_images(db: Path, image_dir: Path, out: Path, opts: SfmOptions) -> list[pycolmap.Reconstruction]:
    """pycolmap's incremental (with ``opts.thresholds``) or global mapper; models largest first, each
    without the images that observe fewer than 12 points (``drop_weak_images``)."""
    out.mkdir(parents=True, exist_ok=True)
    fixed = known_camera_ids(db)
    if opts.mapper == "global":
        go = pycolmap.GlobalPipelineOptions()
        go.random_seed = opts.seed
        go.num_threads = opts.num_threads
        go.mapper.bundle_adjustment.refine_principal_point = opts.refine_principal_point and not fixed
        if fixed:
            go.mapper.bundle_adjustment.refine_focal_length = False
            go.mapper.bundle_adjustment.refine_extra_params = False
        models = pycolmap.global_mapping(db, image_dir, out, go)
    else:
        models = pycolmap.incremental_mapping(db, image_dir, out, _incremental_options(opts, fixed))
    for m in models.values():
        drop_weak_images(m)
    return sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)


def continue_mapping(rec: pycolmap.Reconstruction, db: Path, image_dir: Path, work: Path,
                     opts: SfmOptions) -> tuple[pycolmap.Reconstruction | None, Path, int]:
    """Register the images that ``rec`` (mapped from ``db``) left out: a copy of ``db`` in ``work``
    where every pair with an unregistered image is matched and verified again with ``opts``
    (pycolmap's matcher on imported pairs; the other pairs keep their matches), the model's points
    re-triangulated from it (pycolmap's triangulator: the outlier filter may have taken the points
    the left-out images see), then pycolmap's incremental mapper continued from the model with
    ``opts.thresholds``. Returns (the model or None, the copy's path, how many pairs were matched again)."""
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db2 = work / "database.db"
    shutil.copyfile(db, db2)
    reg = {rec.images[i].name for i in rec.reg_image_ids()}
    d = pycolmap.Database.open(db2)
    try:
        ids = {im.name: im.image_id for im in d.read_all_images()}
        left = sorted(set(ids) - reg)
        pairs = sorted({tuple(sorted((a, b))) for a in left for b in ids if b != a})
        for a, b in pairs:
            if d.exists_matches(ids[a], ids[b]):
                d.delete_matches(ids[a], ids[b])
            if d.exists_two_view_geometry(ids[a], ids[b]):
                d.delete_two_view_geometry(ids[a], ids[b])
    finally:
        d.close()
    if not pairs:
        return None, db2, 0
    (work / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    mo, vo = _matching_options(opts)
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = str(work / "pairs.txt")
    pycolmap.match_image_pairs(db2, matching_options=mo, pairing_options=po, verification_options=vo,
                               device=pycolmap.Device.auto)
    io = _incremental_options(opts, known_camera_ids(db2))
    (work / "triangulated").mkdir()
    rec = pycolmap.triangulate_points(rec, db2, image_dir, work / "triangulated", options=io)
    (work / "start").mkdir()
    rec.write_binary(str(work / "start"))
    (work / "mapped").mkdir()
    models = pycolmap.incremental_mapping(db2, image_dir, work / "mapped", io, input_path=work / "start")
    for m in models.values():
        drop_weak_images(m)
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    return best, db2, len(pairs)


def _incremental_options(opts: SfmOptions, fixed: set[int]) -> pycolmap.IncrementalPipelineOptions:
    """pycolmap's incremental mapper options with ``opts.thresholds``; ``fixed``: camera ids held constant."""
    th = opts.thresholds
    io = pycolmap.IncrementalPipelineOptions()
    io.random_seed = opts.seed
    io.num_threads = opts.num_threads
    io.ba_refine_principal_point = opts.refine_principal_point
    io.constant_cameras = fixed
    io.mapper.constant_cameras = fixed
    io.min_model_size = th.min_model_size
    io.mapper.init_min_num_inliers = th.init_min_num_inliers
    io.mapper.init_min_tri_angle = th.init_min_tri_angle
    io.mapper.abs_pose_min_num_inliers = th.abs_pose_min_num_inliers
    io.mapper.abs_pose_min_inlier_ratio = th.abs_pose_min_inlier_ratio
    return io


def _bundle_adjust(rec: pycolmap.Reconstruction, opts: SfmOptions, fixed: bool) -> None:
    bo = pycolmap.BundleAdjustmentOptions()
    bo.print_summary = False
    bo.refine_focal_length = bo.refine_extra_params = not fixed
    bo.refine_principal_point = opts.refine_principal_point and not fixed
    pycolmap.bundle_adjustment(rec, bo)


def refine(rec: pycolmap.Reconstruction, opts: SfmOptions, fixed: bool, db: Path | None = None) -> dict:
    """Drop points whose reprojection error exceeds ``refine_outlier_factor`` x the median, then the
    images left observing fewer than ``drop_weak_images``' minimum of points (their poses would float
    in the adjustment), then a global bundle adjustment; ``refine_rounds`` times. COLMAP keeps points
    up to 4 px, which on small images biases the poses (synthetic 256 px demo: median rotation error
    0.64 -> 0.19 deg). With the model's database ``db``, then the images whose poses its verified
    pairs contradict are de-registered (``drop_inconsistent_images``) and the rest adjusted again."""
    before = rec.compute_mean_reprojection_error()
    removed = dropped = 0
    for _ in range(opts.refine_rounds if opts.refine_outlier_factor > 0 else 0):
        rec.update_point_3d_errors()
        errs = np.array([p.error for p in rec.points3D.values()])
        if len(errs) < 50:
            break
        thr = opts.refine_outlier_factor * float(np.median(errs))
        for pid in [pid for pid, p in rec.points3D.items() if p.error > thr]:
            rec.delete_point3D(pid)
            removed += 1
        dropped += drop_weak_images(rec)
        if rec.num_reg_images() < 2:
            break
        _bundle_adjust(rec, opts, fixed)
    bad = drop_inconsistent_images(rec, db) if db is not None and Path(db).exists() and rec.num_reg_images() > 2 else []
    if bad:
        log_.info("sfm: %d image(s) de-registered, their verified pairs contradict their poses: %s", len(bad),
                  ", ".join(bad))
        dropped += drop_weak_images(rec)
        if rec.num_reg_images() >= 2:
            _bundle_adjust(rec, opts, fixed)
    rec.update_point_3d_errors()
    return {"refine_removed_points": removed, "refine_dropped_images": dropped, "refine_inconsistent_images": len(bad),
            "refine_error_before_px": float(before), "refine_error_after_px": float(rec.compute_mean_reprojection_error())}


def drop_weak_images(rec: pycolmap.Reconstruction, min_points: int = 12) -> int:
    """De-register images that observe fewer than ``min_points`` 3D points (the global mapper can pose an
    image on a handful of matches; the relaxed incremental mapper needs 12 inliers); returns how many."""
    weak = [rec.images[i].frame_id for i in rec.reg_image_ids() if rec.images[i].num_points3D < min_points]
    for f in set(weak):
        rec.deregister_frame(f)
    return len(weak)


EPIPOLAR_MIN_PX = 1.0        # least Sampson-error tolerance of the epipolar check, pixels
EPIPOLAR_ERROR_FACTOR = 5.0  # ... else this x the model's median reprojection error per observation
EPIPOLAR_FIT_RATIO = 0.5     # a pair contradicts the model when the model's pose fits < this x the matches its own fits
EPIPOLAR_OWN_MIN = 0.25      # ... and its own calibrated pose fits at least this share of them (else: no evidence)
EPIPOLAR_MIN_SHARE = 0.5     # an image keeps its pose when this share of its checked inlier matches agrees
EPIPOLAR_WEAK_SHARE = 0.5    # the per-image rule judges only images observing under this x the median points
EPIPOLAR_MIN_PARALLAX = 0.02  # pairs whose model baseline is under this x the scene depth are not checked
HOMOGRAPHY = (pycolmap.TwoViewGeometryConfiguration.PLANAR, pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
              pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC)


def _sampson_px(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, focal: float) -> np.ndarray:
    """Sampson distances (pixels, via ``focal``) of normalised homogeneous points ``x1`` <-> ``x2`` to ``E``."""
    Ex1, Etx2 = x1 @ E.T, x2 @ E
    num = np.sum(x2 * Ex1, 1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return focal * np.sqrt(num / np.maximum(den, 1e-300))


def _essential(rel: pycolmap.Rigid3d) -> np.ndarray:
    t = np.asarray(rel.translation, dtype=np.float64)
    t = t / np.linalg.norm(t)
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ rel.rotation.matrix()


@dataclass(frozen=True)
class PairCheck:
    """One verified pair of registered images under the model's poses."""
    a: str
    b: str
    inliers: int                  # the pair's verified inlier matches
    model_fit: float              # share of them within the tolerance of the model's epipolar geometry
    own_fit: float | None         # ... of the pair's own calibrated relative pose (None: not needed)
    verdict: str                  # agrees | contradicts | unclear (no calibrated pose fits them)


def epipolar_checks(rec: pycolmap.Reconstruction, db: Path, min_inliers: int = 15) -> tuple[list[PairCheck], float]:
    """The model's relative pose of every verified pair of its registered images (>= ``min_inliers``
    inlier matches in ``db``) checked against the pair's inlier matches: the share of them whose
    Sampson error under the essential matrix of the model's two poses lies within the tolerance,
    max(EPIPOLAR_MIN_PX, EPIPOLAR_ERROR_FACTOR x the model's median reprojection error per
    observation), against the
    share that a calibrated relative pose of the pair's own fits (pycolmap's estimate_relative_pose
    with the model's cameras, LO-RANSAC at the tolerance). The pair ``contradicts`` the model when the
    model fits under EPIPOLAR_FIT_RATIO x what its own pose fits, and is ``unclear`` when its own pose
    fits under EPIPOLAR_OWN_MIN of them (matches that fit no rigid motion); else it ``agrees``. Left
    out: pairs verified by a homography (PLANAR / PANORAMIC: a plane's matches fit two relative poses,
    so a flipped pose fits them too) and pairs whose model baseline is under EPIPOLAR_MIN_PARALLAX x
    the depth of their points (no epipolar geometry to check). Returns (checks, tolerance px)."""
    reg = {rec.images[i].name: i for i in rec.reg_image_ids()}
    d = pycolmap.Database.open(db)
    try:
        names = {im.image_id: im.name for im in d.read_all_images()}
        pair_ids, geoms = d.read_two_view_geometries()
        todo = []
        for p, g in zip(pair_ids, geoms):
            ia, ib = pycolmap.pair_id_to_image_pair(p)
            a, b = names.get(ia), names.get(ib)
            if a in reg and b in reg and len(g.inlier_matches) >= min_inliers and g.config not in HOMOGRAPHY:
                todo.append((a, b, ia, ib, np.asarray(g.inlier_matches)))
        kps = {i: np.asarray(d.read_keypoints(i), dtype=np.float64)[:, :2] for i in {x for t in todo for x in t[2:4]}}
    finally:
        d.close()
    depth: dict[str, float] = {}
    errors = [np.zeros(0)]
    for n, i in reg.items():
        im = rec.images[i]
        seen = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        x = np.array([a for a, _ in seen], dtype=np.float64).reshape(-1, 2)
        X = np.array([b for _, b in seen], dtype=np.float64).reshape(-1, 3)
        Xc = X @ im.cam_from_world().rotation.matrix().T + im.cam_from_world().translation
        depth[n] = float(np.median(Xc[:, 2])) if len(Xc) else 0.0
        front = Xc[:, 2] > 0
        if front.any():
            errors.append(np.linalg.norm(rec.cameras[im.camera_id].img_from_cam(Xc[front]) - x[front], axis=1))
    # per observation, not per point (a point's error is its track's mean: one mis-posed image raises them all)
    e = np.concatenate(errors)
    tol = max(EPIPOLAR_MIN_PX, EPIPOLAR_ERROR_FACTOR * float(np.median(e)) if len(e) else 0.0)
    ro = pycolmap.RANSACOptions()
    ro.max_error, ro.random_seed, ro.max_num_trials = tol, 0, 10000
    out = []
    for a, b, ia, ib, m in todo:
        A, B = rec.images[reg[a]], rec.images[reg[b]]
        rel = B.cam_from_world() * A.cam_from_world().inverse()
        if not float(np.linalg.norm(rel.translation)) > EPIPOLAR_MIN_PARALLAX * max(depth[a], depth[b]):
            continue
        ca, cb = rec.cameras[A.camera_id], rec.cameras[B.camera_id]
        p1, p2 = kps[ia][m[:, 0]], kps[ib][m[:, 1]]
        x1, x2 = np.c_[ca.cam_from_img(p1), np.ones(len(m))], np.c_[cb.cam_from_img(p2), np.ones(len(m))]
        f = 0.5 * (ca.mean_focal_length() + cb.mean_focal_length())
        fit = float(np.mean(_sampson_px(_essential(rel), x1, x2, f) <= tol))
        own, verdict = None, "agrees"
        if fit < EPIPOLAR_FIT_RATIO:  # else it fits at least that share of what any pose could
            est = pycolmap.estimate_relative_pose(ca, p1, cb, p2, ro)
            own = 0.0 if est is None else float(np.mean(_sampson_px(_essential(est["cam2_from_cam1"]), x1, x2, f) <= tol))
            verdict = ("unclear" if own < EPIPOLAR_OWN_MIN else
                       "contradicts" if fit < EPIPOLAR_FIT_RATIO * own else "agrees")
        out.append(PairCheck(a, b, len(m), fit, own, verdict))
    return out, tol


def inconsistent_images(checks: Sequence[PairCheck], min_share: float = EPIPOLAR_MIN_SHARE,
                        weak: set[str] | None = None) -> list[str]:
    """The images whose poses the verified pairs contradict (``unclear`` pairs are left out). First the
    groups linked by agreeing pairs: every group but the largest that a pair to the largest
    contradicts (a part of the model posed apart from the rest, or one image that every pair to the
    rest contradicts); then each image left, of ``weak`` if given, whose agreeing pairs carry under
    ``min_share`` of the inlier matches of its checked pairs with the images kept. Images without such
    pairs stay. (A well-supported pose that some pairs contradict says more about those pairs: fox's
    far-apart frames verify wrong geometries on ~50 inliers.)"""
    used = [c for c in checks if c.verdict != "unclear"]
    names = sorted({n for c in used for n in (c.a, c.b)})
    if not names:
        return []
    pos = {n: k for k, n in enumerate(names)}
    agree = [c for c in used if c.verdict == "agrees"]
    groups = [{names[k] for k in g} for g in graph_groups(len(names), [(pos[c.a], pos[c.b]) for c in agree])]
    # the largest group; of equals, the one whose agreeing pairs hold the most inlier matches
    main = max(groups, key=lambda g: (len(g), sum(c.inliers for c in agree if c.a in g)))
    apart = [g for g in groups if g is not main and any(
        c.verdict == "contradicts" and ((c.a in g and c.b in main) or (c.b in g and c.a in main)) for c in used)]
    out = set().union(*apart) if apart else set()
    good = {n: 0 for n in names}
    total = {n: 0 for n in names}
    for c in used:
        if c.a not in out and c.b not in out:
            for n in (c.a, c.b):
                total[n] += c.inliers
                good[n] += c.inliers * (c.verdict == "agrees")
    return sorted(out) + sorted(n for n in names if n not in out and (weak is None or n in weak)
                                and good[n] < min_share * total[n])


def drop_inconsistent_images(rec: pycolmap.Reconstruction, db: Path) -> list[str]:
    """De-register the images whose poses the verified two-view geometries of ``db`` contradict
    (``epipolar_checks``, ``inconsistent_images``): an image posed on a few points can take a wrong
    pose that those points fit (a near-planar set has two), but its pairs' many inlier matches do not
    fit it. Returns their names."""
    checks, _ = epipolar_checks(rec, db)
    ids = {rec.images[i].name: i for i in rec.reg_image_ids()}
    npts = {n: rec.images[i].num_points3D for n, i in ids.items()}
    median = float(np.median(list(npts.values()))) if npts else 0.0
    bad = inconsistent_images(checks, weak={n for n, k in npts.items() if k < EPIPOLAR_WEAK_SHARE * median})
    for n in bad:
        rec.deregister_frame(rec.images[ids[n]].frame_id)
    return bad


def median_error(rec: pycolmap.Reconstruction) -> float | None:
    """Median reprojection error of the model's points, pixels (None without points)."""
    rec.update_point_3d_errors()
    errs = [p.error for p in rec.points3D.values()]
    return float(np.median(errs)) if errs else None


def _centres(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {rec.images[i].name: rec.images[i].projection_center() for i in rec.reg_image_ids()}


def merge_models(models: Sequence[pycolmap.Reconstruction], db: Path, image_dir: Path, work: Path,
                 opts: SfmOptions, min_shared: int = 3) -> pycolmap.Reconstruction | None:
    """Join partial models that share >= ``min_shared`` registered images into the largest: each is
    aligned by a robust Sim(3) of the shared images' centres (pycolmap.estimate_sim3d_robust), its own
    images are added with the aligned poses, then every point is re-triangulated (pycolmap's
    triangulator) and the whole model bundle-adjusted. None when no model shares enough images."""
    if len(models) < 2:
        return None
    poses = {im.name: im.cam_from_world() for im in (models[0].images[i] for i in models[0].reg_image_ids())}
    cams = {im.name: models[0].cameras[im.camera_id] for im in (models[0].images[i] for i in models[0].reg_image_ids())}
    merged, left = 0, list(models[1:])
    while left:
        base = {n: -(p.rotation.matrix().T @ p.translation) for n, p in poses.items()}
        best = max(left, key=lambda r: len(set(_centres(r)) & set(base)))
        src = _centres(best)
        shared = sorted(set(src) & set(base))
        left.remove(best)
        if len(shared) < min_shared:
            continue
        ro = pycolmap.RANSACOptions()
        ro.max_error = 0.05 * float(np.ptp(np.array([base[n] for n in shared]), 0).max() or 1.0)
        sim = pycolmap.estimate_sim3d_robust(np.array([src[n] for n in shared]), np.array([base[n] for n in shared]), ro)
        if sim is None or sim["num_inliers"] < min_shared:
            continue
        best.transform(sim["tgt_from_src"])
        for i in best.reg_image_ids():
            im = best.images[i]
            if im.name not in poses:
                poses[im.name], cams[im.name] = im.cam_from_world(), best.cameras[im.camera_id]
        merged += 1
    if not merged:
        return None
    rec = posed_reconstruction(db, {n: np.vstack([p.matrix(), [0, 0, 0, 1]]) for n, p in poses.items()}, cams)
    rec = triangulate(rec, db, image_dir, work, opts)
    _bundle_adjust(rec, opts, bool(known_camera_ids(db)))
    return rec


def posed_reconstruction(db: Path, poses: dict[str, np.ndarray],
                         cams: dict[str, pycolmap.Camera] | None = None) -> pycolmap.Reconstruction:
    """A reconstruction of the database's images named in ``poses`` (cam_from_world 4x4) without points;
    ``cams``: intrinsics per image name (else the database's camera)."""
    d = pycolmap.Database.open(db)
    rec = pycolmap.Reconstruction()
    try:
        for img in d.read_all_images():
            if img.name not in poses:
                continue
            if not rec.exists_camera(img.camera_id):
                cam = d.read_camera(img.camera_id)
                if cams and img.name in cams:
                    cam.params = cams[img.name].params
                rec.add_camera_with_trivial_rig(cam)
            kp = np.asarray(d.read_keypoints(img.image_id), dtype=np.float64)[:, :2]
            im = pycolmap.Image(name=img.name, camera_id=img.camera_id, image_id=img.image_id, keypoints=kp)
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(np.asarray(poses[img.name], dtype=np.float64)[:3, :4]))
    finally:
        d.close()
    return rec


# -- undistortion -------------------------------------------------------------------------------
def opencv_camera(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> pycolmap.Camera:
    """pycolmap camera of pinhole K + OpenCV distortion [k1, k2, p1, p2, k3] (PINHOLE when all zero)."""
    K = np.asarray(K, dtype=np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    if not np.any(d):
        cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 1.0, width, height)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    elif d[4] == 0:
        cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 1.0, width, height)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[:4]]
    else:
        cam = pycolmap.Camera.create_from_model_name(1, "FULL_OPENCV", 1.0, width, height)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[:4], d[4], 0, 0, 0, 0, 0, 0, 0]
    return cam


def undistort(image_path: Path, cam: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    """(RGB [H, W, 3] uint8, pinhole K [3, 3]). Pinhole cameras pass through unchanged (same size);
    others go through pycolmap's undistortion (no blank pixels, size close to the input's)."""
    from stages.common.io import read_rgb
    if cam.model.name in ("PINHOLE", "SIMPLE_PINHOLE"):
        return read_rgb(image_path), np.asarray(cam.calibration_matrix(), dtype=np.float64)
    bmp = pycolmap.Bitmap.from_array(read_rgb(image_path))
    out, ucam = pycolmap.undistort_image(pycolmap.UndistortCameraOptions(), bmp, cam)
    rgb = np.asarray(out.to_array(), dtype=np.uint8)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, 2)
    return rgb, np.asarray(ucam.calibration_matrix(), dtype=np.float64)


def triangulate_known(image_dir: Path, names: Sequence[str], cams: Sequence[pycolmap.Camera],
                      cam_from_world: Sequence[np.ndarray], work: Path, opts: SfmOptions) -> pycolmap.Reconstruction:
    """Sparse points for known poses: features + matches into ``work``, then pycolmap's triangulator."""
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    if not is_done(work, "extract"):
        eo = pycolmap.FeatureExtractionOptions()
        eo.max_image_size, eo.sift.max_num_features, eo.num_threads = opts.max_image_size, opts.max_num_features, opts.num_threads
        for n, c in zip(names, cams):
            ro = pycolmap.ImageReaderOptions()
            ro.camera_model = c.model.name
            ro.camera_params = ",".join(repr(float(v)) for v in c.params)
            pycolmap.extract_features(db, image_dir, image_names=[n], camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=ro, extraction_options=eo, device=pycolmap.Device.auto)
        mark_done(work, "extract")
    if not is_done(work, "match"):
        match(db, opts, work)
        mark_done(work, "match")
    return triangulate(posed_reconstruction(db, dict(zip(names, cam_from_world))), db, image_dir, work, opts)


def triangulate(rec: pycolmap.Reconstruction, db: Path, image_dir: Path, work: Path,
                opts: SfmOptions) -> pycolmap.Reconstruction:
    """Points for the posed images of ``rec`` by pycolmap's triangulator (poses held fixed)."""
    out = work / "triangulated"
    out.mkdir(parents=True, exist_ok=True)
    io = pycolmap.IncrementalPipelineOptions()
    io.num_threads = opts.num_threads
    return pycolmap.triangulate_points(rec, db, image_dir, out, options=io)
