"""Marching: the packed samples of a batch of rays (:class:`objnerf.train.volrend.RaySamples`).

Ray ``r`` takes steps ``t_k = t_near + (k + offset_r) step`` (``offset`` is a random jitter in
[0, 1) while training, 0.5 otherwise) and keeps those with ``t_k < t_far`` in occupied cells of
the occupancy grid. The fused C++ marcher (``csrc/marching.cpp``) does this on the CPU;
:func:`march_rays_reference` is the plain PyTorch definition it is tested against, and the path
on CUDA.
"""

from __future__ import annotations

import math

import torch

from objnerf import kernels
from objnerf.train.sampling.occupancy import OccupancyGrid
from objnerf.train.volrend import RaySamples


def march_steps(t_near: torch.Tensor, t_far: torch.Tensor, step: float, max_samples: int) -> int:
    """Steps to take on every ray of a batch: enough for its longest ray, at most ``max_samples``."""
    span = float((t_far - t_near).detach().max()) if len(t_near) else 0.0  # no grad: a count of steps
    return max(1, min(max_samples, int(math.ceil(span / step))))


def march_rays_reference(origins: torch.Tensor, directions: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor,
                         step: float, steps: int, grid: OccupancyGrid, offsets: torch.Tensor | None) -> RaySamples:
    """The marching rule in plain PyTorch, over a dense ``R x steps`` grid of candidates."""
    k = torch.arange(steps, device=origins.device, dtype=origins.dtype)
    offset = offsets[:, None] if offsets is not None else 0.5
    t_mid = t_near[:, None] + (k[None] + offset) * step
    positions = origins[:, None, :] + t_mid[..., None] * directions[:, None, :]
    keep = (t_mid < t_far[:, None]) & grid.is_occupied(positions)
    ray_indices, _ = keep.nonzero(as_tuple=True)
    t = t_mid[keep]
    return RaySamples(ray_indices, t - 0.5 * step, t + 0.5 * step, len(origins))


def march_rays(origins: torch.Tensor, directions: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor,
               step: float, max_samples: int, grid: OccupancyGrid, offsets: torch.Tensor | None,
               use_fused: bool = True) -> RaySamples:
    """Packed samples of the rays (module docstring); the fused marcher if ``use_fused`` and it
    applies (CPU, built)."""
    steps = march_steps(t_near, t_far, step, max_samples)
    if not use_fused or origins.device.type != "cpu" or not kernels.available():
        return march_rays_reference(origins, directions, t_near, t_far, step, steps, grid, offsets)
    occupied = grid.occupied if grid.warm else torch.empty(0, dtype=torch.bool)
    ray_indices, t = kernels.extension().march(
        origins.detach().float().contiguous(), directions.detach().float().contiguous(), t_near.detach().contiguous(),
        t_far.detach().contiguous(), offsets.detach().contiguous() if offsets is not None else torch.empty(0), step,
        steps, occupied.contiguous(), grid.aabb.float(), grid.resolution)
    return RaySamples(ray_indices, t - 0.5 * step, t + 0.5 * step, len(origins))
