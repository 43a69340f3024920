"""Rigid transforms and pinhole cameras in the docs/interface.md conventions.

Camera-to-world matrices follow OpenGL / Blender / nerfstudio: the camera looks down its -Z axis,
+Y is up, +X is right. Pixel (u, v) counts from the top-left corner and its centre is at
(u + 0.5, v + 0.5).
"""

from __future__ import annotations

import numpy as np


def rigid_transform_problem(matrix: np.ndarray, tol: float = 1e-4) -> str | None:
    """Why ``matrix`` is not a 4x4 rigid transform, or ``None`` if it is one.

    A rigid transform is ``[[R, t], [0, 0, 0, 1]]`` with ``R^T R = I`` and ``det R = +1``
    (``tol`` is the allowed max-abs deviation).

    >>> rigid_transform_problem(np.eye(4)) is None
    True
    >>> rigid_transform_problem(np.diag([1.0, 1.0, -1.0, 1.0]))
    'rotation part has determinant -1.000000, not +1'
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4):
        return f"must be 4x4, got shape {matrix.shape}"
    if not np.all(np.isfinite(matrix)):
        return "has non-finite entries"
    if np.max(np.abs(matrix[3] - [0.0, 0.0, 0.0, 1.0])) > tol:
        return f"last row must be [0, 0, 0, 1], got {matrix[3].tolist()}"
    rotation = matrix[:3, :3]
    deviation = np.max(np.abs(rotation.T @ rotation - np.eye(3)))
    if deviation > tol:
        return f"rotation part is not orthonormal (max |R^T R - I| = {deviation:.2e})"
    det = np.linalg.det(rotation)
    if det < 0:
        return f"rotation part has determinant {det:.6f}, not +1"
    return None


LOOSE_BOX_GROWTH = 0.3  # the loose aabb is the tight one grown by 30 % of its size on each side
LOOSE_BOX_MARGIN = 0.01  # ... and by at least 1 cm


def loose_box(tight: np.ndarray) -> np.ndarray:
    """The box training uses around an object's true extent ``tight`` (2 x 3, metres): grown on
    each side by 30 % of its size and at least 1 cm, so that it encloses the object with room.

    >>> loose_box(np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 1.0]])).round(2).tolist()
    [[-0.03, -0.06, -0.3], [0.13, 0.26, 1.3]]
    """
    grow = np.maximum(LOOSE_BOX_GROWTH * (tight[1] - tight[0]), LOOSE_BOX_MARGIN)
    return np.stack([tight[0] - grow, tight[1] + grow])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-world matrix of a camera at ``eye`` whose -Z axis points at ``target``.

    ``up`` is the world direction the image's +Y leans towards; it must not be parallel to the
    viewing direction.

    >>> c2w = look_at(np.array([0.0, -1.0, 0.0]), np.zeros(3))
    >>> np.allclose(c2w[:3, 2], [0.0, -1.0, 0.0])   # +Z (backwards) points away from the target
    True
    """
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    right /= norm
    true_up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, 0] = right
    c2w[:3, 1] = true_up
    c2w[:3, 2] = -forward
    c2w[:3, 3] = eye
    return c2w


def pixel_rays(c2w: np.ndarray, fl_x: float, fl_y: float, cx: float, cy: float,
               u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-space ray origins and *unnormalised* directions through pixel centres ``(u, v)``.

    The direction has camera-space z component -1, so ``origin + z * direction`` is the point at
    z-depth ``z``: back-projecting a z-depth map is ``origins + depth[..., None] * directions``.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    camera_dirs = np.stack([(u + 0.5 - cx) / fl_x, -(v + 0.5 - cy) / fl_y, -np.ones_like(u)], axis=-1)
    directions = camera_dirs @ np.asarray(c2w)[:3, :3].T
    origins = np.broadcast_to(np.asarray(c2w)[:3, 3], directions.shape)
    return origins, directions


def project(points: np.ndarray, c2w: np.ndarray, fl_x: float, fl_y: float, cx: float, cy: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Project world points to pixel coordinates ``(x, y)`` (continuous; pixel centres at +0.5)
    and their z-depth. Points behind the camera get a negative z-depth."""
    w2c = np.linalg.inv(c2w)
    camera = np.asarray(points, dtype=np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z_depth = -camera[..., 2]
    x = cx + fl_x * camera[..., 0] / z_depth
    y = cy - fl_y * camera[..., 1] / z_depth
    return np.stack([x, y], axis=-1), z_depth
