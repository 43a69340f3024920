"""Pose errors and similarity alignment, shared by the pose stage and training's evaluation.

Poses are camera-to-world 4x4 matrices (docs/interface.md). A camera's centre is ``c2w[:3, 3]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def rotation_angle_deg(rotation: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices (... x 3 x 3), in degrees, from ``cos a = (tr R - 1) / 2``.

    >>> float(rotation_angle_deg(np.diag([1.0, -1.0, -1.0])))  # half a turn about x
    180.0
    """
    trace = np.trace(rotation, axis1=-2, axis2=-1)
    return np.rad2deg(np.arccos(np.clip((trace - 1) / 2, -1.0, 1.0)))


def rotation_errors_deg(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per camera, the angle of ``R_est^T R_true`` (N x 4 x 4 inputs)."""
    relative = np.swapaxes(estimated[:, :3, :3], -1, -2) @ truth[:, :3, :3]
    return rotation_angle_deg(relative)


def translation_errors(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per camera, the distance between estimated and true camera centres (metres)."""
    return np.linalg.norm(estimated[:, :3, 3] - truth[:, :3, 3], axis=1)


@dataclass
class Similarity:
    """``x -> scale * rotation @ x + translation``."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        return self.scale * points @ self.rotation.T + self.translation

    def apply_poses(self, poses: np.ndarray) -> np.ndarray:
        """Move camera-to-world poses: centres as points, orientations rotated (scale-free)."""
        moved = poses.copy()
        moved[:, :3, :3] = self.rotation @ poses[:, :3, :3]
        moved[:, :3, 3] = self.apply_points(poses[:, :3, 3])
        return moved


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest a 3 x 3 matrix in the Frobenius norm (by SVD, as Kabsch's method).

    >>> nearest_rotation(2.0 * np.eye(3)).tolist() == np.eye(3).tolist()
    True
    """
    u, _, vt = np.linalg.svd(matrix)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ fix @ vt


def mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """The chordal L2 mean of rotations (N x 3 x 3): the rotation nearest ``sum R_i``."""
    return nearest_rotation(rotations.sum(axis=0))


def fit_pose_similarity(estimated: np.ndarray, truth: np.ndarray) -> Similarity:
    """The similarity taking estimated camera-to-world poses onto true ones, using orientations
    as well as centres: ``R`` is the mean of ``R_true_i R_est_i^T``; then, with ``R`` fixed,
    least squares gives ``s = sum <X_i, Y_i> / sum |X_i|^2`` over centred ``X = R c_est``,
    ``Y = c_true``, and ``t = mean(Y) - s mean(X)``.

    Orientations pin the rotation down even when the camera centres are nearly collinear (a
    robot's sweep), where centres alone leave a turn about the path's axis free.
    """
    rotation = mean_rotation(truth[:, :3, :3] @ np.swapaxes(estimated[:, :3, :3], -1, -2))
    x = estimated[:, :3, 3] @ rotation.T
    y = truth[:, :3, 3]
    xc, yc = x - x.mean(axis=0), y - y.mean(axis=0)
    scale = float((xc * yc).sum() / max((xc**2).sum(), 1e-300))
    return Similarity(scale, rotation, y.mean(axis=0) - scale * x.mean(axis=0))


def fit_pose_rigid(estimated: np.ndarray, truth: np.ndarray) -> Similarity:
    """The rigid motion (rotation ``R``, translation ``t``; no scale) taking estimated
    camera-to-world poses onto true ones in the least-squares sense, over centres and
    orientations together: it minimises

        sum_i |R x_i + t - y_i|^2 + w sum_i |R P_i - Q_i|_F^2

    (``x``, ``P``: estimated centres and rotations; ``y``, ``Q``: true ones). Then
    ``t = mean(y) - R mean(x)`` and ``R`` is the rotation nearest
    ``M = sum (y_i - mean y)(x_i - mean x)^T + w sum Q_i P_i^T`` (Kabsch). ``w`` is the mean squared
    distance of the true centres from their mean, so turning every camera by a small angle a
    costs about as much as moving each by a times the trajectory's radius; it also pins ``R``
    down where centres alone cannot (nearly collinear, or a single camera).
    """
    x, y = estimated[:, :3, 3], truth[:, :3, 3]
    xc, yc = x - x.mean(axis=0), y - y.mean(axis=0)
    weight = max(float((yc**2).sum(axis=1).mean()), 1e-12)
    orientations = truth[:, :3, :3] @ np.swapaxes(estimated[:, :3, :3], -1, -2)
    rotation = nearest_rotation(yc.T @ xc + weight * orientations.sum(axis=0))
    return Similarity(1.0, rotation, y.mean(axis=0) - rotation @ x.mean(axis=0))


def align_poses(estimated: np.ndarray, truth: np.ndarray, threshold: float, iterations: int = 300,
                seed: int = 0) -> tuple[Similarity, np.ndarray]:
    """Robustly align an estimated trajectory to the truth (RANSAC over pairs of cameras, then
    :func:`fit_pose_similarity` on the inliers). ``threshold``: the inlier distance between
    aligned and true camera centres, in metres. Returns the similarity and the inlier mask."""
    n = len(estimated)
    if n < 2:
        raise ValueError("align_poses needs at least 2 cameras")

    def inliers_of(similarity: Similarity) -> np.ndarray:
        return np.linalg.norm(similarity.apply_points(estimated[:, :3, 3]) - truth[:, :3, 3], axis=1) < threshold

    rng = np.random.default_rng(seed)
    best = np.ones(n, dtype=bool)
    best_count = -1
    for _ in range(iterations if n > 2 else 0):
        sample = rng.choice(n, size=2, replace=False)
        candidate = fit_pose_similarity(estimated[sample], truth[sample])
        if not np.isfinite(candidate.scale) or candidate.scale <= 0:
            continue
        inliers = inliers_of(candidate)
        if inliers.sum() > best_count:
            best, best_count = inliers, int(inliers.sum())
    if best.sum() < 2:
        best = np.ones(n, dtype=bool)
    similarity = fit_pose_similarity(estimated[best], truth[best])
    refined = inliers_of(similarity)
    if refined.sum() >= 2:
        similarity = fit_pose_similarity(estimated[refined], truth[refined])
    return similarity, inliers_of(similarity)


def pose_error_summary(estimated: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Rotation (degrees) and translation (cm) errors of poses already in the world frame."""
    if len(estimated) == 0:
        return {"rot_err_deg_mean": float("nan"), "rot_err_deg_max": float("nan"),
                "trans_err_cm_mean": float("nan"), "trans_err_cm_max": float("nan"), "ate_rmse_cm": float("nan")}
    rotation = rotation_errors_deg(estimated, truth)
    translation = translation_errors(estimated, truth) * 100
    return {"rot_err_deg_mean": float(rotation.mean()), "rot_err_deg_max": float(rotation.max()),
            "trans_err_cm_mean": float(translation.mean()), "trans_err_cm_max": float(translation.max()),
            "ate_rmse_cm": float(np.sqrt((translation**2).mean()))}


def aligned_pose_error_summary(estimated: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """:func:`pose_error_summary` after :func:`fit_pose_rigid` has moved the estimated poses onto
    the truth: what is left once a global drift of every pose is taken out. Such a drift is
    harmless to the object: a NeRF trained on rigidly moved cameras is the same object, rigidly
    moved. Same keys as :func:`pose_error_summary`.

    >>> truth = np.tile(np.eye(4), (3, 1, 1)); truth[:, 0, 3] = [0.0, 1.0, 2.0]
    >>> drifted = truth.copy(); drifted[:, 2, 3] += 0.5  # every camera 50 cm up
    >>> raw, aligned = pose_error_summary(drifted, truth), aligned_pose_error_summary(drifted, truth)
    >>> raw["ate_rmse_cm"], aligned["ate_rmse_cm"] < 1e-9
    (50.0, True)
    """
    if len(estimated) == 0:
        return pose_error_summary(estimated, truth)
    return pose_error_summary(fit_pose_rigid(estimated, truth).apply_poses(estimated), truth)
