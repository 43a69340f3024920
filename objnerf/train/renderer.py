"""Rendering a batch of rays: march (:mod:`objnerf.train.sampling.marching`), terminate early
(:mod:`objnerf.train.sampling.termination`), evaluate the field, composite
(:mod:`objnerf.train.volrend`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from objnerf.train.field.nerf import ObjectField
from objnerf.train.sampling.marching import march_rays
from objnerf.train.sampling.occupancy import OccupancyGrid
from objnerf.train.sampling.termination import terminate_early
from objnerf.train.volrend import composite


@dataclass
class RenderedRays:
    colour: torch.Tensor  # R x 3, composited over ``background``
    surface_colour: torch.Tensor  # R x 3, sum (w_i / O) c_i with the weights held fixed (0 if O = 0)
    opacity: torch.Tensor  # R, sum of weights
    depth: torch.Tensor  # R, sum w_i t_i (distance along the unit ray; not normalised)
    final_transmittance: torch.Tensor  # R
    n_samples: int  # through the field
    n_marched: int  # before early termination


def render_rays(field: ObjectField, origins: torch.Tensor, directions: torch.Tensor, t_near: torch.Tensor,
                t_far: torch.Tensor, grid: OccupancyGrid, step: float, max_samples: int,
                background: torch.Tensor, jitter: torch.Tensor | None = None,
                early_stop_transmittance: float = 0.0, terminate_in_rounds: bool = False) -> RenderedRays:
    """``C = sum w_i c_i + T_N c_bg``, ``D = sum w_i t_i`` (paper eq. 1, with Instant-NGP's
    background compositing), and the surface colour ``sum_i (w_i / O) c_i`` with ``O = sum w_i``
    (the colour where the ray ends; its gradient reaches the colours only).
    ``early_stop_transmittance > 0``: drop the samples behind that transmittance first
    (:func:`terminate_early`, in rounds with ``terminate_in_rounds``; 0 keeps every sample)."""
    samples = march_rays(origins, directions, t_near, t_far, step, max_samples, grid, jitter, use_fused=field.fused)
    n_marched = len(samples.ray_indices)
    density_pass = None
    if early_stop_transmittance > 0:
        samples, density_pass = terminate_early(field, samples, origins, directions, early_stop_transmittance,
                                                in_rounds=terminate_in_rounds)
    ray_indices = samples.ray_indices
    if len(ray_indices):
        sigmas, colours = field(samples.positions(origins, directions), directions, reuse=density_pass,
                                ray_indices=ray_indices)
    else:  # every candidate sample lay in empty cells
        sigmas, colours = origins.new_zeros(0), origins.new_zeros(0, 3)
    accumulated, opacity, depth, final, surface_colour = composite(sigmas, colours, samples, use_fused=field.fused)
    return RenderedRays(colour=accumulated + final[:, None] * background, surface_colour=surface_colour,
                        opacity=opacity, depth=depth, final_transmittance=final, n_samples=len(ray_indices),
                        n_marched=n_marched)
