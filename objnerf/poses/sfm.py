"""Camera poses from structure-from-motion (pycolmap), standing in for the paper's ORB-SLAM3.

1. Features on the training images: COLMAP's SIFT, or OpenCV's ORB written into COLMAP's
   database (a front end closer to ORB-SLAM's).
2. Matching: sequential for an ordered trajectory, exhaustive for an unordered set.
3. Incremental mapping with the known intrinsics held fixed; the largest model is kept.
4. A robust similarity (scale, rotation, translation) from the estimated poses to the true ones
   puts them in the world frame at metric scale (the truth is used for this alignment only, as
   an evaluation of SLAM poses would).
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from objnerf.dataset import Dataset, Frame, Intrinsics
from objnerf.errors import ObjnerfError
from objnerf.poses.metrics import align_poses

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # COLMAP cameras look down +Z with +Y down
ALIGNMENT_INLIER_FRACTION = 0.05  # inlier threshold: this fraction of the trajectory's extent
MAPPING_ATTEMPTS = 3
ORB_RATIO = 0.8
GOOD_REGISTRATION = 0.8  # a model with this fraction of the images registered is kept at once


@dataclass
class SfmResult:
    poses: dict[str, np.ndarray]  # frame name -> world-frame camera-to-world (OpenGL)
    n_images: int
    alignment_inliers: int
    seconds: float
    keypoints_per_image: float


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


def estimate_poses(dataset: Dataset, frames: list[Frame], cfg, workdir: Path | None = None) -> SfmResult:
    """Run SfM on ``frames`` and return the poses of those that registered, aligned to the truth.
    ``workdir``: where COLMAP's database and models go (created, and removed afterwards); a fresh
    temporary folder if None."""
    import pycolmap
    if cfg.features not in ("sift", "orb"):
        raise ObjnerfError("poses.features", f"unknown feature type {cfg.features!r}; allowed: sift, orb")
    if cfg.matcher not in ("auto", "sequential", "exhaustive"):
        raise ObjnerfError("poses.matcher", f"unknown matcher {cfg.matcher!r}; allowed: auto, sequential, exhaustive")
    if len(frames) < 3:
        raise ObjnerfError("in_dir", f"structure-from-motion needs at least 3 training frames, got {len(frames)}")
    ordered = bool(dataset.extra.get("trajectory_ordered", False))
    matcher = cfg.matcher if cfg.matcher != "auto" else ("sequential" if ordered else "exhaustive")
    start = time.perf_counter()
    with _work_folder(workdir) as work:
        image_dir = work / "images"
        image_dir.mkdir()
        names = []
        for frame in frames:
            name = f"{frame.name}{frame.image_path.suffix}"
            (image_dir / name).symlink_to(frame.image_path)
            names.append(name)
        database = work / "database.db"
        if cfg.features == "sift":
            _sift_features(pycolmap, database, image_dir, names, dataset.intrinsics, cfg)
            _match(pycolmap, database, matcher, cfg)
        else:
            _orb_features_and_matches(pycolmap, database, image_dir, names, dataset.intrinsics, cfg, matcher)
        keypoints = _mean_keypoints(pycolmap, database)
        models = {}
        for attempt in range(MAPPING_ATTEMPTS):
            # COLMAP's multi-threaded mapping is not deterministic and, rarely, starts from a bad
            # pair and registers almost nothing (seen here: 2 of 30 images, then 30 of 30 on the
            # same database). A fresh seed is cheap next to feature extraction and matching.
            options = pycolmap.IncrementalPipelineOptions()
            options.num_threads = colmap_threads(cfg.threads)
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
            options.mapper.init_min_tri_angle = 8.0
            options.multiple_models = False
            options.random_seed = attempt
            # No progress bar here: passing pycolmap 4.2.1 a next_image_callback (even one that
            # only updates a bar) made the small reconstructions of our tests fail (seen here:
            # ATE from 0.7 cm to 37 cm on the same 8 images). COLMAP's log lines show progress.
            found = pycolmap.incremental_mapping(database, image_dir, work / f"sparse-{attempt}", options)
            if found and (not models or _registered(found) > _registered(models)):
                models = found
            if models and _registered(models) >= GOOD_REGISTRATION * len(names):
                break
    if not models:
        raise ObjnerfError("in_dir", f"structure-from-motion built no model from {len(frames)} training images "
                           f"({keypoints:.0f} keypoints per image): too little texture or overlap")
    model = max(models.values(), key=lambda m: m.num_reg_images())
    estimated: dict[str, np.ndarray] = {}
    for image in model.images.values():
        if not image.has_pose:
            continue
        world_from_cam = np.eye(4)
        world_from_cam[:3] = image.cam_from_world().inverse().matrix()
        estimated[Path(image.name).stem] = world_from_cam @ OPENCV_TO_OPENGL
    if len(estimated) < 3:
        raise ObjnerfError("in_dir", f"structure-from-motion registered only {len(estimated)} of {len(frames)} "
                           "training images: too few to align to the world frame")
    truth = {frame.name: frame.gt_transform_matrix for frame in frames}
    names_registered = sorted(estimated)
    estimated_poses = np.stack([estimated[name] for name in names_registered])
    true_poses = np.stack([truth[name] for name in names_registered])
    centres = true_poses[:, :3, 3]
    extent = float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)))
    similarity, inliers = align_poses(estimated_poses, true_poses, threshold=max(ALIGNMENT_INLIER_FRACTION * extent, 0.01))
    aligned = similarity.apply_poses(estimated_poses)
    return SfmResult(poses=dict(zip(names_registered, aligned)), n_images=len(frames),
                     alignment_inliers=int(inliers.sum()), seconds=time.perf_counter() - start,
                     keypoints_per_image=keypoints)


def _registered(models: dict) -> int:
    return max(model.num_reg_images() for model in models.values())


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


def _match(pycolmap, database: Path, matcher: str, cfg) -> None:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = colmap_threads(cfg.threads)
    if matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.sequential_overlap
        pairing.quadratic_overlap = True
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)


def _pairs(n: int, matcher: str, overlap: int) -> list[tuple[int, int]]:
    """Index pairs to match: every pair, or each image with its next ``overlap`` (and, as
    COLMAP's quadratic overlap, the ones 2^k further on)."""
    if matcher == "exhaustive":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs = set()
    for i in range(n):
        for step in range(1, overlap + 1):
            for j in (i + step, i + 2 ** (step - 1)):
                if j < n and j != i:
                    pairs.add((i, j))
    return sorted(pairs)


def _orb_features_and_matches(pycolmap, database: Path, image_dir: Path, names: list[str],
                              intrinsics: Intrinsics, cfg, matcher: str) -> None:
    """ORB keypoints and Hamming matches from OpenCV, written into COLMAP's database; COLMAP
    then verifies them geometrically."""
    import cv2

    pycolmap.Database.open(database).close()  # import_images wants the file to exist
    pycolmap.import_images(database, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, image_names=names,
                           options=_reader_options(pycolmap, intrinsics))
    orb = cv2.ORB_create(nfeatures=cfg.max_features, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    db = pycolmap.Database.open(database)
    image_ids, descriptors = [], []
    for image in sorted(db.read_all_images(), key=lambda im: names.index(im.name)):
        grey = cv2.imread(str(image_dir / image.name), cv2.IMREAD_GRAYSCALE)
        keypoints, described = orb.detectAndCompute(grey, None)
        described = np.zeros((0, 32), np.uint8) if described is None else described
        points = np.array([[k.pt[0], k.pt[1], k.size / 2, np.deg2rad(k.angle)] for k in keypoints], np.float32).reshape(-1, 4)
        db.write_keypoints(image.image_id, points)
        db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.UNDEFINED, described))
        image_ids.append(image.image_id)
        descriptors.append(described)
    brute_force = cv2.BFMatcher(cv2.NORM_HAMMING)
    pair_lines = []
    for i, j in _pairs(len(image_ids), matcher, cfg.sequential_overlap):
        if len(descriptors[i]) == 0 or len(descriptors[j]) == 0:
            continue
        # Lowe's ratio test: cross-checked nearest neighbours alone let through enough repeated-
        # texture matches to register images in the wrong place (seen here: ATE 74 cm)
        candidates = brute_force.knnMatch(descriptors[i], descriptors[j], k=2)
        found = [pair[0] for pair in candidates if len(pair) == 2 and pair[0].distance < ORB_RATIO * pair[1].distance]
        if found:
            db.write_matches(image_ids[i], image_ids[j], np.array([[m.queryIdx, m.trainIdx] for m in found], np.uint32))
            pair_lines.append(f"{names[i]} {names[j]}")
    db.close()
    pairs_file = database.with_name("pairs.txt")
    pairs_file.write_text("\n".join(pair_lines) + "\n")
    pycolmap.verify_matches(database, pairs_file)


def _mean_keypoints(pycolmap, database: Path) -> float:
    db = pycolmap.Database.open(database)
    try:
        images = db.read_all_images()
        return float(np.mean([db.num_keypoints_for_image(im.image_id) for im in images])) if images else 0.0
    finally:
        db.close()
