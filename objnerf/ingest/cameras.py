"""Bring every image of a capture into one pinhole camera without distortion.

A dataset has one set of intrinsics and no distortion (docs/interface.md). A capture may have lens
distortion, or different intrinsics per frame. Each image is resampled into the *target* camera
(the first frame's focal lengths, principal point and size): for a target pixel centre ``(u, v)``
the ray ``((u - cx) / fx, (v - cy) / fy, 1)`` goes through the source camera's own projection
(COLMAP's ``img_from_cam``, so every COLMAP model is handled by COLMAP's code) to the source
pixel it came from. The camera centre and orientation stay, so a z-depth map stays a z-depth
map: depth and instance maps are resampled with nearest neighbour (no blended ids or depths).
"""

from __future__ import annotations

import cv2
import numpy as np

from objnerf.dataset import Intrinsics

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def pinhole_of(camera) -> Intrinsics:
    """The pinhole part of a ``pycolmap.Camera``: focal lengths, principal point, size."""
    return Intrinsics(fl_x=float(camera.focal_length_x), fl_y=float(camera.focal_length_y),
                      cx=float(camera.principal_point_x), cy=float(camera.principal_point_y),
                      w=int(camera.width), h=int(camera.height))


def is_target(camera, target: Intrinsics) -> bool:
    """Whether images of ``camera`` are already in the target camera (copied, not resampled)."""
    extra = np.asarray(camera.params)[list(camera.extra_params_idxs())]
    undistorted = camera.model.name in PINHOLE_MODELS or (
        camera.model.name in ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV") and not np.any(extra))
    return undistorted and pinhole_of(camera) == target


def resampling_maps(camera, target: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps: for each target pixel, where in the source image to read.

    Both conventions put pixel centres at +0.5, cv2 reads pixel ``i`` at coordinate ``i``.
    Target pixels whose ray the source camera cannot see get -1 (read as empty).

    >>> import pycolmap
    >>> same = pycolmap.Camera(model="PINHOLE", width=4, height=2, params=[2.0, 2.0, 2.0, 1.0])
    >>> map_x, map_y = resampling_maps(same, pinhole_of(same))
    >>> map_x[0].tolist(), map_y[:, 0].tolist()
    ([0.0, 1.0, 2.0, 3.0], [0.0, 1.0])
    """
    u, v = np.meshgrid(np.arange(target.w) + 0.5, np.arange(target.h) + 0.5)
    rays = np.stack([(u - target.cx) / target.fl_x, (v - target.cy) / target.fl_y, np.ones_like(u)], axis=-1)
    source = camera.img_from_cam(rays.reshape(-1, 3)).reshape(target.h, target.w, 2) - 0.5
    source[~np.all(np.isfinite(source), axis=-1)] = -1.0
    return source[..., 0].astype(np.float32), source[..., 1].astype(np.float32)


def resample(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], nearest: bool) -> np.ndarray:
    """``image`` read through ``maps``: bilinear for colour, nearest for ids and depth; outside
    the source image the result is 0 (black, no object, unknown depth)."""
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
