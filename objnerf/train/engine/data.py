"""The training pixels of one object: every positive and negative ray of the training views.

Regions are assigned once, with the poses training starts from (``transform_matrix``) and the
instance maps training sees (``instance_path``). Masked rays and rays that miss the object's box
are dropped here; a batch is a uniform draw from what is left.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from objnerf import io
from objnerf.dataset import Dataset, Frame, Intrinsics, SceneObject
from objnerf.errors import ObjnerfError
from objnerf.train.engine.rays import MISSES, NEGATIVE, POSITIVE, assign_regions, camera_directions, intersect_aabb, world_rays


@dataclass
class PixelPool:
    camera: torch.Tensor  # P, index into the training cameras
    u: torch.Tensor  # P float pixel column
    v: torch.Tensor  # P float pixel row
    rgb: torch.Tensor  # P x 3 in [0, 1]
    depth_z: torch.Tensor  # P true z-depth, 0 where unknown
    positive: torch.Tensor  # P bool (else negative)
    counts: dict[str, int]  # rays per region, over all training pixels

    def __len__(self) -> int:
        return len(self.camera)

    def to(self, device: torch.device) -> "PixelPool":
        return PixelPool(*(t.to(device) for t in (self.camera, self.u, self.v, self.rgb, self.depth_z, self.positive)),
                         counts=self.counts)


def frame_regions(dataset: Dataset, frame: Frame, target: SceneObject) -> np.ndarray:
    """Region of every pixel of ``frame`` for ``target`` (H x W uint8)."""
    ids = io.read_instances(frame.instance_path).astype(np.int64)
    return pixel_regions(ids, frame.transform_matrix, dataset.intrinsics, target, dataset.objects)


def pixel_regions(ids: np.ndarray, c2w: np.ndarray, intr: Intrinsics, target: SceneObject,
                  objects: Sequence[SceneObject]) -> np.ndarray:
    """Region of every pixel (:func:`~objnerf.train.engine.rays.assign_regions`) of a view with instance
    map ``ids`` (H x W) from camera ``c2w``. Rays are cast, in float64, only in the window of
    pixels whose rays can meet the target's box (:func:`box_window`): every other pixel misses it."""
    regions = np.full((intr.h, intr.w), MISSES, np.uint8)
    rows, cols = box_window(target.aabb, c2w, intr)
    if rows.start >= rows.stop or cols.start >= cols.stop:
        return regions
    v, u = torch.meshgrid(torch.arange(rows.start, rows.stop, dtype=torch.float64),
                          torch.arange(cols.start, cols.stop, dtype=torch.float64), indexing="ij")
    dirs = camera_directions(u.reshape(-1), v.reshape(-1), intr.fl_x, intr.fl_y, intr.cx, intr.cy)
    origins, directions, _ = world_rays(torch.from_numpy(c2w), dirs)
    t_near = {obj.id: intersect_aabb(origins, directions, torch.from_numpy(obj.aabb))[0] for obj in objects}
    window_ids = torch.from_numpy(np.ascontiguousarray(ids[rows, cols]).reshape(-1))
    regions[rows, cols] = assign_regions(window_ids, target.id, t_near[target.id], t_near).reshape(u.shape).numpy()
    return regions


WINDOW_MARGIN = 2  # pixels around the box's projection: far beyond the slab test's rounding


def box_window(aabb: np.ndarray, c2w: np.ndarray, intr: Intrinsics) -> tuple[slice, slice]:
    """Rows and columns of the pixels whose rays can meet the box ``aabb`` (2 x 3): the bounding
    rectangle of its eight corners' projections, widened by ``WINDOW_MARGIN``, clipped to the
    image. A ray meets the box only through one of its points, and when every corner is in front
    of the camera every point projects inside the corners' hull. With a corner on or behind the
    camera's plane (the camera near or inside the box), the whole image. Projection as in
    :func:`~objnerf.train.engine.rays.camera_directions`: ``u = fl_x x / -z + cx - 0.5``,
    ``v = fl_y y / z + cy - 0.5`` in the camera frame (OpenGL, -z forward).

    >>> intr = Intrinsics(fl_x=100.0, fl_y=100.0, cx=50.0, cy=50.0, w=100, h=100)
    >>> box = np.array([[-0.1, -0.1, -2.1], [0.1, 0.1, -1.9]])  # 2 m ahead of a camera at the origin
    >>> box_window(box, np.eye(4), intr)  # the corners project to 44.2 .. 54.8
    (slice(42, 58, None), slice(42, 58, None))
    >>> box_window(box + [0.0, 0.0, 2.0], np.eye(4), intr)  # the camera inside: every pixel
    (slice(0, 100, None), slice(0, 100, None))
    """
    corners = np.array([[aabb[i][0], aabb[j][1], aabb[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    in_camera = (corners - c2w[:3, 3]) @ c2w[:3, :3]  # R^T (X - t), row by row
    z = in_camera[:, 2]
    if not np.all(z < 0):
        return slice(0, intr.h), slice(0, intr.w)
    u = intr.fl_x * in_camera[:, 0] / -z + intr.cx - 0.5
    v = intr.fl_y * in_camera[:, 1] / z + intr.cy - 0.5

    def span(values: np.ndarray, size: int) -> slice:
        low = int(np.floor(values.min())) - WINDOW_MARGIN
        high = int(np.ceil(values.max())) + WINDOW_MARGIN + 1
        return slice(min(max(low, 0), size), min(max(high, 0), size))

    return span(v, intr.h), span(u, intr.w)


def build_pool(dataset: Dataset, frames: list[Frame], target: SceneObject) -> PixelPool:
    cameras, us, vs, rgbs, depths, positives = [], [], [], [], [], []
    counts = {"positive": 0, "negative": 0, "masked": 0, "misses": 0}
    for index, frame in enumerate(frames):
        regions = frame_regions(dataset, frame, target)
        for name, code in (("positive", 0), ("negative", 1), ("masked", 2), ("misses", 3)):
            counts[name] += int((regions == code).sum())
        keep_v, keep_u = np.nonzero((regions == POSITIVE) | (regions == NEGATIVE))
        rgb = io.read_rgb(frame.image_path)[keep_v, keep_u]
        depth = (io.read_depth(frame.depth_path)[keep_v, keep_u] * dataset.depth_unit_scale_factor
                 if frame.depth_path is not None else np.zeros(len(keep_v), np.float32))
        cameras.append(np.full(len(keep_v), index, np.int64))
        us.append(keep_u)
        vs.append(keep_v)
        rgbs.append(rgb)
        depths.append(depth)
        positives.append(regions[keep_v, keep_u] == POSITIVE)
    if counts["positive"] == 0:
        raise ObjnerfError("object", f"{target.name!r} (id {target.id}) is in no training view's instance map: nothing to train on")
    return PixelPool(
        camera=torch.from_numpy(np.concatenate(cameras)),
        u=torch.from_numpy(np.concatenate(us).astype(np.float32)),
        v=torch.from_numpy(np.concatenate(vs).astype(np.float32)),
        rgb=torch.from_numpy(np.concatenate(rgbs).astype(np.float32) / 255.0),
        depth_z=torch.from_numpy(np.concatenate(depths).astype(np.float32)),
        positive=torch.from_numpy(np.concatenate(positives)),
        counts=counts,
    )
