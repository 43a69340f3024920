"""The pose stage: the paper's noise model, alignment, and a real structure-from-motion run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from objnerf.dataset import DatasetWriter, derive, load_dataset
from objnerf.evaluation.poses import (
    Similarity,
    align_poses,
    aligned_pose_error_summary,
    fit_pose_rigid,
    pose_error_summary,
    rotation_errors_deg,
    translation_errors,
)
from objnerf.geometry import look_at
from objnerf.poses.noise import perturb_poses
from tests.conftest import run_stage


def random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    return poses


def test_noise_statistics_match_the_configuration():
    n, sigma_t, sigma_r = 4000, 0.02, 3.0
    clean = random_poses(n, seed=1)
    noisy = perturb_poses(clean, sigma_t, sigma_r, seed=7)
    offsets = noisy[:, :3, 3] - clean[:, :3, 3]
    for axis in range(3):
        assert abs(offsets[:, axis].std() / sigma_t - 1) < 0.05
        assert abs(offsets[:, axis].mean()) < 0.1 * sigma_t
    # the noise turns each camera about its own centre: R' = dR R; recover dR independently
    delta = noisy[:, :3, :3] @ np.swapaxes(clean[:, :3, :3], 1, 2)
    rotvec = Rotation.from_matrix(delta).as_rotvec()
    angles = np.rad2deg(np.linalg.norm(rotvec, axis=1))
    assert abs(np.sqrt((angles**2).mean()) / sigma_r - 1) < 0.05  # |theta| with theta ~ N(0, sigma^2)
    axes = rotvec / np.linalg.norm(rotvec, axis=1, keepdims=True)
    assert np.abs(axes.mean(axis=0)).max() < 0.05  # uniform on the sphere: mean 0, covariance I/3
    np.testing.assert_allclose(np.cov(axes.T), np.eye(3) / 3, atol=0.03)
    octants = np.bincount((axes > 0) @ np.array([1, 2, 4]), minlength=8)
    expected = n / 8
    assert ((octants - expected) ** 2 / expected).sum() < 24.3  # chi^2, 7 dof, p = 0.001


def test_noise_is_seeded_and_axes_independent():
    clean = random_poses(50, seed=2)
    a = perturb_poses(clean, 0.02, 3.0, seed=5)
    np.testing.assert_array_equal(a, perturb_poses(clean, 0.02, 3.0, seed=5))
    assert not np.allclose(a, perturb_poses(clean, 0.02, 3.0, seed=6))
    translation_only = perturb_poses(clean, 0.02, 0.0, seed=5)
    np.testing.assert_allclose(translation_only[:, :3, 3], a[:, :3, 3])
    np.testing.assert_allclose(translation_only[:, :3, :3], clean[:, :3, :3])
    rotation_only = perturb_poses(clean, 0.0, 3.0, seed=5)
    np.testing.assert_allclose(rotation_only[:, :3, :3], a[:, :3, :3])
    np.testing.assert_allclose(rotation_only[:, :3, 3], clean[:, :3, 3])


def test_pose_errors_against_scipy():
    truth = random_poses(20, seed=3)
    estimated = perturb_poses(truth, 0.05, 10.0, seed=4)
    reference = Rotation.from_matrix(np.swapaxes(estimated[:, :3, :3], 1, 2) @ truth[:, :3, :3]).magnitude()
    np.testing.assert_allclose(rotation_errors_deg(estimated, truth), np.rad2deg(reference), atol=1e-6)
    np.testing.assert_allclose(translation_errors(estimated, truth),
                               np.linalg.norm(estimated[:, :3, 3] - truth[:, :3, 3], axis=1))


def test_alignment_recovers_a_similarity_from_a_nearly_straight_path():
    # a sweep whose centres are almost collinear: centres alone would leave a turn about it free
    s = np.linspace(-1, 1, 30)
    truth = np.stack([look_at(np.array([0.6 * x, -0.8, 0.3 + 0.002 * np.sin(7 * x)]), np.zeros(3)) for x in s])
    secret = Similarity(2.5, Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix(), np.array([1.0, -2.0, 0.5]))
    inverse = Similarity(1 / secret.scale, secret.rotation.T, -secret.rotation.T @ secret.translation / secret.scale)
    estimated = inverse.apply_poses(truth)
    estimated[[3, 17], :3, 3] += 5.0  # two wildly wrong cameras
    similarity, inliers = align_poses(estimated, truth, threshold=0.01)
    assert inliers.sum() == 28 and not inliers[3] and not inliers[17]
    aligned = similarity.apply_poses(estimated)
    np.testing.assert_allclose(aligned[inliers], truth[inliers], atol=1e-9)
    assert abs(similarity.scale - secret.scale) < 1e-9


def test_noise_stage_touches_training_frames_only(tiny_dataset: Path, tmp_path: Path):
    out = tmp_path / "noisy"
    result = run_stage("objnerf.poses", f"in_dir={tiny_dataset}", f"out_dir={out}", "poses=noise",
                       "poses.sigma_t=0.03", "poses.sigma_r_deg=2", "seed=3")
    assert result.returncode == 0, result.stderr
    source, noisy = load_dataset(tiny_dataset), load_dataset(out)
    for a, b in zip(source.frames, noisy.frames, strict=True):
        np.testing.assert_array_equal(a.gt_transform_matrix, b.gt_transform_matrix)
        assert b.image_path == a.image_path  # reused, not copied
        if a.split == "test":
            np.testing.assert_array_equal(a.transform_matrix, b.transform_matrix)
        else:
            assert not np.allclose(a.transform_matrix, b.transform_matrix)
    report = json.loads((out / "report.json").read_text())
    assert report["kind"] == "noise" and report["trans_err_cm_mean"] > 0
    assert noisy.provenance[-1]["stage"] == "poses" and noisy.provenance[-1]["config"]["poses"]["sigma_t"] == 0.03
    again = tmp_path / "again"
    assert run_stage("objnerf.poses", f"in_dir={tiny_dataset}", f"out_dir={again}", "poses=noise",
                     "poses.sigma_t=0.03", "poses.sigma_r_deg=2", "seed=3").returncode == 0
    for a, b in zip(noisy.frames, load_dataset(again).frames):
        np.testing.assert_array_equal(a.transform_matrix, b.transform_matrix)


@pytest.mark.parametrize("features", ["sift", "orb"])
def test_structure_from_motion_on_a_rendered_sequence(diorama_sequence: Path, tmp_path: Path, features: str):
    out = tmp_path / f"sfm-{features}"
    result = run_stage("objnerf.poses", f"in_dir={diorama_sequence}", f"out_dir={out}", "poses=sfm",
                       f"poses.features={features}", "poses.max_features=1500", "poses.threads=1")
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["n_train_frames"] == 30
    assert report["n_registered"] >= 28, report
    # ORB too: its old front end built a consistent but wrong model (ATE ~70 cm) about one run in
    # five here; the grid, the mutual check and the quality check made it as reliable as SIFT
    assert report["ate_rmse_cm"] < 3.0, report
    assert report["rot_err_deg_mean"] < 2.0, report
    assert report["mapping_attempts"] >= 1 and report["rejected_models"] == report["mapping_attempts"] - 1
    assert report["quality"]["registered_fraction"] == report["registered_fraction"]
    dataset = load_dataset(out)
    train = dataset.split("train")
    assert len(train) == report["n_registered"]
    errors = translation_errors(np.stack([f.transform_matrix for f in train]), np.stack([f.gt_transform_matrix for f in train]))
    np.testing.assert_allclose(np.sqrt((errors**2).mean()) * 100, report["ate_rmse_cm"], rtol=1e-6)
    # the test view is registered in the same model, not given its true pose
    assert report["n_test_frames"] == 1 and report["n_test_registered"] == 1, report
    (test,) = dataset.split("test")
    assert not np.array_equal(test.transform_matrix, test.gt_transform_matrix)
    error_cm = translation_errors(test.transform_matrix[None], test.gt_transform_matrix[None])[0] * 100
    assert error_cm < 3.0 and rotation_errors_deg(test.transform_matrix[None], test.gt_transform_matrix[None])[0] < 2.0
    np.testing.assert_allclose(report["test_ate_rmse_cm"], error_cm, rtol=1e-6)


def test_registering_test_frames_leaves_the_training_poses_unchanged(diorama_sequence: Path, tmp_path: Path):
    """The same mapping (one thread, one seed) with and without the test view in the database:
    test images are localised in the finished model, so the training poses are bit for bit equal."""
    source = load_dataset(diorama_sequence)
    train_only = tmp_path / "train-only"
    with DatasetWriter(train_only) as writer:
        writer.commit(derive(source, writer.out_dir, frames=source.split("train")))
    runs = {}
    for name, data in (("with-test", diorama_sequence), ("train-only", train_only)):
        out = tmp_path / f"sfm-{name}"
        result = run_stage("objnerf.poses", f"in_dir={data}", f"out_dir={out}", "poses=sfm", "poses.threads=1", "seed=3")
        assert result.returncode == 0, result.stderr
        runs[name] = load_dataset(out)
    assert len(runs["with-test"].split("test")) == 1 and not runs["train-only"].split("test")
    with_test, without = runs["with-test"].split("train"), runs["train-only"].split("train")
    assert [f.name for f in with_test] == [f.name for f in without]
    for a, b in zip(with_test, without):
        np.testing.assert_array_equal(a.transform_matrix, b.transform_matrix)


def test_structure_from_motion_fails_cleanly_without_texture(tmp_path: Path):
    from objnerf import io
    from tests.conftest import write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "plain", n_frames=6)
    for frame in load_dataset(data).frames:
        io.write_rgb(frame.image_path, np.full((6, 8, 3), 128, np.uint8))
    out = tmp_path / "out"
    result = run_stage("objnerf.poses", f"in_dir={data}", f"out_dir={out}", "poses=sfm")
    assert result.returncode == 2, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: in_dir: structure-from-motion") and "Traceback" not in result.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["plain"]


@pytest.mark.parametrize("override, key", [("poses.sigma_t=-1", "poses.sigma_t"), ("poses.sigma_r_deg=-2", "poses.sigma_r_deg")])
def test_bad_noise_config(tiny_dataset: Path, tmp_path: Path, override: str, key: str):
    result = run_stage("objnerf.poses", f"in_dir={tiny_dataset}", f"out_dir={tmp_path / 'out'}", "poses=noise", override)
    assert result.returncode == 2 and result.stderr.strip().startswith(f"error: {key}:"), result.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("override, key", [("poses.orb_ratio=1.5", "poses.orb_ratio"), ("poses.features=surf", "poses.features"),
                                           ("poses.mapping_attempts=0", "poses.mapping_attempts")])
def test_bad_sfm_config(tiny_dataset: Path, tmp_path: Path, override: str, key: str):
    result = run_stage("objnerf.poses", f"in_dir={tiny_dataset}", f"out_dir={tmp_path / 'out'}", "poses=sfm", override)
    assert result.returncode == 2 and result.stderr.strip().startswith(f"error: {key}:"), result.stderr
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- rigid alignment


def test_rigid_alignment_takes_out_a_global_drift_exactly():
    """A known rigid motion ``x -> R x + t`` applied to every true pose: the raw errors are
    known in closed form (every camera turned by R's angle, moved by |R c + t - c|) and the
    aligned ones vanish."""
    truth = random_poses(25, seed=11)
    rotation = Rotation.from_rotvec([0.1, -0.05, 0.2]).as_matrix()
    shift = np.array([0.03, -0.02, 0.05])
    drift = Similarity(1.0, rotation, shift)
    estimated = drift.apply_poses(truth)
    angle = np.rad2deg(np.linalg.norm([0.1, -0.05, 0.2]))
    moved_cm = np.linalg.norm(truth[:, :3, 3] @ rotation.T + shift - truth[:, :3, 3], axis=1) * 100
    raw = pose_error_summary(estimated, truth)
    assert raw["rot_err_deg_mean"] == pytest.approx(angle) and raw["rot_err_deg_max"] == pytest.approx(angle)
    assert raw["trans_err_cm_mean"] == pytest.approx(moved_cm.mean()) and raw["trans_err_cm_max"] == pytest.approx(moved_cm.max())
    assert raw["ate_rmse_cm"] == pytest.approx(np.sqrt((moved_cm**2).mean()))
    aligned = aligned_pose_error_summary(estimated, truth)
    assert set(aligned) == set(raw)
    # arccos near 1 limits the angles to about 1e-6 degrees
    assert aligned["rot_err_deg_max"] < 1e-5 and aligned["trans_err_cm_max"] < 1e-9, aligned
    fitted = fit_pose_rigid(estimated, truth)  # the inverse motion, and no scale
    np.testing.assert_allclose(fitted.rotation, rotation.T, atol=1e-12)
    np.testing.assert_allclose(fitted.translation, -rotation.T @ shift, atol=1e-12)
    assert fitted.scale == 1.0


def test_rigid_alignment_keeps_what_a_drift_cannot_explain():
    truth = random_poses(40, seed=12)
    noisy = perturb_poses(truth, 0.02, 2.0, seed=13)
    drifted = Similarity(1.0, Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix(), np.array([0.5, 0.0, 0.0])).apply_poses(noisy)
    raw, aligned = pose_error_summary(drifted, truth), aligned_pose_error_summary(drifted, truth)
    assert aligned["ate_rmse_cm"] < raw["ate_rmse_cm"] / 10
    # what is left is about the noise itself (sigma_t 2 cm a component: 3.5 cm of centre error)
    assert 2.5 < aligned["ate_rmse_cm"] < 4.5 and 1.0 < aligned["rot_err_deg_mean"] < 4.0
    assert aligned_pose_error_summary(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))["ate_rmse_cm"] != 0  # NaN


# ----------------------------------------------------------------------------- ORB front end


def test_grid_keypoints_leave_no_cell_empty_and_respect_the_budget():
    """Left half high-contrast, right half faint: plain ORB spends its budget on the left, the
    grid gives every cell its share."""
    import cv2

    from objnerf.poses.orb import grid_keypoints, grid_shape

    rng = np.random.default_rng(0)
    blocks = cv2.resize(rng.integers(0, 256, (48, 64)).astype(np.uint8), (320, 240), interpolation=cv2.INTER_NEAREST)
    grey = blocks.copy()
    grey[:, 160:] = 100 + blocks[:, 160:] // 4  # a quarter of the contrast
    budget, cell = 960, 40
    points, descriptors = grid_keypoints(grey, budget, cell, fast_threshold=7)
    columns, rows = grid_shape(320, 240, cell)
    per_cell = budget // (columns * rows)
    counts = np.zeros((rows, columns), int)
    np.add.at(counts, ((points[:, 1] * rows / 240).astype(int), (points[:, 0] * columns / 320).astype(int)), 1)
    assert counts.min() >= 1 and counts.max() <= per_cell and len(points) <= budget, counts
    assert counts[:, columns // 2:].sum() > 0.3 * counts.sum()
    assert descriptors.shape == (len(points), 32) and descriptors.dtype == np.uint8
    assert (points[:, 0] > 0).all() and (points[:, 0] < 320).all() and (points[:, 1] > 0).all() and (points[:, 1] < 240).all()
    plain = cv2.ORB_create(nfeatures=budget).detect(grey, None)
    assert sum(k.pt[0] >= 160 for k in plain) < 0.1 * len(plain)  # what the grid is for


def test_mutual_ratio_matches_drop_ambiguous_and_one_sided_matches():
    from objnerf.poses.orb import mutual_ratio_matches

    rng = np.random.default_rng(1)
    first = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    order = rng.permutation(50)
    second = first[order].copy()
    second[0, :2] ^= 0xFF  # still nearest its original, 16 bits off
    matches = mutual_ratio_matches(first, second, ratio=0.8)
    assert len(matches) == 50 and (order[matches[:, 1]] == matches[:, 0]).all()
    twins = np.concatenate([second, second[:1]])  # descriptor 0 twice: no longer unambiguous
    matches = mutual_ratio_matches(first, twins, ratio=0.8)
    assert len(matches) == 49 and order[0] not in matches[:, 0]


# ----------------------------------------------------------------------------- quality check


OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def synthetic_model(centres: np.ndarray, points: np.ndarray, noise_px: float = 0.0):
    """A pycolmap Reconstruction of cameras at ``centres`` looking at the origin, each observing
    every point (exactly, or with Gaussian pixel noise)."""
    import pycolmap

    rng = np.random.default_rng(0)
    calibration = np.array([[280.0, 0, 160], [0, 280, 120], [0, 0, 1]])
    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=320, height=240,
                                                      params=[280.0, 280.0, 160.0, 120.0], camera_id=1))
    for index, centre in enumerate(centres):
        cam_from_world = np.linalg.inv(look_at(centre, np.zeros(3)) @ OPENCV_TO_OPENGL)[:3]
        projected = (points @ cam_from_world[:, :3].T + cam_from_world[:, 3]) @ calibration.T
        pixels = projected[:, :2] / projected[:, 2:] + rng.normal(0, noise_px, (len(points), 2))
        image = pycolmap.Image(name=f"{index:04d}.png", keypoints=pixels, camera_id=1, image_id=index + 1)
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world))
    for j, point in enumerate(points):
        model.add_point3D(point, pycolmap.Track([pycolmap.TrackElement(i + 1, j) for i in range(len(centres))]))
    return model


def test_the_quality_check_accepts_a_good_model_and_rejects_broken_ones():
    from omegaconf import OmegaConf

    from objnerf.poses.quality import QualityThresholds, measure_quality, quality_failures

    limits = QualityThresholds.from_config(OmegaConf.load(Path(__file__).parent.parent / "objnerf/conf/poses/sfm.yaml"))
    s = np.linspace(-0.6, 0.6, 20)
    sweep = np.stack([0.6 * np.sin(s), -0.6 * np.cos(s), 0.3 + 0.05 * s], axis=1)  # a smooth arc, in order
    points = np.random.default_rng(1).uniform(-0.1, 0.1, (60, 3))
    names = [f"{i:04d}.png" for i in range(len(sweep))]

    def failures(centres, noise_px=0.0, order=names, ordered=True):
        return quality_failures(measure_quality(synthetic_model(centres, points, noise_px), order, ordered), limits)

    assert failures(sweep) == [] and failures(sweep, noise_px=0.5) == []
    jumped = sweep.copy()
    jumped[10:] += [0.0, 0.0, 0.15]  # the sweep split in two, the second half lifted by 15 cm
    assert any(f.startswith("step ratio") for f in failures(jumped))
    astray = sweep.copy()
    astray[7] += [0.0, -0.05, 0.0]  # one camera 5 cm (1.3 steps) off its neighbours
    assert any(f.startswith("detour ratio") for f in failures(astray))
    assert failures(sweep, noise_px=4.0)[0].startswith("reprojection error")
    # the same cameras as an unordered set: no trajectory to be smooth along
    assert failures(jumped, ordered=False) == []
    # half the images never registered
    assert failures(sweep[::2], order=[f"{i:04d}.png" for i in range(40)])[0].startswith("registered")


def test_a_model_that_fails_the_quality_check_is_mapped_again(diorama_sequence: Path, tmp_path: Path, monkeypatch):
    """The first model is rejected (as a wrong one would be): mapping runs again with the next
    seed and the kept model is the one that passed; every attempt is reported."""
    from omegaconf import OmegaConf

    from objnerf.poses import sfm
    from objnerf.poses.quality import quality_failures

    verdicts = [["forced failure"]]
    monkeypatch.setattr(sfm, "quality_failures", lambda *args: verdicts.pop() if verdicts else quality_failures(*args))
    cfg = OmegaConf.load(Path(__file__).parent.parent / "objnerf/conf/poses/sfm.yaml")
    cfg.threads = 1
    dataset = load_dataset(diorama_sequence)
    result = sfm.estimate_poses(dataset, dataset.split("train"), cfg, workdir=tmp_path / "work", seed=2)
    assert [a["colmap_seed"] for a in result.attempts] == [2000, 2001]
    assert result.attempts[0]["failures"] == ["forced failure"] and result.attempts[1]["failures"] == []
    assert result.quality.registered_fraction == result.attempts[1]["registered_fraction"] >= 0.9
    assert len(result.poses) >= 28 and not (tmp_path / "work").exists()


def test_structure_from_motion_fails_when_no_model_passes(diorama_sequence: Path, tmp_path: Path):
    out = tmp_path / "out"
    result = run_stage("objnerf.poses", f"in_dir={diorama_sequence}", f"out_dir={out}", "poses=sfm", "poses.threads=1",
                       "poses.mapping_attempts=2", "poses.max_reprojection_error_px=0.01")
    assert result.returncode == 2, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: in_dir: structure-from-motion: no model") and "Traceback" not in result.stderr
    assert "attempt 0: reprojection error" in last and "attempt 1: reprojection error" in last
    assert not out.exists()
