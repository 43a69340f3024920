"""Camera poses from structure-from-motion (pycolmap), standing in for the paper's ORB-SLAM3.

1. Features on every image, training and test: COLMAP's SIFT, or ORB keypoints spread over a
   grid as ORB-SLAM spreads them (:mod:`objnerf.poses.orb`), written into COLMAP's database.
2. Matching: among the training images, sequential for an ordered trajectory and exhaustive for
   an unordered set; each test image against every training image. COLMAP verifies every pair
   geometrically.
3. Incremental mapping on the training images only, with the known intrinsics held fixed. The
   model is checked without the truth (:mod:`objnerf.poses.quality`); one that fails is
   rejected and mapping is tried again with the next seed.
4. Each test image is localised in the kept model, as a SLAM system tracks a frame it does not
   map from: its verified matches to the training images give 2D-3D correspondences through
   their triangulated points, and an absolute pose is estimated with the intrinsics fixed.
5. A robust similarity (scale, rotation, translation) from the estimated training poses to the
   true ones puts every pose in the world frame at metric scale (the truth is used for this
   alignment only, as an evaluation of SLAM poses would); test poses get the same similarity.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from objnerf.dataset import Dataset, Frame, Intrinsics
from objnerf.errors import ConfigError, ObjnerfError
from objnerf.evaluation.poses import align_poses
from objnerf.poses.quality import ModelQuality, QualityThresholds, measure_quality, quality_failures

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # COLMAP cameras look down +Z with +Y down
ALIGNMENT_INLIER_FRACTION = 0.05  # inlier threshold: this fraction of the trajectory's extent
SEEDS_PER_RUN = 1000  # mapping attempt k of stage seed s uses COLMAP seed s * 1000 + k


@dataclass
class SfmResult:
    poses: dict[str, np.ndarray]  # training frame name -> world-frame camera-to-world (OpenGL)
    test_poses: dict[str, np.ndarray]  # test frame name -> the same, for those that registered
    n_images: int
    alignment_inliers: int
    seconds: float
    keypoints_per_image: float
    quality: ModelQuality
    attempts: list[dict] = field(default_factory=list)  # one record a mapping attempt
    test_inliers: dict[str, int] = field(default_factory=dict)  # 2D-3D inliers of each localised test frame


@contextlib.contextmanager
def _work_folder(path: Path | None):
    if path is None:
        with tempfile.TemporaryDirectory(prefix="objnerf-sfm-") as folder:
            yield Path(folder)
        return
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def colmap_threads(threads: int) -> int:
    return -1 if threads <= 0 else threads


def check_config(cfg) -> None:
    if cfg.features not in ("sift", "orb"):
        raise ConfigError("poses.features", f"unknown feature type {cfg.features!r}; allowed: sift, orb")
    if cfg.matcher not in ("auto", "sequential", "exhaustive"):
        raise ConfigError("poses.matcher", f"unknown matcher {cfg.matcher!r}; allowed: auto, sequential, exhaustive")
    for key in ("max_features", "orb_features", "orb_cell_px", "mapping_attempts", "sequential_overlap"):
        if getattr(cfg, key) < 1:
            raise ConfigError(f"poses.{key}", f"must be at least 1, got {getattr(cfg, key)}")
    if cfg.test_match_images < 0:
        raise ConfigError("poses.test_match_images",
                          f"must be >= 0 (0: every training image), got {cfg.test_match_images}")
    if not 0 < cfg.orb_ratio <= 1:
        raise ConfigError("poses.orb_ratio", f"must be in (0, 1], got {cfg.orb_ratio}")
    for key in ("min_registered_fraction", "test_min_inlier_ratio"):
        if not 0 <= getattr(cfg, key) <= 1:
            raise ConfigError(f"poses.{key}", f"must be in [0, 1], got {getattr(cfg, key)}")


def estimate_poses(dataset: Dataset, frames: list[Frame], cfg, workdir: Path | None = None, seed: int = 0,
                   test_frames: list[Frame] = ()) -> SfmResult:
    """Map ``frames`` and localise ``test_frames`` in the same model; return the world-frame
    poses of those that registered. ``seed`` drives COLMAP's mapping and every RANSAC.
    ``workdir``: where COLMAP's database and models go (created, and removed afterwards); a fresh
    temporary folder if None."""
    import pycolmap

    check_config(cfg)
    if not 0 <= seed * SEEDS_PER_RUN + cfg.mapping_attempts < 2**31:  # COLMAP's seeds are 32-bit ints
        largest = (2**31 - cfg.mapping_attempts) // SEEDS_PER_RUN
        raise ConfigError("seed", f"must be in [0, {largest}) for poses=sfm, got {seed}")
    if len(frames) < 3:
        raise ObjnerfError("in_dir", f"structure-from-motion needs at least 3 training frames, got {len(frames)}")
    ordered = bool(dataset.extra.get("trajectory_ordered", False))
    matcher = cfg.matcher if cfg.matcher != "auto" else ("sequential" if ordered else "exhaustive")
    start = time.perf_counter()
    with _work_folder(workdir) as work:
        image_dir = work / "images"
        image_dir.mkdir()
        names = _link_images(image_dir, frames)
        test_names = _link_images(image_dir, test_frames)
        database = work / "database.db"
        pairs = [(names[i], names[j]) for i, j in _pairs(len(names), matcher, cfg.sequential_overlap)]
        pairs += [(test, train) for test in test_names for train in _spread(names, cfg.test_match_images)]
        if cfg.features == "sift":
            _sift_features(pycolmap, database, image_dir, names + test_names, dataset.intrinsics, cfg)
            _sift_matches(pycolmap, database, work / "pairs.txt", pairs, cfg, seed)
        else:
            descriptors = _orb_features(pycolmap, database, image_dir, names + test_names, dataset.intrinsics, cfg)
            _orb_matches(pycolmap, database, work / "pairs.txt", pairs, descriptors, cfg, seed)
        keypoints = _mean_keypoints(pycolmap, database)
        model, quality, attempts = _map_until_good(pycolmap, database, image_dir, work, names, ordered, cfg, seed)
        estimated = _world_from_cam_poses(model, names)
        localised, test_inliers = _localise_test_images(pycolmap, database, model, test_names, cfg, seed)
    poses, test_poses, alignment_inliers = _to_world(estimated, localised, frames, seed)
    return SfmResult(poses=poses, test_poses=test_poses, n_images=len(frames), alignment_inliers=alignment_inliers,
                     seconds=time.perf_counter() - start, keypoints_per_image=keypoints, quality=quality,
                     attempts=attempts, test_inliers=test_inliers)


def _to_world(estimated: dict[str, np.ndarray], localised: dict[str, np.ndarray], frames: list[Frame],
              seed: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], int]:
    """Training and test poses moved from the model's frame into the world's by the similarity
    that fits the training poses to the truth (test poses play no part in the fit). Returns both
    and the number of training cameras the robust fit kept as inliers."""
    if len(estimated) < 3:
        raise ObjnerfError("in_dir", f"structure-from-motion registered only {len(estimated)} of {len(frames)} "
                           "training images: too few to align to the world frame")
    truth = {frame.name: frame.gt_transform_matrix for frame in frames}
    names = sorted(estimated)
    estimated_poses = np.stack([estimated[name] for name in names])
    true_poses = np.stack([truth[name] for name in names])
    centres = true_poses[:, :3, 3]
    extent = float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)))
    similarity, inliers = align_poses(estimated_poses, true_poses,
                                      threshold=max(ALIGNMENT_INLIER_FRACTION * extent, 0.01), seed=seed)
    poses = dict(zip(names, similarity.apply_poses(estimated_poses)))
    test_names = sorted(localised)
    test_poses = {}
    if test_names:
        test_poses = dict(zip(test_names, similarity.apply_poses(np.stack([localised[name] for name in test_names]))))
    return poses, test_poses, int(inliers.sum())


def _link_images(image_dir: Path, frames: list[Frame]) -> list[str]:
    """COLMAP reads images from one folder: link each frame's image there, named by the frame."""
    names = []
    for frame in frames:
        name = f"{frame.name}{frame.image_path.suffix}"
        (image_dir / name).symlink_to(frame.image_path)
        names.append(name)
    return names


def _pairs(n: int, matcher: str, overlap: int) -> list[tuple[int, int]]:
    """Index pairs to match: every pair, or each image with its next ``overlap`` (and, as
    COLMAP's quadratic overlap, the ones 2^k further on).

    >>> _pairs(4, "sequential", 1)
    [(0, 1), (1, 2), (2, 3)]
    """
    if matcher == "exhaustive":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs = set()
    for i in range(n):
        for step in range(1, overlap + 1):
            for j in (i + step, i + 2 ** (step - 1)):
                if j < n and j != i:
                    pairs.add((i, j))
    return sorted(pairs)


def _spread(names: list[str], count: int) -> list[str]:
    """At most ``count`` of ``names``, evenly spaced (all of them if ``count`` is 0). A test image
    needs only enough training images to see its points in: the points of a sweep are tracked
    through many consecutive images, so every few of them see nearly all of them.

    >>> _spread(list("abcdefgh"), 3), _spread(list("abc"), 0)
    (['a', 'e', 'h'], ['a', 'b', 'c'])
    """
    if count == 0 or count >= len(names):
        return list(names)
    return [names[i] for i in np.round(np.linspace(0, len(names) - 1, count)).astype(int)]


def _write_pairs(path: Path, pairs: list[tuple[str, str]]) -> Path:
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def _verification_options(pycolmap, cfg, seed: int):
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.max_error = cfg.verify_max_error_px
    options.ransac.random_seed = seed
    return options


def _reader_options(pycolmap, intrinsics: Intrinsics):
    return pycolmap.ImageReaderOptions(
        camera_model="PINHOLE",
        camera_params=f"{intrinsics.fl_x},{intrinsics.fl_y},{intrinsics.cx},{intrinsics.cy}")


def _sift_features(pycolmap, database: Path, image_dir: Path, names: list[str], intrinsics: Intrinsics, cfg) -> None:
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = colmap_threads(cfg.threads)
    extraction.sift.max_num_features = cfg.max_features
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=_reader_options(pycolmap, intrinsics), extraction_options=extraction,
                              device=pycolmap.Device.cpu)


def _sift_matches(pycolmap, database: Path, pairs_file: Path, pairs: list[tuple[str, str]], cfg, seed: int) -> None:
    """COLMAP's SIFT matcher (ratio test and cross check) on the listed pairs, then verification."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = colmap_threads(cfg.threads)
    matching.guided_matching = cfg.guided_matching
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(_write_pairs(pairs_file, pairs))
    pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                               verification_options=_verification_options(pycolmap, cfg, seed),
                               device=pycolmap.Device.cpu)


def _orb_features(pycolmap, database: Path, image_dir: Path, names: list[str], intrinsics: Intrinsics,
                  cfg) -> dict[str, np.ndarray]:
    """ORB keypoints spread over a grid, and their descriptors, written into COLMAP's database.
    Returns the descriptors by image name, for matching."""
    import cv2

    from objnerf.poses.orb import grid_keypoints

    pycolmap.Database.open(database).close()  # import_images wants the file to exist
    pycolmap.import_images(database, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, image_names=names,
                           options=_reader_options(pycolmap, intrinsics))
    found = {}
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        for image in db.read_all_images():
            grey = cv2.imread(str(image_dir / image.name), cv2.IMREAD_GRAYSCALE)
            points, descriptors = grid_keypoints(grey, cfg.orb_features, cfg.orb_cell_px, cfg.orb_fast_threshold)
            db.write_keypoints(image.image_id, points)
            db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.UNDEFINED,
                                                                             descriptors))
            found[image.name] = descriptors
    return found


def _orb_matches(pycolmap, database: Path, pairs_file: Path, pairs: list[tuple[str, str]],
                 descriptors: dict[str, np.ndarray], cfg, seed: int) -> None:
    """Mutual ratio-test Hamming matches on the listed pairs, then COLMAP's verification."""
    from objnerf.poses.orb import mutual_ratio_matches

    matched = []
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        for a, b in pairs:
            found = mutual_ratio_matches(descriptors[a], descriptors[b], cfg.orb_ratio)
            if len(found):
                db.write_matches(ids[a], ids[b], found)
                matched.append((a, b))
    pycolmap.verify_matches(database, _write_pairs(pairs_file, matched), _verification_options(pycolmap, cfg, seed))


def _mapping_options(pycolmap, cfg, names: list[str], random_seed: int):
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = colmap_threads(cfg.threads)
    options.image_names = names  # the training images: test images are localised, never mapped
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    # the intrinsics are known: registering an image must not re-estimate them either
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    # COLMAP's default initial pair needs 16 degrees of triangulation angle; a robot's
    # sweep of few, small images (our tests: 30 at 320x240) has no such pair with 100
    # inliers, and the relaxed fallback picked a bad one (seen here: 2 of 30 registered
    # at 16 degrees, 30 of 30 at 8)
    options.mapper.init_min_tri_angle = cfg.init_min_tri_angle_deg
    options.multiple_models = False
    options.random_seed = random_seed
    return options


def _map_until_good(pycolmap, database: Path, image_dir: Path, work: Path, names: list[str], ordered: bool,
                    cfg, seed: int):
    """Incremental mapping, retried with the next seed until a model passes the quality check.
    Returns the kept model, its quality and one record per attempt."""
    limits = QualityThresholds.from_config(cfg)
    attempts = []
    for attempt in range(cfg.mapping_attempts):
        random_seed = seed * SEEDS_PER_RUN + attempt
        # No progress bar here: passing pycolmap 4.2.1 a next_image_callback (even one that
        # only updates a bar) made the small reconstructions of our tests fail (seen here:
        # ATE from 0.7 cm to 37 cm on the same 8 images). COLMAP's log lines show progress.
        found = pycolmap.incremental_mapping(database, image_dir, work / f"sparse-{attempt}",
                                             _mapping_options(pycolmap, cfg, names, random_seed))
        record = {"attempt": attempt, "colmap_seed": random_seed}
        if not found:
            attempts.append({**record, "failures": ["no model"]})
            continue
        model = max(found.values(), key=lambda m: m.num_reg_images())
        quality = measure_quality(model, names, ordered)
        failures = quality_failures(quality, limits)
        attempts.append({**record, "failures": failures, **quality.as_dict()})
        if not failures:
            return model, quality, attempts
    if all(a["failures"] == ["no model"] for a in attempts):
        raise ObjnerfError("in_dir", f"structure-from-motion built no model from {len(names)} training images "
                           f"in {len(attempts)} attempts: too little texture or overlap")
    reasons = "; ".join(f"attempt {a['attempt']}: {', '.join(a['failures'])}" for a in attempts)
    raise ObjnerfError("in_dir", f"structure-from-motion: no model of {len(names)} training images passed "
                       f"the quality check (poses.min_registered_fraction to poses.max_detour_ratio): {reasons}")


def _world_from_cam_poses(model, names: list[str]) -> dict[str, np.ndarray]:
    """Camera-to-world (OpenGL) poses of the registered images, by frame name."""
    wanted = set(names)
    poses = {}
    for image in model.images.values():
        if image.has_pose and image.name in wanted:
            poses[Path(image.name).stem] = _camera_to_world(image.cam_from_world())
    return poses


def _camera_to_world(cam_from_world) -> np.ndarray:
    world_from_cam = np.eye(4)
    world_from_cam[:3] = cam_from_world.inverse().matrix()
    return world_from_cam @ OPENCV_TO_OPENGL


def _localise_test_images(pycolmap, database: Path, model, test_names: list[str], cfg,
                          seed: int) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Register each test image in ``model`` without changing it: its verified matches to the
    registered training images, through their triangulated points, give 2D-3D correspondences;
    RANSAC and a refinement with the intrinsics fixed give its pose. Returns the poses (by frame
    name, model frame, camera-to-world OpenGL) and the inlier counts of those that registered."""
    if not test_names:
        return {}, {}
    # for each registered image, the 3D point each of its keypoints belongs to (-1: none)
    point_of = {}
    for image_id, image in model.images.items():
        if image.has_pose:
            point_of[image_id] = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], np.int64)
    poses, inliers = {}, {}
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        for name in test_names:
            test_id = db.read_image_with_name(name).image_id
            keypoints = db.read_keypoints(test_id)[:, :2].astype(np.float64)
            correspondences = set()
            for train_id, points in point_of.items():
                if not db.exists_two_view_geometry(test_id, train_id):
                    continue
                matches = db.read_two_view_geometry(test_id, train_id).inlier_matches
                for test_index, train_index in matches:
                    if points[train_index] >= 0:
                        correspondences.add((int(test_index), int(points[train_index])))
            found = _absolute_pose(pycolmap, model, keypoints, sorted(correspondences), cfg, seed)
            if found is not None:
                poses[Path(name).stem], inliers[Path(name).stem] = found
    return poses, inliers


def _absolute_pose(pycolmap, model, keypoints: np.ndarray, correspondences: list[tuple[int, int]], cfg, seed: int):
    """(camera-to-world pose, inlier count) from 2D-3D correspondences, or None if too few agree."""
    if len(correspondences) < cfg.test_min_inliers:
        return None
    points2D = keypoints[[c[0] for c in correspondences]]
    points3D = np.array([model.points3D[c[1]].xyz for c in correspondences])
    camera = next(iter(model.cameras.values()))  # one shared camera (CameraMode.SINGLE)
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = False
    estimation.ransac.max_error = cfg.test_max_error_px
    estimation.ransac.random_seed = seed
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = False
    refinement.refine_extra_params = False
    found = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, estimation, refinement)
    if found is None:
        return None
    count = int(found["num_inliers"])
    if count < cfg.test_min_inliers or count < cfg.test_min_inlier_ratio * len(correspondences):
        return None
    return _camera_to_world(found["cam_from_world"]), count


def _mean_keypoints(pycolmap, database: Path) -> float:
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        images = db.read_all_images()
        return float(np.mean([db.num_keypoints_for_image(im.image_id) for im in images])) if images else 0.0
