"""The occupancy grid: a coarse grid over the object's box marking where density might be, so
that marching makes no samples in empty space (Instant-NGP, nerfacc's ``OccGridEstimator``)."""

from __future__ import annotations

import math

import torch
from torch import nn

from objnerf.train.field.nerf import ObjectField


class OccupancyGrid(nn.Module):
    """A coarse grid over the object's box marking where density might be (Instant-NGP).

    Every ``update`` decays each cell's density estimate by ``decay`` (0.95) and raises it to
    the field's density at a random point of the cell; a cell is occupied while its estimate,
    as opacity over one marching step, exceeds ``threshold_opacity`` (0.01), or the mean
    estimate if that is lower, so that a young field keeps its cells. Until its first update
    every cell counts as occupied. An update with ``unoccupied_share < 1`` evaluates every
    occupied cell but only that share of the others, drawn at random; the rest only decay
    (Instant-NGP also refreshes part of its grid once training has settled). Its state is
    buffers (as nerfacc keeps it), so ``state_dict`` and ``.to(device)`` work as for any module.
    """

    def __init__(self, aabb: torch.Tensor, resolution: int, step: float, decay: float, threshold_opacity: float):
        super().__init__()
        self.register_buffer("aabb", aabb.detach().float().clone())
        self.register_buffer("density", torch.zeros(resolution**3))
        self.register_buffer("occupied", torch.ones(resolution**3, dtype=torch.bool))
        self.register_buffer("updated", torch.tensor(False))
        self.resolution = resolution
        self.decay = decay
        self.threshold = -math.log(1 - threshold_opacity) / step  # density whose opacity over one step is that

    @property
    def warm(self) -> bool:
        """Whether the grid was updated at least once (before that, every cell is occupied)."""
        return bool(self.updated)

    def cell_index(self, positions: torch.Tensor) -> torch.Tensor:
        unit = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        cell = (unit * self.resolution).long().clamp(0, self.resolution - 1)
        return cell[..., 0] + self.resolution * (cell[..., 1] + self.resolution * cell[..., 2])

    def is_occupied(self, positions: torch.Tensor) -> torch.Tensor:
        if not self.warm:
            return torch.ones(positions.shape[:-1], dtype=torch.bool, device=positions.device)
        return self.occupied[self.cell_index(positions)]

    @torch.no_grad()
    def update(self, field: ObjectField, generator: torch.Generator, chunk: int = 65536,
               unoccupied_share: float = 1.0) -> None:
        """``density <- max(decay * density, sigma(random point of the cell))`` at the evaluated
        cells, ``decay * density`` at the others, then the occupied cells anew (class
        docstring). Evaluated: every cell, or with ``unoccupied_share < 1`` on a warm grid, the
        occupied ones and each other with that probability.

        Example: a warm 64^3 grid with 15 % of its cells occupied evaluates 36 % of them at
        ``unoccupied_share=0.25`` (0.15 + 0.25 x 0.85)."""
        if not 0.0 < unoccupied_share <= 1.0:
            raise ValueError(f"unoccupied_share must be in (0, 1], got {unoccupied_share}")
        n = self.resolution
        if unoccupied_share < 1.0 and self.warm:
            drawn = torch.rand(n**3, generator=generator, device="cpu").to(self.occupied.device) < unoccupied_share
            index = (self.occupied | drawn).nonzero(as_tuple=True)[0]
        else:
            index = torch.arange(n**3, device=self.density.device)
        cell = torch.stack([index % n, (index // n) % n, index // (n * n)], dim=-1).float()
        jitter = torch.rand(cell.shape, generator=generator, device="cpu").to(cell.device)
        positions = self.aabb[0] + (cell + jitter) / n * (self.aabb[1] - self.aabb[0])
        fresh = (torch.cat([field.density(positions[i:i + chunk]) for i in range(0, len(positions), chunk)])
                 if len(positions) else positions.new_zeros(0))
        estimate = self.density * self.decay
        estimate[index] = torch.maximum(estimate[index], fresh)
        self.density.copy_(estimate)
        self.occupied.copy_(self.density > min(self.threshold, float(self.density.mean())))
        self.updated.fill_(True)
