"""The training pixels of one object: every positive and negative ray of the training views.

Regions are assigned once, with the poses training starts from (``transform_matrix``) and the
instance maps training sees (``instance_path``). Masked rays and rays that miss the object's box
are dropped here; a batch is a uniform draw from what is left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from objnerf import io
from objnerf.dataset import Dataset, Frame, SceneObject
from objnerf.errors import ObjnerfError
from objnerf.train.rays import NEGATIVE, POSITIVE, assign_regions, camera_directions, intersect_aabb, world_rays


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
    intr = dataset.intrinsics
    ids = io.read_instances(frame.instance_path).astype(np.int64)
    v, u = torch.meshgrid(torch.arange(intr.h, dtype=torch.float64), torch.arange(intr.w, dtype=torch.float64), indexing="ij")
    dirs = camera_directions(u.reshape(-1), v.reshape(-1), intr.fl_x, intr.fl_y, intr.cx, intr.cy)
    origins, directions, _ = world_rays(torch.from_numpy(frame.transform_matrix), dirs)
    t_near = {obj.id: intersect_aabb(origins, directions, torch.from_numpy(obj.aabb))[0] for obj in dataset.objects}
    regions = assign_regions(torch.from_numpy(ids.reshape(-1)), target.id, t_near[target.id], t_near)
    return regions.reshape(intr.h, intr.w).numpy()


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
