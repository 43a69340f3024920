"""Sampling along rays and volume rendering (the paper's equation 1).

Samples are kept as a dense ``R x M`` grid (R rays, M steps of length ``dt`` from where each ray
enters the object's box) with a boolean ``valid`` mask: the field is evaluated only at valid
samples, everything else is zero. That keeps the compositing a plain ``cumsum`` along dim 1.

A sample is valid when it lies inside the box (``t < t_far``), in an occupied cell of the
occupancy grid, and, when a no-grad density pass has been made, before the ray's transmittance
fell under ``EARLY_STOP_TRANSMITTANCE`` (early termination).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from objnerf.train.field import ObjectField

EARLY_STOP_TRANSMITTANCE = 1e-4


@dataclass
class RaySamples:
    t_starts: torch.Tensor  # R x M, distance along unit-direction rays
    t_ends: torch.Tensor  # R x M
    valid: torch.Tensor  # R x M bool
    positions: torch.Tensor  # R x M x 3 sample midpoints

    @property
    def deltas(self) -> torch.Tensor:
        return self.t_ends - self.t_starts


def compositing_weights(sigmas: torch.Tensor, deltas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``w_i = T_i (1 - exp(-sigma_i delta_i))`` with ``T_i = exp(-sum_{j<i} sigma_j delta_j)``,
    along dim -1; also returns the final transmittance ``T_N = exp(-sum_i sigma_i delta_i)``.

    >>> w, t_final = compositing_weights(torch.tensor([[0.0, 1e9, 5.0]]), torch.ones(1, 3))
    >>> w.tolist(), float(t_final)  # an opaque second sample takes all the weight
    ([[0.0, 1.0, 0.0]], 0.0)
    """
    optical = sigmas * deltas
    before = torch.cumsum(optical, dim=-1) - optical  # exclusive cumsum
    transmittance = torch.exp(-before)
    weights = transmittance * (1.0 - torch.exp(-optical))
    return weights, torch.exp(-optical.sum(dim=-1))


class OccupancyGrid:
    """A coarse grid over the object's box marking where density might be (Instant-NGP).

    Every ``update`` decays each cell's density estimate by 0.95 and raises it to the field's
    density at a random point of the cell; a cell is occupied while its estimate, as opacity over
    one step, exceeds 0.01 (or the mean estimate, if that is lower, so a young field keeps
    cells). During warm-up every cell counts as occupied.
    """

    def __init__(self, aabb: torch.Tensor, resolution: int, step: float, device: torch.device):
        self.aabb = aabb.to(device)
        self.resolution = resolution
        self.density = torch.zeros(resolution**3, device=device)
        self.occupied = torch.ones(resolution**3, dtype=torch.bool, device=device)
        self.threshold = -math.log(1 - 0.01) / step  # density whose opacity over one step is 1 %
        self.warm = False

    def cell_index(self, positions: torch.Tensor) -> torch.Tensor:
        unit = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        cell = (unit * self.resolution).long().clamp(0, self.resolution - 1)
        return cell[..., 0] + self.resolution * (cell[..., 1] + self.resolution * cell[..., 2])

    def is_occupied(self, positions: torch.Tensor) -> torch.Tensor:
        if not self.warm:
            return torch.ones(positions.shape[:-1], dtype=torch.bool, device=positions.device)
        return self.occupied[self.cell_index(positions)]

    @torch.no_grad()
    def update(self, field: ObjectField, generator: torch.Generator, chunk: int = 65536) -> None:
        n = self.resolution
        index = torch.arange(n**3, device=self.density.device)
        cell = torch.stack([index % n, (index // n) % n, index // (n * n)], dim=-1).float()
        jitter = torch.rand(cell.shape, generator=generator, device="cpu").to(cell.device)
        positions = self.aabb[0] + (cell + jitter) / n * (self.aabb[1] - self.aabb[0])
        fresh = torch.cat([field.density(positions[i:i + chunk]) for i in range(0, len(positions), chunk)])
        self.density = torch.maximum(self.density * 0.95, fresh)
        self.occupied = self.density > min(self.threshold, float(self.density.mean()))
        self.warm = True

    def state_dict(self) -> dict:
        return {"density": self.density, "occupied": self.occupied, "warm": self.warm}

    def load_state_dict(self, state: dict) -> None:
        self.density, self.occupied, self.warm = state["density"], state["occupied"], state["warm"]


def sample_rays(origins: torch.Tensor, directions: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor,
                step: float, max_samples: int, grid: OccupancyGrid, jitter: torch.Tensor | None) -> RaySamples:
    """Steps of length ``step`` from ``t_near`` (offset by ``jitter`` in [0, 1) of a step while
    training, so the samples cover the ray), cut at ``t_far`` and at unoccupied cells."""
    span = float((t_far - t_near).max()) if len(t_near) else 0.0
    m = max(1, min(max_samples, int(math.ceil(span / step))))
    k = torch.arange(m, device=origins.device, dtype=origins.dtype)
    offset = jitter[:, None] if jitter is not None else 0.5
    t_mid = t_near[:, None] + (k[None] + offset) * step
    positions = origins[:, None, :] + t_mid[..., None] * directions[:, None, :]
    valid = (t_mid < t_far[:, None]) & grid.is_occupied(positions)
    return RaySamples(t_starts=t_mid - 0.5 * step, t_ends=t_mid + 0.5 * step, valid=valid, positions=positions)


def evaluate_field(field: ObjectField, samples: RaySamples, directions: torch.Tensor,
                   with_colour: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Density (R x M) and colour (R x M x 3) at the valid samples, zero elsewhere."""
    r, m = samples.valid.shape
    sigmas = torch.zeros(r, m, device=directions.device)
    index = samples.valid.nonzero(as_tuple=True)
    if not index[0].numel():
        return sigmas, (torch.zeros(r, m, 3, device=directions.device) if with_colour else None)
    positions = samples.positions[index]
    if with_colour:
        sigma, rgb = field(positions, directions[index[0]])
        colours = torch.zeros(r, m, 3, device=directions.device, dtype=rgb.dtype)
        colours = colours.index_put(index, rgb)
        return sigmas.index_put(index, sigma), colours
    return sigmas.index_put(index, field.density(positions)), None


@torch.no_grad()
def terminate_early(field: ObjectField, samples: RaySamples, directions: torch.Tensor) -> RaySamples:
    """Drop samples after a ray's transmittance fell below ``EARLY_STOP_TRANSMITTANCE``, using a
    no-grad density pass (their weights are negligible, so they need no gradient)."""
    sigmas, _ = evaluate_field(field, samples, directions, with_colour=False)
    optical = sigmas * samples.deltas
    transmittance_before = torch.exp(-(torch.cumsum(optical, dim=-1) - optical))
    return RaySamples(samples.t_starts, samples.t_ends, samples.valid & (transmittance_before > EARLY_STOP_TRANSMITTANCE),
                      samples.positions)


@dataclass
class RenderedRays:
    colour: torch.Tensor  # R x 3, composited over ``background``
    opacity: torch.Tensor  # R, sum of weights
    depth: torch.Tensor  # R, sum w_i t_i (distance along the unit ray; not normalised)
    final_transmittance: torch.Tensor  # R
    n_samples: int


def render_rays(field: ObjectField, origins: torch.Tensor, directions: torch.Tensor, t_near: torch.Tensor,
                t_far: torch.Tensor, grid: OccupancyGrid, step: float, max_samples: int,
                background: torch.Tensor, jitter: torch.Tensor | None = None, early_stop: bool = True) -> RenderedRays:
    """``C = sum w_i c_i + T_N c_bg``, ``D = sum w_i t_i`` (paper eq. 1, with Instant-NGP's
    background compositing)."""
    samples = sample_rays(origins, directions, t_near, t_far, step, max_samples, grid, jitter)
    if early_stop:
        samples = terminate_early(field, samples, directions)
    sigmas, colours = evaluate_field(field, samples, directions)
    weights, final = compositing_weights(sigmas, samples.deltas)
    t_mid = 0.5 * (samples.t_starts + samples.t_ends)
    colour = (weights[..., None] * colours).sum(dim=1) + final[:, None] * background
    return RenderedRays(colour=colour, opacity=weights.sum(dim=1), depth=(weights * t_mid).sum(dim=1),
                        final_transmittance=final, n_samples=int(samples.valid.sum()))
