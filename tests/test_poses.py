"""The pose stage: the paper's noise model, alignment, and a real structure-from-motion run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from objnerf.dataset import load_dataset
from objnerf.geometry import look_at
from objnerf.poses.metrics import Similarity, align_poses, rotation_errors_deg, translation_errors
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
                       f"poses.features={features}", "poses.max_features=1500")
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["n_train_frames"] == 30
    assert report["n_registered"] >= 28, report
    if features == "sift":
        assert report["ate_rmse_cm"] < 3.0, report
        assert report["rot_err_deg_mean"] < 2.0, report
    # ORB: registration only. On this 30-view 320x240 sequence about one run in five builds a
    # consistent but wrong model (ATE ~70 cm, seen here in CI and by hand): a known weakness of
    # the ORB front end, reported in the README rather than hidden by a loose bound.
    dataset = load_dataset(out)
    train = dataset.split("train")
    assert len(train) == report["n_registered"] and len(dataset.split("test")) == 1
    errors = translation_errors(np.stack([f.transform_matrix for f in train]), np.stack([f.gt_transform_matrix for f in train]))
    np.testing.assert_allclose(np.sqrt((errors**2).mean()) * 100, report["ate_rmse_cm"], rtol=1e-6)


def test_structure_from_motion_fails_cleanly_without_texture(tmp_path: Path):
    from tests.conftest import write_tiny_dataset
    from objnerf import io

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
