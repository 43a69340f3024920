"""Volume rendering over packed samples (the paper's equation 1): the samples' layout, the
scans along rays, and compositing.

Samples are *packed*, as in nerfacc: a flat list of ``S`` samples, ray by ray, each with its
``ray_indices`` entry (which of the ``R`` rays it belongs to) and its ``t_starts`` / ``t_ends``
(distances along the unit-direction ray). Sums along a ray are segment sums over
``ray_indices``. Compositing runs in ``csrc/compositing.cpp`` on the CPU;
:func:`composite_reference` is the plain PyTorch definition it is tested against, and the path on
CUDA.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from objnerf import kernels
from objnerf.train.field.mlp import as_rows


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


class _CompositingFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigmas, colours, deltas, t_mid, ray_indices, n_rays):
        sigmas, colours, deltas, t_mid, ray_indices = (x.contiguous() for x in (sigmas, colours, deltas, t_mid, ray_indices))
        colour, opacity, depth, final, surface, weights = kernels.extension().composite_forward(
            sigmas, colours, deltas, t_mid, ray_indices, n_rays)
        ctx.save_for_backward(sigmas, colours, deltas, t_mid, ray_indices, weights, opacity, final)
        return colour, opacity, depth, final, surface

    @staticmethod
    def backward(ctx, grad_colour, grad_opacity, grad_depth, grad_final, grad_surface):
        grads = [g.contiguous() for g in (grad_colour, grad_opacity, grad_depth, grad_final, grad_surface)]
        grad_sigmas, grad_colours = kernels.extension().composite_backward(*grads, *ctx.saved_tensors)
        return grad_sigmas, grad_colours, None, None, None, None


def composite_fused(sigmas: torch.Tensor, colours: torch.Tensor, deltas: torch.Tensor, t_mid: torch.Tensor,
                    ray_indices: torch.Tensor, n_rays: int) -> tuple[torch.Tensor, ...]:
    """:func:`composite_reference` in one C++ pass a ray
    (``csrc/compositing.cpp``), forward and backward; the gradient reaches ``sigmas`` and
    ``colours`` only (the sample positions along the rays are not learnt)."""
    return _CompositingFunction.apply(sigmas, colours, deltas, t_mid, ray_indices, n_rays)


def composite(sigmas: torch.Tensor, colours: torch.Tensor, samples: RaySamples,
              use_fused: bool = True) -> tuple[torch.Tensor, ...]:
    """:func:`composite_reference`, by the fused kernel (``csrc/compositing.cpp``, the same
    equations in one loop a ray) if ``use_fused`` and it applies: CPU float32, built, and no
    gradient wanted for the samples' distances (they come from the marcher, so none is)."""
    if (not use_fused or sigmas.device.type != "cpu" or sigmas.dtype != torch.float32 or colours.dtype != torch.float32
            or samples.t_starts.requires_grad or samples.t_ends.requires_grad or not kernels.available()):
        return composite_reference(sigmas, colours, samples)
    return composite_fused(sigmas, colours, samples.deltas, samples.t_mid, samples.ray_indices, samples.n_rays)
