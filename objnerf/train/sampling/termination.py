"""Early termination: after a no-grad density pass, drop the samples behind the point where a
ray's transmittance fell under ``train.early_stop_transmittance`` (their weights are negligible).
:func:`terminate_early` is the one-pass definition; :func:`terminate_early_in_rounds` evaluates
in rounds inside one C++ call (``csrc/termination.cpp``) and keeps the same samples.
"""

from __future__ import annotations

import math

import torch

from objnerf import kernels
from objnerf.train.field.encoding import Precomputed
from objnerf.train.field.mlp import MLPActivations
from objnerf.train.field.nerf import DensityPass, ObjectField
from objnerf.train.volrend import RaySamples, exclusive_sum_by_ray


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
    Late in training that evaluates about half the marched samples. Every evaluated row is the one-pass's bit for bit, and every
    sample the one-pass keeps is evaluated (the stop's margin is far beyond its rounding), so both
    keep the same samples with the same density pass."""
    encoding = field.encoding
    kernel = field.density_net.fused_kernel(samples.t_starts)
    dtype = torch.bfloat16 if kernel == "amx" else torch.float32  # the kernel's own
    weights = [w.detach().to(dtype).contiguous() for w in field.density_net.weights()]
    features, outputs, kept, _ = kernels.extension().density_in_rounds(
        origins.detach().float().contiguous(), directions.detach().float().contiguous(), samples.t_starts.contiguous(),
        samples.t_ends.contiguous(), samples.ray_indices.contiguous(), field.aabb, encoding.tables.detach(),
        encoding.resolutions, encoding.dense, weights, -math.log(STOP_MARGIN * min_transmittance), min_transmittance,
        FIRST_ROUND, kernel, field.raw_density_offset)
    density_pass = DensityPass(Precomputed(features), MLPActivations([], outputs))
    if len(kept) == len(samples.ray_indices):  # nothing dropped: skip the copies, as the one pass does
        return samples, density_pass
    return samples.subset(kept), density_pass
