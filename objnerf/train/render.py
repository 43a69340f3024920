"""Sampling along rays and volume rendering (the paper's equation 1).

Samples are *packed*, as in nerfacc: a flat list of ``S`` samples, ray by ray, each with its
``ray_indices`` entry (which of the ``R`` rays it belongs to) and its ``t_starts`` / ``t_ends``
(distances along the unit-direction ray). Only samples in occupied cells of the occupancy grid
are made, so the field never sees empty space. Sums along a ray are segment sums over
``ray_indices``.

Marching: ray ``r`` takes steps ``t_k = t_near + (k + offset_r) step`` (``offset`` is a random
jitter in [0, 1) while training, 0.5 otherwise), keeps those with ``t_k < t_far`` in occupied
cells, and, after a no-grad density pass (early termination), drops those after the ray's
transmittance fell under ``train.early_stop_transmittance``. The fused C++ marcher
(``csrc/marching.cpp``) does this on the CPU; :func:`march_rays_reference` is the plain PyTorch
definition it is tested against, and the path on CUDA. Compositing likewise:
``csrc/compositing.cpp`` on the CPU, :func:`composite_reference` the definition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from objnerf.train import fused
from objnerf.train.field import DensityPass, ObjectField
from objnerf.train.fused import Precomputed
from objnerf.train.mlp import MLPActivations, as_rows


@dataclass
class RaySamples:
    ray_indices: torch.Tensor  # S int64, non-decreasing
    t_starts: torch.Tensor  # S
    t_ends: torch.Tensor  # S
    n_rays: int

    @property
    def deltas(self) -> torch.Tensor:
        return self.t_ends - self.t_starts

    @property
    def t_mid(self) -> torch.Tensor:
        return 0.5 * (self.t_starts + self.t_ends)

    def subset(self, keep: torch.Tensor) -> "RaySamples":
        """The samples ``keep`` selects (a mask, or indices)."""
        rows = as_rows(keep)
        return RaySamples(self.ray_indices.index_select(0, rows), self.t_starts.index_select(0, rows),
                          self.t_ends.index_select(0, rows), self.n_rays)

    def positions(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """S x 3 sample midpoints (differentiable in the rays, for pose optimisation)."""
        return origins.index_select(0, self.ray_indices) + self.t_mid[:, None] * directions.index_select(0, self.ray_indices)


def sum_by_ray(values: torch.Tensor, ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """``out[r] = sum_{i: ray_indices[i] = r} values[i]`` (values S or S x C).

    >>> sum_by_ray(torch.tensor([1.0, 2.0, 4.0]), torch.tensor([0, 0, 2]), 3).tolist()
    [3.0, 0.0, 4.0]
    """
    out = torch.zeros((n_rays,) + values.shape[1:], dtype=values.dtype, device=values.device)
    return out.index_add(0, ray_indices, values)


def exclusive_sum_by_ray(values: torch.Tensor, ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """``out[i] = sum of values[j] over the samples j < i of the same ray`` (packed samples,
    ``ray_indices`` non-decreasing). In float64: one cumsum runs over every ray of the batch, and
    in float32 its rounding would leak a batch-sized error into each ray's sum.

    >>> exclusive_sum_by_ray(torch.tensor([1.0, 2.0, 4.0, 8.0]), torch.tensor([0, 0, 1, 1]), 2).tolist()
    [0.0, 1.0, 0.0, 4.0]
    """
    wide = values.double()
    inclusive = torch.cumsum(wide, dim=0)
    exclusive = inclusive - wide
    # subtract, for each sample, the running total at the first sample of its ray
    first = torch.searchsorted(ray_indices, torch.arange(n_rays, device=ray_indices.device))
    first = first.clamp(max=max(len(values) - 1, 0))
    start_total = exclusive.index_select(0, first) if len(values) else exclusive.new_zeros(n_rays)
    return (exclusive - start_total.index_select(0, ray_indices)).to(values.dtype)


def compositing_weights(sigmas: torch.Tensor, deltas: torch.Tensor, ray_indices: torch.Tensor,
                        n_rays: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``w_i = T_i (1 - exp(-sigma_i delta_i))`` with ``T_i = exp(-sum_{j<i} sigma_j delta_j)``
    over the earlier samples of the same ray; also the final transmittance of each ray,
    ``T_N = exp(-sum_i sigma_i delta_i)`` (1 for a ray without samples).

    >>> w, t_final = compositing_weights(torch.tensor([0.0, 1e9, 5.0, 1.0]), torch.ones(4),
    ...                                  torch.tensor([0, 0, 0, 2]), 3)
    >>> w.tolist()[:3], t_final.tolist()[:2]  # an opaque second sample takes all the weight
    ([0.0, 1.0, 0.0], [0.0, 1.0])
    """
    optical = sigmas * deltas
    transmittance = torch.exp(-exclusive_sum_by_ray(optical, ray_indices, n_rays))
    weights = transmittance * (1.0 - torch.exp(-optical))
    return weights, torch.exp(-sum_by_ray(optical, ray_indices, n_rays))


def composite_reference(sigmas: torch.Tensor, colours: torch.Tensor, samples: RaySamples) -> tuple[torch.Tensor, ...]:
    """``(sum w_i c_i, O = sum w_i, sum w_i t_i, T_N, sum (w_i / O) c_i)`` per ray, the weights
    of :func:`compositing_weights`; in the last, the surface colour, the weights are held fixed
    (and ``O`` clamped at 1e-6), so its gradient reaches the colours only.

    >>> samples = RaySamples(torch.tensor([0, 0]), torch.tensor([1.0, 2.0]), torch.tensor([2.0, 3.0]), 2)
    >>> colour, opacity, depth, final, surface = composite_reference(torch.tensor([0.0, 1e9]),
    ...                                                              torch.tensor([[1.0, 0, 0], [0, 1.0, 0]]), samples)
    >>> colour.tolist(), opacity.tolist(), depth.tolist(), final.tolist()  # the opaque second sample
    ([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], [1.0, 0.0], [2.5, 0.0], [0.0, 1.0])
    """
    ray_indices, n_rays = samples.ray_indices, samples.n_rays
    weights, final = compositing_weights(sigmas, samples.deltas, ray_indices, n_rays)
    opacity = sum_by_ray(weights, ray_indices, n_rays)
    fixed = weights.detach() / opacity.detach().clamp(min=1e-6).index_select(0, ray_indices)
    return (sum_by_ray(weights[:, None] * colours, ray_indices, n_rays), opacity,
            sum_by_ray(weights * samples.t_mid, ray_indices, n_rays), final,
            sum_by_ray(fixed[:, None] * colours, ray_indices, n_rays))


def composite(sigmas: torch.Tensor, colours: torch.Tensor, samples: RaySamples,
              use_fused: bool = True) -> tuple[torch.Tensor, ...]:
    """:func:`composite_reference`, by the fused kernel (``csrc/compositing.cpp``, the same
    equations in one loop a ray) if ``use_fused`` and it applies: CPU float32, built, and no
    gradient wanted for the samples' distances (they come from the marcher, so none is)."""
    if (not use_fused or sigmas.device.type != "cpu" or sigmas.dtype != torch.float32 or colours.dtype != torch.float32
            or samples.t_starts.requires_grad or samples.t_ends.requires_grad or not fused.available()):
        return composite_reference(sigmas, colours, samples)
    return fused.composite(sigmas, colours, samples.deltas, samples.t_mid, samples.ray_indices, samples.n_rays)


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
    if not use_fused or origins.device.type != "cpu" or not fused.available():
        return march_rays_reference(origins, directions, t_near, t_far, step, steps, grid, offsets)
    occupied = grid.occupied if grid.warm else torch.empty(0, dtype=torch.bool)
    ray_indices, t = fused.extension().march(
        origins.detach().float().contiguous(), directions.detach().float().contiguous(), t_near.detach().contiguous(),
        t_far.detach().contiguous(), offsets.detach().contiguous() if offsets is not None else torch.empty(0), step,
        steps, occupied.contiguous(), grid.aabb.float(), grid.resolution)
    return RaySamples(ray_indices, t - 0.5 * step, t + 0.5 * step, len(origins))


def kept_rows(sigmas: torch.Tensor, samples: RaySamples, min_transmittance: float) -> torch.Tensor:
    """The samples whose transmittance before them, ``exp(-sum_{j<i} sigma_j delta_j)`` along
    their ray, exceeds ``min_transmittance`` (indices; a prefix of each ray). ``csrc/termination.cpp``
    repeats these operations for the rounds: change both (a test compares them bit for bit)."""
    transmittance_before = torch.exp(-exclusive_sum_by_ray(sigmas * samples.deltas, samples.ray_indices, samples.n_rays))
    return (transmittance_before > min_transmittance).nonzero(as_tuple=True)[0]


@torch.no_grad()
def terminate_early(field: ObjectField, samples: RaySamples, origins: torch.Tensor, directions: torch.Tensor,
                    min_transmittance: float, in_rounds: bool = False) -> tuple[RaySamples, DensityPass | None]:
    """Drop samples after a ray's transmittance fell below ``min_transmittance``, using a
    no-grad density pass (their weights are negligible, so they need no gradient). Also returns
    that pass for the kept samples, for the training pass to reuse (None if nothing was
    evaluated). ``in_rounds``: evaluate in rounds where the kernels allow
    (:func:`terminate_early_in_rounds`; the same result, faster when many samples are dropped)."""
    if not len(samples.ray_indices):
        return samples, None
    if in_rounds and field.rounds_here(origins):
        return terminate_early_in_rounds(field, samples, origins, directions, min_transmittance)
    sigmas, density_pass = field.density_pass(samples.positions(origins, directions))
    keep = kept_rows(sigmas, samples, min_transmittance)
    if len(keep) == len(sigmas):  # early in training nothing is dropped: skip the copies
        return samples, density_pass
    return samples.subset(keep), density_pass.subset(keep)


# the rounds' first size, and how far below the threshold a ray's transmittance must fall before
# its next samples are skipped (a factor 2: far beyond the rounding of the keep rule below)
FIRST_ROUND, STOP_MARGIN = 16, 0.5
# rounds pay once a step keeps under this share of its marched samples (late in training about a
# third; early, on the warming grid, nearly all, and the rounds only add calls)
ROUNDS_BELOW_KEPT_SHARE = 0.5


@torch.no_grad()
def terminate_early_in_rounds(field: ObjectField, samples: RaySamples, origins: torch.Tensor, directions: torch.Tensor,
                              min_transmittance: float) -> tuple[RaySamples, DensityPass]:
    """:func:`terminate_early` with its density pass in rounds (``csrc/termination.cpp``): a
    ray's samples are evaluated 16, 16, 32, 64, ... at a time until its transmittance falls below
    ``STOP_MARGIN * min_transmittance``, and the keep rule (:func:`kept_rows`, the same operations)
    then runs there over what was evaluated; positions too are computed there, as
    :meth:`RaySamples.positions` and the field's ``normalise`` compute them.
    Late in training that evaluates about half the marched samples
    (``tools/termination_rounds.py``). Every evaluated row is the one-pass's bit for bit, and every
    sample the one-pass keeps is evaluated (the stop's margin is far beyond its rounding), so both
    keep the same samples with the same density pass."""
    encoding = field.encoding
    kernel = field.density_net.fused_kernel(samples.t_starts)
    dtype = torch.bfloat16 if kernel == "amx" else torch.float32  # the kernel's own
    weights = [w.detach().to(dtype).contiguous() for w in field.density_net.weights()]
    features, outputs, kept, _ = fused.extension().density_in_rounds(
        origins.detach().float().contiguous(), directions.detach().float().contiguous(), samples.t_starts.contiguous(),
        samples.t_ends.contiguous(), samples.ray_indices.contiguous(), field.aabb, encoding.tables.detach(),
        encoding.resolutions, encoding.dense, weights, -math.log(STOP_MARGIN * min_transmittance), min_transmittance,
        FIRST_ROUND, kernel)
    density_pass = DensityPass(Precomputed(features), MLPActivations([], outputs))
    if len(kept) == len(samples.ray_indices):  # nothing dropped: skip the copies, as the one pass does
        return samples, density_pass
    return samples.subset(kept), density_pass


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
