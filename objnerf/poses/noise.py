"""The paper's pose noise (Sec. "Camera Pose Errors").

Translation: ``c' = c + eta`` with ``eta ~ N(0, diag(sigma_t^2, sigma_t^2, sigma_t^2))``.
Rotation: the camera turns about its own centre, about an axis drawn uniformly on the sphere, by
``theta ~ N(0, sigma_r^2)``: ``R' = R(axis, theta) R``.
"""

from __future__ import annotations

import numpy as np


def axis_angle_matrix(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for N unit axes and N angles (radians): N x 3 x 3."""
    k = np.zeros((len(axes), 3, 3))
    k[:, 0, 1], k[:, 0, 2] = -axes[:, 2], axes[:, 1]
    k[:, 1, 0], k[:, 1, 2] = axes[:, 2], -axes[:, 0]
    k[:, 2, 0], k[:, 2, 1] = -axes[:, 1], axes[:, 0]
    sin, cos = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + sin * k + (1 - cos) * (k @ k)


def perturb_poses(poses: np.ndarray, sigma_t: float, sigma_r_deg: float, seed: int) -> np.ndarray:
    """Corrupt N camera-to-world poses. Every draw is made whatever the sigmas, so the same seed
    gives the same translation noise whether or not rotation noise is on, and vice versa."""
    rng = np.random.default_rng(seed)
    n = len(poses)
    eta = rng.normal(size=(n, 3))
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)  # a normalised Gaussian is uniform on the sphere
    theta = rng.normal(size=n)
    noisy = np.array(poses, dtype=np.float64, copy=True)
    noisy[:, :3, :3] = axis_angle_matrix(axes, np.deg2rad(sigma_r_deg) * theta) @ noisy[:, :3, :3]
    noisy[:, :3, 3] += sigma_t * eta
    return noisy
