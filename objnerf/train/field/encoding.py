"""The multiresolution hash encoding of Instant-NGP (Müller et al. 2022): the plain PyTorch
definition (:class:`HashGridReference`) and the fused kernel's autograd wrapper (:class:`HashGridFused`).

For level ``l`` of ``L`` the grid resolution is ``N_l = floor(N_min * b^l)`` with growth
``b = exp((ln N_max - ln N_min) / (L - 1))``. A point ``x`` in the unit cube falls in the cell
with corners ``floor(x N_l) + {0, 1}^3``; each corner indexes a table of ``T`` entries of ``F``
features, directly (``i + j (N_l + 1) + k (N_l + 1)^2``) when the level's ``(N_l + 1)^3`` corners
fit in the table, else through the spatial hash
``(i * 1) xor (j * 2654435761) xor (k * 805459861) mod T``. The level's feature is the trilinear
blend of its 8 corners; the encoding concatenates the levels (L * F values).

Worked example (one level, N = 1, a table holding corner values 0..7 by direct index): the cube's
centre blends all 8 corners equally and encodes to 3.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from objnerf import kernels

PRIMES = (1, 2654435761, 805459861)


@dataclass(frozen=True)
class HashGridConfig:
    levels: int = 16
    log2_table_size: int = 19
    features_per_level: int = 2
    base_resolution: int = 16
    finest_resolution: int = 2048

    @property
    def table_size(self) -> int:
        return 2 ** self.log2_table_size

    def resolutions(self) -> list[int]:
        if self.levels == 1:
            return [self.base_resolution]
        growth = math.exp((math.log(self.finest_resolution) - math.log(self.base_resolution)) / (self.levels - 1))
        return [int(math.floor(self.base_resolution * growth**level)) for level in range(self.levels)]

    def level_is_dense(self, resolution: int) -> bool:
        return (resolution + 1) ** 3 <= self.table_size

    @property
    def output_dim(self) -> int:
        return self.levels * self.features_per_level


CORNER_OFFSETS = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.int64)


def corner_indices(cell: torch.Tensor, resolution: int, table_size: int, dense: bool) -> torch.Tensor:
    """Table indices of the 8 corners of each cell (N x 3 int64 lower corners) -> N x 8."""
    corners = cell[:, None, :] + CORNER_OFFSETS.to(cell.device)[None]
    if dense:
        side = resolution + 1
        return corners[..., 0] + side * (corners[..., 1] + side * corners[..., 2])
    hashed = corners[..., 0] * PRIMES[0]
    hashed = torch.bitwise_xor(hashed, corners[..., 1] * PRIMES[1])
    hashed = torch.bitwise_xor(hashed, corners[..., 2] * PRIMES[2])
    return torch.remainder(hashed, table_size)


def cell_and_weights(points: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower cell corner (int64) and the 8 trilinear weights of each point in [0, 1]^3.

    Points on the upper boundary (x = 1) fall in the last cell with weight 1 on its far face.
    """
    scaled = points * resolution
    cell = torch.clamp(torch.floor(scaled), 0, resolution - 1)
    frac = scaled - cell
    offsets = CORNER_OFFSETS.to(points.device, points.dtype)
    weights = torch.where(offsets[None] > 0, frac[:, None, :], 1 - frac[:, None, :]).prod(dim=-1)
    return cell.long(), weights


class HashGridReference(nn.Module):
    """The plain PyTorch hash encoding: the reference the fast path is checked against."""

    def __init__(self, config: HashGridConfig):
        super().__init__()
        self.config = config
        self.resolutions = config.resolutions()
        # Instant-NGP initialises the tables uniformly in [-1e-4, 1e-4]
        self.tables = nn.Parameter(torch.empty(config.levels, config.table_size, config.features_per_level).uniform_(-1e-4, 1e-4))

    @property
    def output_dim(self) -> int:
        return self.config.output_dim

    def live_blocks(self) -> list[tuple[int, slice]]:
        """The blocks of ``tables`` that points can reach, as index tuples: a dense level's
        ``(N_l + 1)^3`` corners, a hashed level's whole table. Nothing outside ever has a
        gradient (the optimiser skips it).

        >>> HashGridReference(HashGridConfig(levels=2, log2_table_size=6, base_resolution=2, finest_resolution=8)).live_blocks()
        [(0, slice(0, 27, None)), (1, slice(0, 64, None))]
        """
        table_size = self.config.table_size
        return [(level, slice(0, (r + 1) ** 3 if self.config.level_is_dense(r) else table_size))
                for level, r in enumerate(self.resolutions)]

    def forward(self, points: torch.Tensor, precomputed=None) -> torch.Tensor:
        """``points``: N x 3 in [0, 1]^3 -> N x (L F) features. ``precomputed`` (features made
        earlier without grad, see :class:`Precomputed`) is a hint the reference ignores."""
        features = []
        for level, resolution in enumerate(self.resolutions):
            cell, weights = cell_and_weights(points, resolution)
            index = corner_indices(cell, resolution, self.config.table_size, self.config.level_is_dense(resolution))
            corner_features = self.tables[level][index]  # N x 8 x F
            features.append((weights[..., None].to(corner_features.dtype) * corner_features).sum(dim=1))
        return torch.cat(features, dim=-1)


class Precomputed:
    """Encoded features computed earlier (without grad) for exactly these points: the early
    termination pass encodes every sample, and the training pass reuses the rows it keeps
    instead of encoding them again. Not a tensor argument, so autograd treats the features as
    this function's own output."""

    def __init__(self, features: torch.Tensor):
        self.features = features


class _HashGridFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, tables, resolutions, dense, precomputed, table_step):
        points = points.contiguous()
        ctx.save_for_backward(points, tables)
        ctx.resolutions, ctx.dense, ctx.table_step = resolutions, dense, table_step
        if precomputed is not None:
            return precomputed.features
        return kernels.extension().forward(points, tables, resolutions, dense)

    @staticmethod
    def backward(ctx, grad_out):
        points, tables = ctx.saved_tensors
        want_points = ctx.needs_input_grad[0]
        if ctx.table_step is None or not ctx.needs_input_grad[1]:
            grad_tables, grad_points = kernels.extension().backward(grad_out, points, tables, ctx.resolutions, ctx.dense,
                                                                    want_points)
        else:  # the tables are stepped here and have no gradient
            grad_tables = None
            grad_points = ctx.table_step.run(grad_out, points, tables, ctx.resolutions, ctx.dense, want_points)
        return (grad_points if want_points else None), grad_tables, None, None, None, None


class TableStepInBackward:
    """The tables' Adam step taken by the encoding's backward (``kernels.extension().backward_adam``):
    each level's gradient is scattered into a scratch table that stays in cache and stepped at
    once, instead of the whole 67 MB gradient going to memory for the optimiser to read back
    (``csrc/hashgrid.cpp``, ``TableStep``). ``step`` is an
    :class:`objnerf.train.engine.optim.BackwardStep`."""

    def __init__(self, step, live_rows: list[int]):
        self.step, self.live_rows = step, live_rows

    def run(self, grad_out, points, tables, resolutions, dense, want_points) -> torch.Tensor:
        adam = self.step.begin()
        grad_points, tails = kernels.extension().backward_adam(
            grad_out, points, tables, resolutions, dense, want_points, True, adam["exp_avg"], adam["exp_avg_sq"],
            self.live_rows, adam["lr"], adam["beta1"], adam["beta2"], adam["eps"], adam["step"])
        # each level's last live values past a whole group of 8: torch's kernel, which rounds
        # them as its own scalar loop does (csrc/adam.h)
        views = []
        for level, rows in enumerate(self.live_rows):
            values = rows * tables.shape[2]
            first = values - values % 8
            if first < values:
                views.append((tables[level].view(-1)[first:values], tails[level, :values - first],
                              adam["exp_avg"][level].view(-1)[first:values], adam["exp_avg_sq"][level].view(-1)[first:values]))
        self.step.step_views(views)
        return grad_points


class HashGridFused(HashGridReference):
    """The reference's parameters, computed by the fused kernel where it applies."""

    def __init__(self, config: HashGridConfig):
        super().__init__(config)
        self.dense = [config.level_is_dense(r) for r in self.resolutions]
        self.enabled = True  # False: compute with the reference (the bench compares both on one field)
        self.table_step: TableStepInBackward | None = None

    def take_step_in_backward(self, step) -> None:
        """Have the fused backward take the tables' optimiser step (``step``:
        ``optim.Adam.hand_over(tables)``); it then leaves ``tables.grad`` empty. On the plain
        path (``enabled`` False, CUDA) the tables get their gradient as before."""
        rows = [block.stop for _, block in self.live_blocks()]
        self.table_step = TableStepInBackward(step, rows)

    def forward(self, points: torch.Tensor, precomputed: Precomputed | None = None) -> torch.Tensor:
        """``precomputed``: this encoding's output at ``points``, made earlier without grad."""
        if not self.enabled or points.device.type != "cpu" or points.dtype != torch.float32 or self.tables.dtype != torch.float32:
            return super().forward(points)
        if precomputed is not None and precomputed.features.shape != (len(points), self.output_dim):
            raise ValueError("precomputed features do not match the points")
        return _HashGridFunction.apply(points, self.tables, self.resolutions, self.dense, precomputed, self.table_step)
