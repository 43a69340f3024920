"""Marching and early termination (``objnerf/train/sampling/``): the fused marcher and the rounds
against their plain PyTorch definitions."""

from __future__ import annotations

import pytest
import torch

from objnerf.train.engine.rays import intersect_aabb
from objnerf.train.field.encoding import HashGridConfig
from objnerf.train.sampling.marching import march_rays, march_rays_reference, march_steps
from objnerf.train.sampling.occupancy import OccupancyGrid
from tests.conftest import CountingRounds


@pytest.mark.parametrize("warm, jitter", [(True, True), (True, False), (False, True)])
def test_fused_marcher_matches_the_reference(warm: bool, jitter: bool):
    from objnerf import kernels

    assert kernels.available()
    generator = torch.Generator().manual_seed(4)
    aabb = torch.tensor([[-0.2, -0.1, 0.0], [0.3, 0.25, 0.4]])
    grid = OccupancyGrid(aabb, 16, 0.01, decay=0.95, threshold_opacity=0.01)
    grid.occupied.copy_(torch.rand(16**3, generator=generator) < 0.3)
    grid.updated.fill_(warm)
    origins = torch.randn(500, 3, generator=generator) * 0.2 + torch.tensor([0.0, 0.0, 0.8])
    directions = torch.nn.functional.normalize(torch.tensor([0.05, 0.07, 0.2]) - origins, dim=-1)
    directions = torch.nn.functional.normalize(directions + 0.1 * torch.randn(500, 3, generator=generator), dim=-1)
    t_near, t_far = intersect_aabb(origins, directions, aabb)
    hits = torch.isfinite(t_near)
    origins, directions, t_near, t_far = origins[hits], directions[hits], t_near[hits], t_far[hits]
    assert len(origins) > 300
    offsets = torch.rand(len(origins), generator=generator) if jitter else None
    steps = march_steps(t_near, t_far, 0.004, 513)
    expected = march_rays_reference(origins, directions, t_near, t_far, 0.004, steps, grid, offsets)
    got = march_rays(origins, directions, t_near, t_far, 0.004, 513, grid, offsets)
    assert len(expected.ray_indices) > 1000
    assert torch.equal(got.ray_indices, expected.ray_indices)
    assert torch.equal(got.t_starts, expected.t_starts) and torch.equal(got.t_ends, expected.t_ends)


def test_fused_marcher_matches_the_reference_on_axis_rays_and_a_sparse_grid():
    """Rays along the axes (direction components exactly 0, so positions sit on cell faces for
    whole runs) and from inside the box, through a sparse grid: the reference's samples, bit
    for bit."""
    generator = torch.Generator().manual_seed(9)
    aabb = torch.tensor([[-0.2, -0.1, 0.0], [0.3, 0.25, 0.4]])
    grid = OccupancyGrid(aabb, 32, 0.002, decay=0.95, threshold_opacity=0.01)
    grid.occupied.copy_(torch.rand(32**3, generator=generator) < 0.03)
    grid.updated.fill_(True)
    inside = aabb[0] + torch.rand(300, 3, generator=generator) * (aabb[1] - aabb[0])
    outside = torch.randn(300, 3, generator=generator) * 0.2 + torch.tensor([0.0, 0.0, 0.8])
    origins = torch.cat([inside, outside])
    directions = torch.nn.functional.normalize(torch.randn(600, 3, generator=generator), dim=-1)
    axes = torch.eye(3).repeat(50, 1) * torch.where(torch.rand(150, 1, generator=generator) < 0.5, -1.0, 1.0)
    directions[:150] = axes  # along the axes, from inside
    directions[300:450] = torch.nn.functional.normalize(torch.tensor([0.05, 0.07, 0.2]) - origins[300:450], dim=-1)
    t_near, t_far = intersect_aabb(origins, directions, aabb)
    hits = torch.isfinite(t_near)
    origins, directions, t_near, t_far = origins[hits], directions[hits], t_near[hits].clamp(min=0), t_far[hits]
    assert len(origins) > 400
    offsets = torch.rand(len(origins), generator=generator)
    steps = march_steps(t_near, t_far, 0.002, 1024)
    expected = march_rays_reference(origins, directions, t_near, t_far, 0.002, steps, grid, offsets)
    got = march_rays(origins, directions, t_near, t_far, 0.002, 1024, grid, offsets)
    assert len(expected.ray_indices) > 1500
    assert torch.equal(got.ray_indices, expected.ray_indices)
    assert torch.equal(got.t_starts, expected.t_starts)


def grazing_block_faces(seed: int, resolution: int, scale: float):
    """Rays lying in the planes of the grid's x block faces (every 8th cell), or a rounding error
    to 1e-5 of the box across them, nearly parallel to them, from origins up to ``scale`` away,
    through a grid whose cells just beyond those faces are occupied in patches: where the
    marcher skips an empty block's stretch, a margin too thin for the float rounding of a
    position drops or adds samples here."""
    generator = torch.Generator().manual_seed(seed)
    lower = (torch.rand(3, generator=generator) - 0.5) * scale
    extent = 0.1 + torch.rand(3, generator=generator) * 0.4
    aabb = torch.stack([lower, lower + extent])
    grid = OccupancyGrid(aabb, resolution, 0.01, decay=0.95, threshold_opacity=0.01)
    occupied = torch.rand(resolution, resolution, resolution, generator=generator) < 0.01  # z, y, x
    faces = torch.arange(8, resolution, 8)
    occupied[:, :, faces] |= torch.rand(resolution, resolution, len(faces), generator=generator) < 0.3
    grid.occupied.copy_(occupied.flatten())
    grid.updated.fill_(True)
    n = 4000
    points = lower + torch.rand(n, 3, generator=generator) * extent
    face = faces[torch.randint(len(faces), (n,), generator=generator)].float()
    nudge = torch.tensor([0.0, 1e-7, -1e-7, 1e-6, -1e-6, 1e-5, -1e-5])[torch.randint(7, (n,), generator=generator)]
    points[:, 0] = lower[0] + (face / resolution + nudge) * extent[0]
    directions = torch.randn(n, 3, generator=generator)
    tilt = torch.tensor([0.0, 1e-7, 1e-5, 1e-3])[torch.randint(4, (n,), generator=generator)]
    directions[:, 0] = torch.randn(n, generator=generator) * tilt
    directions = torch.nn.functional.normalize(directions, dim=-1)
    origins = points - directions * (0.3 + torch.rand(n, 1, generator=generator))
    t_near, t_far = intersect_aabb(origins, directions, aabb)
    hits = torch.isfinite(t_near)
    offsets = torch.rand(int(hits.sum()), generator=generator)
    return origins[hits], directions[hits], t_near[hits].clamp(min=0), t_far[hits], grid, offsets


# a margin of zero fails the first four (a scratch build of the marcher, tried); the last two add
# the 64^3 grid and one that is not a multiple of the blocks
@pytest.mark.parametrize("seed, resolution, scale", [(9, 20, 100.0), (21, 20, 10.0), (29, 20, 0.1), (46, 32, 0.1),
                                                     (0, 64, 1.0), (7, 13, 10.0)])
def test_fused_marcher_matches_the_reference_where_rays_graze_empty_blocks(seed: int, resolution: int, scale: float):
    """The fused marcher passes over the steps of a ray's stretch through an empty block of
    cells (``csrc/marching.cpp``): on rays grazing the blocks' faces, off-centre boxes and a
    grid that is not a multiple of the blocks, still the reference's samples bit for bit."""
    origins, directions, t_near, t_far, grid, offsets = grazing_block_faces(seed, resolution, scale)
    step = float((grid.aabb[1] - grid.aabb[0]).norm()) / 256
    steps = march_steps(t_near, t_far, step, 1024)
    expected = march_rays_reference(origins, directions, t_near, t_far, step, steps, grid, offsets)
    got = march_rays(origins, directions, t_near, t_far, step, 1024, grid, offsets)
    assert len(expected.ray_indices) > 50_000
    assert torch.equal(got.ray_indices, expected.ray_indices)
    assert torch.equal(got.t_starts, expected.t_starts)


def test_the_fused_marcher_checks_its_inputs():
    from objnerf import kernels

    ext = kernels.extension()
    rays = torch.zeros(4, 3)
    t = torch.zeros(4)
    good = dict(offsets=torch.zeros(4), occupied=torch.ones(8, dtype=torch.bool))
    args = lambda offsets, occupied: (rays, rays, t, t + 1, offsets, 0.1, 8, occupied, torch.zeros(2, 3), 2)  # noqa: E731
    ext.march(*args(**good))
    with pytest.raises(RuntimeError, match="offsets"):
        ext.march(*args(torch.zeros(3), good["occupied"]))
    with pytest.raises(RuntimeError, match="resolution"):
        ext.march(*args(good["offsets"], torch.ones(9, dtype=torch.bool)))
    with pytest.raises(RuntimeError, match="N x 3"):
        ext.march(torch.zeros(4, 2), rays, t, t + 1, good["offsets"], 0.1, 8, good["occupied"], torch.zeros(2, 3), 2)


@pytest.mark.parametrize("density_unit", ["metre", "box"])
def test_early_termination_in_rounds_keeps_what_the_one_pass_keeps(density_unit: str):
    """``termination.terminate_early_in_rounds`` (the density pass a ray at a time in rounds, in C++)
    against the one pass over every marched sample: the same kept samples, encodings and density
    outputs, bit for bit, while evaluating fewer samples; on rays short enough that nothing is
    dropped, the samples come back as they were."""
    from objnerf import kernels
    from objnerf.train import volrend
    from objnerf.train.field.nerf import ObjectField
    from objnerf.train.sampling import termination

    torch.manual_seed(0)
    config = HashGridConfig(levels=6, log2_table_size=14, base_resolution=4, finest_resolution=200)
    # box: a 1.5 m box, so that sigma = exp(raw) / 1.5 (raw + ln(2/3)) and the offset's add runs
    box = [[-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]] if density_unit == "metre" else [[-0.75, -0.75, -0.6], [0.75, 0.75, 0.9]]
    field = ObjectField(torch.tensor(box), config, kernels="fused", density_unit=density_unit)
    assert field.raw_density_offset == pytest.approx(0.0 if density_unit == "metre" else -0.405465, abs=1e-6)
    if not field.rounds_here(torch.zeros(1)):  # no fused MLP here (neither AVX-512 nor AVX2): the one pass is the only path
        assert field.density_net.fused_kernel(torch.zeros(1)) is None
        pytest.skip("no fused float32 MLP builds on this CPU (it needs AVX2 and FMA): the rounds cannot run here")
    with torch.no_grad():
        field.encoding.tables.uniform_(-1, 1)
    n_rays = 500
    origins = torch.tensor([0.0, 0.0, 0.1]) + torch.randn(n_rays, 3) * 0.01
    directions = torch.nn.functional.normalize(torch.randn(n_rays, 3), dim=-1)
    counts = torch.randint(0, 120, (n_rays,))
    ray_indices = torch.repeat_interleave(torch.arange(n_rays), counts)
    t_starts = (torch.arange(len(ray_indices)) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)) * 0.002
    # long deltas (overlapping intervals do not matter here): a ray's transmittance falls below
    # 1e-2 within its first 32 of up to 120 samples
    samples = volrend.RaySamples(ray_indices, t_starts.float(), t_starts.float() + 0.2, n_rays)

    counting = CountingRounds(kernels.extension())

    for min_transmittance, some_dropped in ((1e-2, True), (1e-30, False)):
        kept, density_pass = termination.terminate_early(field, samples, origins, directions, min_transmittance)
        saved, kernels.extension = kernels.extension, lambda: counting
        try:
            in_rounds, rounds_pass = termination.terminate_early(field, samples, origins, directions, min_transmittance,
                                                            in_rounds=True)
        finally:
            kernels.extension = saved
        assert torch.equal(in_rounds.ray_indices, kept.ray_indices) and torch.equal(in_rounds.t_starts, kept.t_starts)
        assert torch.equal(rounds_pass.encoding.features, density_pass.encoding.features)
        assert torch.equal(rounds_pass.density_net.output, density_pass.density_net.output)
        assert (len(kept.ray_indices) < len(ray_indices)) == some_dropped, (len(kept.ray_indices), len(ray_indices))
        if some_dropped:
            assert len(kept.ray_indices) <= counting.calls[-1][1] < len(ray_indices)
        else:
            assert in_rounds is samples
