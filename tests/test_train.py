"""Training's building blocks against independent references, and a real (tiny) training run."""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

from objnerf import provenance
from objnerf.cli import compose
from objnerf.errors import ObjnerfError
from objnerf.train.encoding import HashGridConfig, HashGridReference
from objnerf.train.rays import (MASKED, MISSES, NEGATIVE, POSITIVE, assign_regions, camera_directions, hat, intersect_aabb,
                                se3_exp, world_rays)
from objnerf.train.render import (OccupancyGrid, RaySamples, composite, composite_reference, compositing_weights,
                                   exclusive_sum_by_ray, march_rays, march_rays_reference, march_steps)
from tests.conftest import REPO, SMALL_TRAIN, render_once, run_stage


def test_weights_of_constant_density_slabs():
    """Three rays in one packed batch, each through a slab of its own density (and one ray with
    no samples), against the closed forms."""
    slabs = [(7.0, 0.5, 400), (2.0, 0.3, 150), (30.0, 0.2, 250)]  # sigma, length, samples
    ray_indices = torch.cat([torch.full((m,), r if r < 2 else 3) for r, (_, _, m) in enumerate(slabs)])
    sigmas = torch.cat([torch.full((m,), sigma, dtype=torch.float64) for sigma, _, m in slabs])
    deltas = torch.cat([torch.full((m,), length / m, dtype=torch.float64) for _, length, m in slabs])
    weights, final = compositing_weights(sigmas, deltas, ray_indices, 4)
    assert float(final[2]) == 1.0  # no samples: the ray goes through
    offset = 0
    for ray, (sigma, length, m) in zip((0, 1, 3), slabs):
        w = weights[offset:offset + m].numpy()
        offset += m
        i = np.arange(m)
        step = length / m
        expected = np.exp(-sigma * i * step) * (1 - np.exp(-sigma * step))  # T_i (1 - exp(-sigma delta))
        np.testing.assert_allclose(w, expected, rtol=1e-10)
        assert math.isclose(float(w.sum()), 1 - math.exp(-sigma * length), rel_tol=1e-10)
        assert math.isclose(float(final[ray]), math.exp(-sigma * length), rel_tol=1e-10)
        # expected termination depth: int_0^L t sigma exp(-sigma t) dt = 1/sigma - (L + 1/sigma) exp(-sigma L)
        t_mid = (i + 0.5) * step
        closed = 1 / sigma - (length + 1 / sigma) * math.exp(-sigma * length)
        assert abs(float((w * t_mid).sum()) - closed) < step


def test_packed_transmittance_in_float32_against_a_per_ray_float64_loop():
    """Many rays in one batch: the batch-wide cumsum must not leak rounding between rays."""
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 60, size=3000)
    ray_indices = torch.from_numpy(np.repeat(np.arange(len(counts)), counts))
    optical = rng.exponential(0.3, size=int(counts.sum()))
    got = exclusive_sum_by_ray(torch.from_numpy(optical).float(), ray_indices, len(counts))
    expected, offset = np.zeros_like(optical), 0
    for m in counts:
        expected[offset:offset + m] = np.concatenate([[0.0], np.cumsum(optical[offset:offset + m])[:-1]]) if m else []
        offset += m
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6, atol=1e-6)


def packed_batch(seed: int, n_rays: int = 3000) -> tuple[torch.Tensor, torch.Tensor, RaySamples]:
    """Random packed samples (float64) as training makes them: rays without samples, rays of one,
    rays up to 60; densities from none to opaque (exp(20) over a step of a few mm)."""
    generator = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 61, (n_rays,), generator=generator)
    counts[torch.rand(n_rays, generator=generator) < 0.2] = 0
    counts[torch.rand(n_rays, generator=generator) < 0.05] = 1
    ray_indices = torch.repeat_interleave(torch.arange(n_rays), counts)
    n = len(ray_indices)
    sigmas = torch.exp(torch.randn(n, generator=generator, dtype=torch.float64) * 4)
    sigmas[torch.rand(n, generator=generator) < 0.1] = 0.0
    sigmas[torch.rand(n, generator=generator) < 0.01] = math.exp(20.0)
    colours = torch.rand(n, 3, generator=generator, dtype=torch.float64)
    t_starts = torch.rand(n, generator=generator, dtype=torch.float64) + 0.3
    deltas = torch.full((n,), 0.004, dtype=torch.float64) * (0.5 + torch.rand(n, generator=generator, dtype=torch.float64))
    return sigmas, colours, RaySamples(ray_indices, t_starts, t_starts + deltas, n_rays)


def relative_error(got: torch.Tensor, expected: torch.Tensor) -> float:
    return float((got.double() - expected).norm() / expected.norm())


@pytest.mark.parametrize("seed", [0, 1])
def test_fused_compositing_matches_the_reference_in_float32_and_float64(seed: int):
    """``csrc/compositing.cpp`` against :func:`composite_reference`: its five outputs and the
    gradients of a loss through all of them, within 1e-5 relative of the reference in float32
    (what it replaces) and as close to the reference in float64 (the definition) as that is;
    value by value too, so a ray leaking into the next would show."""
    from objnerf.train import fused

    assert fused.available(), "the fused extension must build here (make builds it at install time)"
    sigmas64, colours64, samples64 = packed_batch(seed)
    samples32 = RaySamples(samples64.ray_indices, samples64.t_starts.float(), samples64.t_ends.float(), samples64.n_rays)
    upstream = [torch.randn(shape, generator=torch.Generator().manual_seed(seed + 10), dtype=torch.float64)
                for shape in ((samples64.n_rays, 3), (samples64.n_rays,), (samples64.n_rays,), (samples64.n_rays,), (samples64.n_rays, 3))]

    def run(compose, sigmas, colours, samples):
        sigmas, colours = sigmas.clone().requires_grad_(), colours.clone().requires_grad_()
        outputs = compose(sigmas, colours, samples)
        sum((out.double() * g).sum() for out, g in zip(outputs, upstream)).backward()
        return [out.detach() for out in outputs] + [sigmas.grad, colours.grad]

    expected = run(composite_reference, sigmas64, colours64, samples64)
    plain32 = run(composite_reference, sigmas64.float(), colours64.float(), samples32)
    got = run(lambda s, c, x: composite(s, c, x, use_fused=True), sigmas64.float(), colours64.float(), samples32)
    names = ["colour", "opacity", "depth", "final", "surface", "sigma gradient", "colour gradient"]
    for name, g, e, p in zip(names, got, expected, plain32):
        assert g.dtype == torch.float32
        assert relative_error(g, p.double()) < 1e-5, name
        # and each value, to 1e-5 of the tensor's largest
        assert torch.allclose(g, p, rtol=1e-4, atol=1e-5 * float(p.abs().max())), name
        # against float64, as close as float32 arithmetic allows: the surface colour of a ray of
        # opacity 1e-8 is 1 - exp(-tau) rounded, in both (3e-4 relative over the batch)
        assert relative_error(g, e) <= 1.1 * relative_error(p, e) + 1e-7, name
    empty = samples32.ray_indices.bincount(minlength=samples32.n_rays) == 0
    assert bool(empty.any()) and torch.equal(got[3][empty], torch.ones(int(empty.sum())))  # nothing in the way


def test_fused_compositing_checks_its_inputs():
    from objnerf.train import fused

    ext = fused.extension()
    sigmas, colours, t = torch.ones(3), torch.ones(3, 3), torch.ones(3)
    ext.composite_forward(sigmas, colours, t, t, torch.tensor([0, 0, 2]), 3)
    with pytest.raises(RuntimeError, match="non-decreasing"):
        ext.composite_forward(sigmas, colours, t, t, torch.tensor([0, 2, 1]), 3)
    with pytest.raises(RuntimeError, match="out of range"):
        ext.composite_forward(sigmas, colours, t, t, torch.tensor([0, 1, 3]), 3)
    with pytest.raises(RuntimeError, match="S x 3"):
        ext.composite_forward(sigmas, torch.ones(3, 2), t, t, torch.tensor([0, 1, 2]), 3)


@pytest.mark.parametrize("warm, jitter", [(True, True), (True, False), (False, True)])
def test_fused_marcher_matches_the_reference(warm: bool, jitter: bool):
    from objnerf.train import fused

    assert fused.available()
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


def test_aabb_clipping_against_brute_force():
    rng = np.random.default_rng(0)
    aabb = torch.tensor([[-0.2, -0.1, 0.0], [0.3, 0.25, 0.4]], dtype=torch.float64)
    origins = torch.from_numpy(rng.uniform(-1, 1, (300, 3)))
    directions = torch.from_numpy(rng.normal(size=(300, 3)))
    aim = torch.from_numpy(rng.uniform(aabb[0].numpy(), aabb[1].numpy(), (150, 3)))
    directions[:150] = aim - origins[:150]  # half of the rays go through the box
    directions /= directions.norm(dim=-1, keepdim=True)
    t_near, t_far = intersect_aabb(origins, directions, aabb)
    t = torch.linspace(0, 4, 40001, dtype=torch.float64)
    points = origins[:, None] + t[None, :, None] * directions[:, None]
    inside = ((points >= aabb[0]) & (points <= aabb[1])).all(-1)
    step = float(t[1])
    for ray in range(300):
        hit = inside[ray].nonzero()
        if len(hit) == 0:
            assert not torch.isfinite(t_near[ray])
            continue
        assert abs(float(t_near[ray]) - float(t[hit[0]])) <= step + 1e-12
        assert abs(float(t_far[ray]) - float(t[hit[-1]])) <= step + 1e-12
    assert torch.isfinite(t_near).sum() > 30 and (~torch.isfinite(t_near)).sum() > 30


def test_ray_regions_in_a_hand_built_two_object_scene():
    # Camera at the origin looking along +x. Object 1 (the one trained) has its box at x in [2, 3];
    # object 2's box sits in front of it at x in [1, 1.5] and y in [0, 1]; object 3's box is
    # behind, at x in [4, 5].
    boxes = {1: [[2, -1, -1], [3, 1, 1]], 2: [[1, 0, -1], [1.5, 1, 1]], 3: [[4, -1, -1], [5, 1, 1]]}
    origins = torch.zeros(6, 3)
    directions = torch.tensor([[1.0, 0.1, 0.0],   # id 1: positive
                               [1.0, 0.3, 0.0],   # id 2, whose box is in front: masked
                               [1.0, -0.2, 0.0],  # id 3, behind the object's box: negative
                               [1.0, -0.3, 0.1],  # id 0, background through the box: negative
                               [1.0, 0.3, 0.0],   # id 0 behind object 2's box: still negative
                               [0.0, 1.0, 0.0]])  # misses object 1's box: never sampled
    directions /= directions.norm(dim=-1, keepdim=True)
    ids = torch.tensor([1, 2, 3, 0, 0, 2])
    t_near = {k: intersect_aabb(origins, directions, torch.tensor(b, dtype=torch.float32))[0] for k, b in boxes.items()}
    regions = assign_regions(ids, 1, t_near[1], t_near)
    assert regions.tolist() == [POSITIVE, MASKED, NEGATIVE, NEGATIVE, NEGATIVE, MISSES]


def test_pixel_regions_match_casting_every_pixel():
    """The pool's regions, cast only in the box's window of pixels, against every pixel's ray:
    cameras far and near, the box at the image's edge, half behind the camera, behind it, and a
    camera inside it; three other boxes, one in front of the target's."""
    from objnerf.dataset import Intrinsics, SceneObject
    from objnerf.geometry import look_at
    from objnerf.train.data import box_window, pixel_regions

    intr = Intrinsics(fl_x=90.0, fl_y=80.0, cx=61.0, cy=44.5, w=120, h=90)
    box = lambda lo, hi, i: SceneObject(i, f"o{i}", np.array([lo, hi], float), np.array([lo, hi], float))  # noqa: E731
    target = box([-0.08, -0.07, -0.02], [0.09, 0.07, 0.08], 1)
    objects = [target, box([0.1, -0.1, 0.0], [0.2, 0.0, 0.1], 2), box([-0.3, -0.05, 0.0], [-0.2, 0.05, 0.1], 3),
               box([-0.02, 0.1, 0.0], [0.03, 0.15, 0.05], 4)]
    centre = np.array([0.005, 0.0, 0.03])
    rng = np.random.default_rng(5)
    cameras = [look_at(centre + r * d / np.linalg.norm(d), centre) for r in (0.3, 0.6, 1.5)
               for d in rng.normal(size=(4, 3)) + [0.0, 0.0, 1.0]]
    edge = look_at(np.array([0.6, 0.0, 0.3]), np.array([0.6 * 0.2, 0.35, 0.3 * 0.8]))  # the box near a corner of the view
    half_behind = look_at(np.array([0.0, 0.0, 0.03]), np.array([1.0, 0.0, 0.03]))  # at the box's middle, looking out
    behind = look_at(np.array([0.5, 0.0, 0.03]), np.array([1.5, 0.0, 0.03]))
    cameras += [edge, half_behind, behind]
    windowed = 0
    for c2w in cameras:
        ids = rng.integers(0, 5, size=(intr.h, intr.w))
        v, u = torch.meshgrid(torch.arange(intr.h, dtype=torch.float64), torch.arange(intr.w, dtype=torch.float64), indexing="ij")
        dirs = camera_directions(u.reshape(-1), v.reshape(-1), intr.fl_x, intr.fl_y, intr.cx, intr.cy)
        origins, directions, _ = world_rays(torch.from_numpy(c2w), dirs)
        t_near = {o.id: intersect_aabb(origins, directions, torch.from_numpy(o.aabb))[0] for o in objects}
        everywhere = assign_regions(torch.from_numpy(ids.reshape(-1)), 1, t_near[1], t_near).reshape(intr.h, intr.w).numpy()
        np.testing.assert_array_equal(pixel_regions(ids, c2w, intr, target, objects), everywhere)
        rows, cols = box_window(target.aabb, c2w, intr)
        windowed += (rows.stop - rows.start) * (cols.stop - cols.start) < intr.h * intr.w
    positive = [(pixel_regions(np.ones((intr.h, intr.w), int), c2w, intr, target, objects) == POSITIVE).sum() for c2w in cameras]
    assert min(positive[:-3]) > 0 and positive[-3] > 0 and positive[-2] > 0 and positive[-1] == 0, positive
    assert windowed >= 10, windowed  # most cameras cast only part of the image


def test_se3_exp_against_the_matrix_exponential():
    rng = np.random.default_rng(1)
    twists = np.concatenate([rng.normal(size=(20, 6)), 1e-6 * rng.normal(size=(3, 6)), np.zeros((1, 6))])
    twists[:5, 3:] *= 2.5  # large rotations too
    ours = se3_exp(torch.from_numpy(twists)).numpy()
    for xi, mine in zip(twists, ours):
        generator = np.zeros((4, 4))
        generator[:3, :3] = hat(torch.from_numpy(xi[None, 3:]))[0].numpy()
        generator[:3, 3] = xi[:3]
        np.testing.assert_allclose(mine, scipy.linalg.expm(generator), atol=1e-12)


def slow_hash_encoding(table: np.ndarray, config: HashGridConfig, point: np.ndarray) -> tuple[np.ndarray, list]:
    """One point, one loop per level and corner, in float64: the textbook definition. Returns the
    features and, for the gradient, (level, index, weight) of every corner used."""
    features, uses = [], []
    for level, resolution in enumerate(config.resolutions()):
        scaled = point * resolution
        cell = np.minimum(np.floor(scaled), resolution - 1).astype(np.int64)
        frac = scaled - cell
        value = np.zeros(config.features_per_level)
        for corner in itertools.product((0, 1), repeat=3):
            c = cell + np.array(corner)
            if (resolution + 1) ** 3 <= config.table_size:
                index = c[0] + (resolution + 1) * (c[1] + (resolution + 1) * c[2])
            else:
                index = ((c[0] * 1) ^ (c[1] * 2654435761) ^ (c[2] * 805459861)) % config.table_size
            weight = np.prod([frac[a] if corner[a] else 1 - frac[a] for a in range(3)])
            value += weight * table[level, index]
            uses.append((level, index, weight))
        features.append(value)
    return np.concatenate(features), uses


def test_hash_encoding_against_a_slow_loop():
    config = HashGridConfig(levels=6, log2_table_size=10, features_per_level=2, base_resolution=4, finest_resolution=64)
    dense = [config.level_is_dense(r) for r in config.resolutions()]
    assert any(dense) and not all(dense), "the test needs dense and hashed levels"
    encoding = HashGridReference(config).double()
    with torch.no_grad():
        encoding.tables.uniform_(-1, 1)
    rng = np.random.default_rng(2)
    points = np.concatenate([rng.random((40, 3)),
                             np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.25, 0.5, 0.75], [1.0, 0.0, 0.5]]),
                             np.array([[k / 16, 3 / 16, 1.0] for k in range(17)])])  # on cell boundaries
    ours = encoding(torch.from_numpy(points))
    upstream = torch.from_numpy(rng.normal(size=ours.shape))
    (ours * upstream).sum().backward()
    table = encoding.tables.detach().numpy()
    expected_grad = np.zeros_like(table)
    for p, point in enumerate(points):
        value, uses = slow_hash_encoding(table, config, point)
        np.testing.assert_allclose(ours[p].detach().numpy(), value, rtol=1e-12, atol=1e-14)
        f = config.features_per_level
        for level, index, weight in uses:
            expected_grad[level, index] += weight * upstream[p, level * f:(level + 1) * f].numpy()
    np.testing.assert_allclose(encoding.tables.grad.numpy(), expected_grad, rtol=1e-10, atol=1e-12)



def test_overfit_a_tiny_object(cup_close: Path, tmp_path: Path):
    out = tmp_path / "run"
    result = run_stage("objnerf.train", f"data={cup_close}", "object=cup", f"out_dir={out}", "train.steps=150",
                       "eval.split=train", "train.threads=1", *SMALL_TRAIN)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iou"] > 0.9, metrics
    assert metrics["depth_mae_cm"] < 3.0, metrics  # sane; the cup's cavity needs far more steps than this
    assert metrics["steps"] == 150 and metrics["eval_split"] == "train" and metrics["n_eval_views"] == 8
    assert metrics["config"]["train.depth"] is True and metrics["object"] == "cup"
    from objnerf.train.field import fused_kernels_here
    from objnerf.train.mlp import fast_bfloat16_here

    fused = fused_kernels_here("auto")
    assert metrics["compute"] == {"device": "cpu", "kernels": "fused" if fused else "reference",
                                  "mlp_dtype": "bfloat16" if fused and fast_bfloat16_here() else "float32",
                                  "threads": 1, "torch": torch.__version__, "cpu": metrics["compute"]["cpu"]}
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert metrics["git_commit"].removesuffix("-dirty") == head
    for frame in range(8):
        depth = np.load(out / "renders" / f"{frame:04d}_depth.npy")
        opacity = np.load(out / "renders" / f"{frame:04d}_opacity.npy")
        assert depth.shape == opacity.shape == (48, 64) and depth.dtype == opacity.dtype == np.float32
        assert 0 <= opacity.min() and opacity.max() <= 1
    assert (out / "renders" / "0000_silhouette.png").exists() and (out / "config.yaml").exists()
    assert not (tmp_path / ".run.checkpoint.pt").exists()
    # the surface, in the world frame and in metres: its box is the cup's (below the table top,
    # which no view sees, the field may leave a little), its metrics sane
    from objnerf.dataset import load_dataset
    from objnerf.mesh import read_ply

    mesh = read_ply(out / "mesh.ply")
    tight = load_dataset(cup_close).object_named("cup").aabb_tight
    assert len(mesh.faces) == metrics["mesh_faces"] > 0
    assert np.abs(mesh.bounds() - tight)[:, :2].max() < 0.003 and np.abs(mesh.bounds() - tight).max() < 0.02, (mesh.bounds(), tight)
    assert metrics["chamfer_cm"] < 1.0 and 0 < metrics["fscore_1cm"] <= 1 and 0.5 < metrics["observed_fraction"] <= 1


def test_the_adaptive_batch_meets_its_sample_budget(cup_close: Path, tmp_path: Path):
    """``train.samples_per_step``: after the first steps, each step carries about the target
    number of samples, in a multiple of 256 rays (Instant-NGP's rule)."""
    from objnerf.train.trainer import BATCH_GRANULARITY, Trainer, prepare

    target = 20_000
    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}",
                            f"train.samples_per_step={target}", *SMALL_TRAIN])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    counts = []
    for _ in range(60):
        counts.append(trainer.train_step()[1])
        assert trainer.rays_per_step % BATCH_GRANULARITY == 0
    assert trainer.rays_per_step != cfg.train.rays_per_step  # it adapted
    late = np.array(counts[30:])
    assert abs(late.mean() / target - 1) < 0.2, late
    assert trainer.rays_seen > 0 and trainer.state()["rays_per_step"] == trainer.rays_per_step


def test_a_stratified_draw_keeps_the_papers_loss_in_expectation(cup_close: Path, tmp_path: Path):
    """``train.positive_fraction``: a batch holds that fraction of positive rays, and the
    importance weights give each region the share it has in the pool, exactly: sum over the
    batch of weight x [region] / batch size = the region's share of the pool."""
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}",
                            "train.positive_fraction=0.5", *SMALL_TRAIN])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    pick, weights = trainer.draw_rays(1000)
    positive = trainer.pool.positive[pick]
    share = trainer.pool.positive.double().mean().item()
    assert positive.sum().item() == 500 and 0 < share < 0.5
    assert math.isclose((weights * positive).sum().item() / 1000, share, rel_tol=1e-5)
    assert math.isclose((weights * ~positive).sum().item() / 1000, 1 - share, rel_tol=1e-5)
    uniform = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    assert Trainer(uniform, prepare(uniform), torch.device("cpu")).draw_rays(1000)[1] is None


def test_the_papers_unnormalised_depth_is_the_normalised_one_times_opacity(cup_close: Path, tmp_path: Path):
    from objnerf.train.evaluate import render_view
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(20):
        trainer.train_step()
    view = render_view(trainer.field, trainer.grid, torch.from_numpy(setup.train_frames[0].transform_matrix).float(),
                       setup.dataset.intrinsics, setup.step, setup.max_samples, cfg.train.early_stop_transmittance)
    seen = view.opacity > 0.05
    assert seen.sum() > 50
    np.testing.assert_allclose(view.depth_z_unnormalised[seen], (view.depth_z * view.opacity)[seen], rtol=1e-4, atol=1e-6)


class CountingRounds:
    """The fused extension, recording (marched, evaluated) samples of each early-termination
    pass in rounds (``density_in_rounds``)."""

    def __init__(self, extension):
        self.extension, self.calls = extension, []

    def __getattr__(self, name):
        return getattr(self.extension, name)

    def density_in_rounds(self, *args):
        result = self.extension.density_in_rounds(*args)
        self.calls.append((len(args[2]), int(result[3].sum())))
        return result


def test_a_view_renders_the_same_with_early_termination_in_rounds(cup_close: Path, tmp_path: Path):
    """Evaluation's renders in rounds (``render_view(in_rounds=True)``, what a trained field's
    evaluation uses), chunk by chunk as training decides (None), and in one pass: the same
    pixels, bit for bit, with the rounds evaluating fewer samples than were marched."""
    from objnerf.train import fused
    from objnerf.train.evaluate import render_view
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(60):
        trainer.train_step()
    assert trainer.field.rounds_here(torch.zeros(1)), "the fused kernels build here, with a fused density MLP"
    counting = CountingRounds(fused.extension())

    def render(in_rounds: bool | None):
        return render_view(trainer.field, trainer.grid, torch.from_numpy(setup.train_frames[0].transform_matrix).float(),
                           setup.dataset.intrinsics, setup.step, setup.max_samples, cfg.train.early_stop_transmittance,
                           chunk=512, in_rounds=in_rounds)

    one_pass = render(False)
    saved, fused.extension = fused.extension, lambda: counting
    try:
        views = [render(True), render(None)]
    finally:
        fused.extension = saved
    assert any(evaluated < marched for marched, evaluated in counting.calls), counting.calls
    for view in views:
        for name in ("colour", "opacity", "depth_z", "depth_z_unnormalised"):
            np.testing.assert_array_equal(getattr(view, name), getattr(one_pass, name), err_msg=name)


def test_a_view_renders_the_same_in_its_box_window_as_over_the_whole_image(cup_close: Path, tmp_path: Path):
    """Evaluation casts rays only in the pixels that can meet the field's box
    (``data.box_window``); every pixel of the view is what casting every pixel's ray gives, bit for
    bit, with the box in view, cut by the image's edges, around the camera and behind it."""
    from objnerf.train.evaluate import render_view
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(20):
        trainer.train_step()
    base = setup.train_frames[0].transform_matrix
    centre = trainer.field.aabb.mean(dim=0).double().numpy()
    half = (trainer.field.aabb[1] - trainer.field.aabb[0]).double().numpy() / 2

    def moved(sideways: float, up: float) -> np.ndarray:  # along the camera's own x and y axes
        c2w = base.copy()
        c2w[:3, 3] += sideways * base[:3, 0] + up * base[:3, 1]
        return c2w

    inside = base.copy()
    inside[:3, 3] = centre + 0.5 * half
    behind = base.copy()  # the camera looks along its -z axis: the box behind it
    behind[:3, 3] = centre - 4 * np.abs(half).max() * base[:3, 2]
    poses = {"in view": base, "cut by an edge": moved(0.12, 0.0), "cut by a corner": moved(-0.1, 0.08),
             "inside the box": inside, "behind the camera": behind}
    rendered_any = 0
    for name, c2w in poses.items():
        views = [render_view(trainer.field, trainer.grid, torch.from_numpy(c2w).float(), setup.dataset.intrinsics,
                             setup.step, setup.max_samples, cfg.train.early_stop_transmittance, chunk=512,
                             whole_image=whole) for whole in (True, False)]
        for field in ("colour", "opacity", "depth_z", "depth_z_unnormalised"):
            np.testing.assert_array_equal(getattr(views[1], field), getattr(views[0], field), err_msg=f"{name}: {field}")
        rendered_any += int((views[0].opacity > 0.01).any())
    assert rendered_any >= 3, "most of these views see the field"


def test_an_interrupted_run_resumes(cup_close: Path, tmp_path: Path):
    """Killed at step 60 (a checkpoint on disk), the rerun resumes and ends where an
    uninterrupted run ends: the same renders to float tolerance."""
    from objnerf.train.trainer import Trainer, fingerprint, prepare, save_checkpoint

    common = [f"data={cup_close}", "object=cup", "train.steps=100", "eval.max_views=1", *SMALL_TRAIN]
    # checkpoints on the way change nothing, and go into an output folder's parent not made yet
    straight = run_stage("objnerf.train", *common, "train.checkpoint_every=50", f"out_dir={tmp_path / 'new' / 'straight'}")
    assert straight.returncode == 0, straight.stderr[-3000:]
    out = tmp_path / "run"
    cfg = compose("train", [*common, f"out_dir={out}"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    for _ in range(60):
        trainer.train_step()
    save_checkpoint(tmp_path / ".run.checkpoint.pt", trainer, fingerprint(cfg, trainer.compute))  # as if killed at step 60
    result = run_stage("objnerf.train", *common, f"out_dir={out}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resuming from step 60" in result.stderr
    resumed, uninterrupted = (json.loads((d / "metrics.json").read_text()) for d in (out, tmp_path / "new" / "straight"))
    assert resumed["steps"] == uninterrupted["steps"] == 100
    assert not (tmp_path / ".run.checkpoint.pt").exists()
    for name in ("0008_opacity.npy", "0008_depth.npy"):  # the first test view
        a, b = np.load(out / "renders" / name), np.load(tmp_path / "new" / "straight" / "renders" / name)
        assert np.abs(a - b).max() < 1e-3, name
    assert resumed["iou"] > 0.5 and abs(resumed["iou"] - uninterrupted["iou"]) < 1e-3


def test_the_field_learning_rate_starts_boosted_and_joins_the_schedule(tiny_dataset: Path):
    """Each step's rate against the closed form lr * f^(k / K) * b^(1 - k / S) for k < S, where
    the field's Adam reads it (and the schedule alone from step S on)."""
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={tiny_dataset}", "object=cup", "out_dir=/nonexistent", "train.steps=20",
                            "train.rays_per_step=64", "train.lr=0.01", "train.lr_end_fraction=0.1",
                            "train.lr_start_factor=4", "train.lr_start_steps=8", *SMALL_TRAIN[1:]])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    rates = []
    for _ in range(12):
        trainer.train_step()
        rates.append(trainer.field_optimizer.lr)
    expected = [0.01 * 0.1 ** (k / 20) * 4.0 ** max(0.0, 1 - k / 8) for k in range(12)]
    np.testing.assert_allclose(rates, expected, rtol=1e-12)
    assert rates[0] == pytest.approx(0.04) and rates[8] == pytest.approx(0.01 * 0.1 ** 0.4)


def test_the_first_steps_march_coarser(tiny_dataset: Path):
    """With train.coarse_samples_per_diagonal=32 and train.medium_samples_per_diagonal=64 of 128,
    the first two steps march 4 times the step (a quarter of the samples on the cold grid, against
    the same seed marching every step fine), the next two twice, then the fine one; counts at or
    above samples_per_diagonal change nothing."""
    from objnerf.train.trainer import Trainer, prepare

    def trainer(coarse: str, medium: str) -> Trainer:
        cfg = compose("train", [f"data={tiny_dataset}", "object=cup", "out_dir=/nonexistent", "train.steps=20",
                                "train.rays_per_step=256", *SMALL_TRAIN[1:], "train.coarse_march_steps=2",
                                "train.medium_march_steps=4", f"train.coarse_samples_per_diagonal={coarse}",
                                f"train.medium_samples_per_diagonal={medium}"])
        return Trainer(cfg, prepare(cfg), torch.device("cpu"))

    coarse, fine = trainer("32", "64"), trainer("null", "null")
    diagonal = float(np.linalg.norm(coarse.setup.target.aabb[1] - coarse.setup.target.aabb[0]))
    assert coarse.march_step() == pytest.approx(diagonal / 32) and fine.march_step() == pytest.approx(diagonal / 128)
    (_, coarse_samples), (_, fine_samples) = coarse.train_step(), fine.train_step()
    assert 0.2 < coarse_samples / fine_samples < 0.3, (coarse_samples, fine_samples)
    steps = []
    for _ in range(4):
        coarse.train_step()
        steps.append(coarse.march_step() * 128 / diagonal)  # in fine steps, from step 2 on
    assert steps == pytest.approx([2, 2, 1, 1])
    assert trainer("null", "64").march_step() == pytest.approx(diagonal / 64)  # a null phase is skipped

    same, off = trainer("128", "256"), trainer("null", "null")
    assert [same.train_step() for _ in range(3)] == [off.train_step() for _ in range(3)]


BAD_TRAINING_INPUT = [("object=teapot", "object"), ("train.steps=0", "train.steps"),
                      ("train.n_views=99", "train.n_views"), ("eval.split=val", "eval.split"),
                      ("train.adam_betas=[0.9]", "train.adam_betas"),
                      ("train.occupancy_threshold=1", "train.occupancy_threshold"),
                      ("train.surface_colour_weight=-1", "train.surface_colour_weight"),
                      ("train.positive_opacity_weight=-1", "train.positive_opacity_weight"),
                      ("train.samples_per_step=0", "train.samples_per_step"),
                      ("train.positive_fraction=1.5", "train.positive_fraction"),
                      ("train.rays_per_step=300000", "train.rays_per_step"),
                      ("train.lr_start_factor=0.5", "train.lr_start_factor"),
                      ("train.lr_start_steps=-1", "train.lr_start_steps"),
                      ("train.coarse_samples_per_diagonal=0", "train.coarse_samples_per_diagonal"),
                      ("train.coarse_march_steps=-1", "train.coarse_march_steps"),
                      ("train.medium_samples_per_diagonal=0", "train.medium_samples_per_diagonal"),
                      ("train.medium_march_steps=-1", "train.medium_march_steps"),
                      ("eval.test_poses=noisy", "eval.test_poses")]


@pytest.mark.parametrize("override, key", BAD_TRAINING_INPUT)
def test_bad_training_input(tiny_dataset: Path, tmp_path: Path, override: str, key: str):
    """Each check in the stage's own function (a subprocess each would spend 5 s importing)."""
    from objnerf.train.__main__ import train_and_evaluate

    cfg = compose("train", [f"data={tiny_dataset}", "object=cup", f"out_dir={tmp_path / 'run'}", override])
    with pytest.raises(ObjnerfError) as raised:
        train_and_evaluate(cfg)
    assert raised.value.where == key, str(raised.value)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("override, key", [BAD_TRAINING_INPUT[0], BAD_TRAINING_INPUT[2], BAD_TRAINING_INPUT[-1]])
def test_bad_training_input_from_the_command_line(tiny_dataset: Path, tmp_path: Path, override: str, key: str):
    """As a user meets it: exit 2, one last line naming the key, no run folder."""
    result = run_stage("objnerf.train", f"data={tiny_dataset}", "object=cup", f"out_dir={tmp_path / 'run'}", override)
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1].startswith(f"error: {key}:"), result.stderr[-2000:]
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("features, random_points", [(2, 5000), (2, 3), (1, 700), (4, 700)])
def test_fused_encoding_matches_the_reference(features: int, random_points: int):
    """F = 2 runs the unrolled kernel, other F the generic one; 3 points is fewer than the
    kernel's prefetch distance."""
    from objnerf.train import fused

    assert fused.available(), "the fused extension must build here (make builds it at install time)"
    config = HashGridConfig(levels=8, log2_table_size=12, features_per_level=features, base_resolution=4, finest_resolution=256)
    dense = [config.level_is_dense(r) for r in config.resolutions()]
    assert any(dense) and not all(dense)
    reference = HashGridReference(config)
    fast = fused.HashGridFused(config)
    with torch.no_grad():
        reference.tables.uniform_(-1, 1)
        fast.tables.copy_(reference.tables)
    rng = np.random.default_rng(3)
    points = np.concatenate([rng.random((random_points, 3)), np.eye(3), np.ones((1, 3)), np.zeros((1, 3)),
                             np.array([[k / 64, (k % 7) / 8, 1.0] for k in range(65)])]).astype(np.float32)
    p_ref = torch.from_numpy(points).requires_grad_(True)
    p_fast = torch.from_numpy(points.copy()).requires_grad_(True)
    out_ref, out_fast = reference(p_ref), fast(p_fast)
    upstream = torch.from_numpy(rng.normal(size=out_ref.shape).astype(np.float32))
    (out_ref * upstream).sum().backward()
    (out_fast * upstream).sum().backward()

    def relative(a, b):
        return float(((a - b).norm() / b.norm()).detach())

    assert relative(out_fast, out_ref) <= 1e-5
    assert relative(fast.tables.grad, reference.tables.grad) <= 1e-5
    assert relative(p_fast.grad, p_ref.grad) <= 1e-5


@pytest.mark.parametrize("log2_table_size, random_points", [(12, 5000), (12, 3), (19, 2000)])
def test_vectorised_encoding_is_the_scalar_kernel_to_the_bit(log2_table_size: int, random_points: int):
    """The vector forward and backward (F = 2; with AVX-512 sixteen points in lanes, with AVX2
    only eight) give the scalar loops' results bit for bit: the same roundings in the same
    order. Points on cell boundaries, the box's faces and corners, -0.0, counts that are not
    multiples of 16 or 8 (the scalar tail), and
    the default 2^19 tables; the backward with and without the points' gradient. The tables'
    gradient is also checked against the plain PyTorch reference (the test above checks the
    points' gradient against it)."""
    from objnerf.train import fused

    assert fused.available(), "the fused extension must build here (make builds it at install time)"
    ext = fused.extension()
    features = fused.cpu_features().split()
    expected = "avx512" if "avx512f" in features else "avx2" if "avx2" in features else ""
    assert ext.vector_isa() == expected, "a build for this CPU holds the widest vector paths it has instructions for"
    config = HashGridConfig(levels=16 if log2_table_size == 19 else 8, log2_table_size=log2_table_size, features_per_level=2,
                            base_resolution=16 if log2_table_size == 19 else 4, finest_resolution=2048 if log2_table_size == 19 else 256)
    resolutions = config.resolutions()
    dense = [config.level_is_dense(r) for r in resolutions]
    assert any(dense) and not all(dense)
    reference = HashGridReference(config)
    with torch.no_grad():
        reference.tables.uniform_(-1, 1)
    rng = np.random.default_rng(4)
    points = np.concatenate([rng.random((random_points, 3)), np.eye(3), np.ones((1, 3)), np.zeros((1, 3)),
                             np.array([[k / 64, (k % 7) / 8, 1.0] for k in range(65)]),
                             np.array([[-0.0, 0.5, 1 - 1 / 4096]])]).astype(np.float32)
    points = torch.from_numpy(points)
    tables = reference.tables.detach().contiguous()
    vector = ext.forward(points, tables, resolutions, dense, vectorised=True)
    scalar = ext.forward(points, tables, resolutions, dense, vectorised=False)
    assert torch.equal(vector, scalar)
    upstream = torch.from_numpy(rng.normal(size=vector.shape).astype(np.float32))
    grad_vector = ext.backward(upstream, points, tables, resolutions, dense, False, vectorised=True)[0]
    grad_scalar = ext.backward(upstream, points, tables, resolutions, dense, False, vectorised=False)[0]
    assert torch.equal(grad_vector, grad_scalar)
    # with the points' gradient too (pose optimisation)
    both_vector = ext.backward(upstream, points, tables, resolutions, dense, True, vectorised=True)
    both_scalar = ext.backward(upstream, points, tables, resolutions, dense, True, vectorised=False)
    assert torch.equal(both_vector[0], grad_scalar) and torch.equal(both_vector[1], both_scalar[1])
    assert float(both_scalar[1].abs().max()) > 0
    (reference(points) * upstream).sum().backward()
    assert float((grad_vector - reference.tables.grad).norm() / reference.tables.grad.norm()) <= 1e-5


def _mlp_outputs_and_grads(mlp, blocks, upstream):
    """Output, input-block gradients and weight gradients of ``mlp(*blocks)``."""
    mlp.zero_grad()
    blocks = [b.detach().clone().requires_grad_(True) for b in blocks]
    out = mlp(*blocks)
    (out * upstream).sum().backward()
    return [out.detach()] + [b.grad for b in blocks] + [p.grad.clone() for p in mlp.parameters()]


def _assert_matches_float64_autograd(mlp, tolerance: float) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """``mlp`` (widths 31-64-64-3) on a 5000-row input given as two column blocks against
    autograd's float64 gradients of the concatenated input, each output and gradient within
    ``tolerance`` relative; returns the input, the upstream gradient and what ``mlp`` gave."""
    from objnerf.train.mlp import BiasFreeMLP

    wide = BiasFreeMLP([31, 64, 64, 3]).double()
    wide.load_state_dict(mlp.state_dict())
    x, upstream = torch.randn(5000, 31), torch.randn(5000, 3)
    got = _mlp_outputs_and_grads(mlp, [x[:, :15], x[:, 15:]], upstream)
    expected = _mlp_outputs_and_grads(wide, [x.double()], upstream.double())
    expected[1:2] = [expected[1][:, :15], expected[1][:, 15:]]
    assert all(g.dtype == torch.float32 for g in got) and len(got) == len(expected)
    for g, e in zip(got, expected):
        assert float((g.double() - e).norm() / e.norm()) <= tolerance
    return x, upstream, got


def test_mlp_explicit_backward_in_float64_against_autograd():
    """The MLP's hand-written backward (``objnerf/train/mlp.py``), run in float64 on an input
    given as two column blocks: autograd's float64 gradients of the concatenated input (up to
    the float32 weights and outputs)."""
    from objnerf.train.mlp import BiasFreeMLP

    torch.manual_seed(0)
    mlp = BiasFreeMLP([31, 64, 64, 3], torch.float64)
    x, upstream, got = _assert_matches_float64_autograd(mlp, 1e-6)
    # a block without grad gets none, and the others are unchanged
    view = x[:, 15:].clone()
    features = x[:, :15].clone().requires_grad_(True)
    (mlp(features, view) * upstream).sum().backward()
    assert view.grad is None and torch.allclose(features.grad, got[1])


@pytest.mark.parametrize("kernel", ["amx", "onednn"])
def test_mlp_in_bfloat16_against_a_float64_emulation(kernel: str):
    """Each bfloat16 MLP path against the same equations in float64 with the same values rounded
    to bfloat16: each layer's input and weights and each gradient flowing into a layer; on the
    oneDNN path also the output and the weights' gradients, which its products write in
    bfloat16 (the AMX kernel returns them in float32, so it is held 50 times closer). Against
    exact float64 the gradients differ by a few percent: pre-activations within bfloat16 rounding
    of zero flip their ReLU."""
    from objnerf.train import fused
    from objnerf.train.mlp import BiasFreeMLP, amx_mlp_here

    # a build for this CPU holds the kernel exactly when the CPU has the tiles (Linux grants them)
    assert amx_mlp_here() == (fused.available() and "amx_bf16" in fused.cpu_features().split())
    if kernel == "amx" and not amx_mlp_here():
        with pytest.raises(ValueError, match="AMX"):
            BiasFreeMLP([31, 64, 64, 3], torch.bfloat16, bfloat16_kernel="amx")
        return

    def bf16(t):
        return t.to(torch.bfloat16).double()

    stored = bf16 if kernel == "onednn" else (lambda t: t)  # how outputs and weight gradients come back
    torch.manual_seed(0)
    mlp = BiasFreeMLP([31, 64, 64, 3], torch.bfloat16, bfloat16_kernel=kernel)
    x, upstream = torch.randn(5000, 31), torch.randn(5000, 3)
    got = _mlp_outputs_and_grads(mlp, [x[:, :15], x[:, 15:]], upstream)

    weights = [bf16(m.weight.detach()) for m in mlp if isinstance(m, torch.nn.Linear)]
    hidden = [bf16(x)]
    for w in weights[:-1]:
        hidden.append(bf16(torch.relu(hidden[-1] @ w.T)))
    out = stored(hidden[-1] @ weights[-1].T)
    grad, grad_weights = bf16(upstream), [None] * 3
    for layer in (2, 1, 0):
        grad_weights[layer] = stored(grad.T @ hidden[layer])
        grad = grad @ weights[layer]
        if layer:
            grad = bf16(grad) * (hidden[layer] > 0)
    grad = stored(grad)
    tolerance = 1e-3 if kernel == "onednn" else 2e-5
    for g, e in zip(got, [out, grad[:, :15], grad[:, 15:]] + grad_weights):
        assert float((g.double() - e).norm() / e.norm()) <= tolerance


CPU_FEATURES_OF_FLOAT32_KERNEL = {"avx512": ("avx512f",), "avx2": ("avx2", "fma")}


@pytest.mark.parametrize("kernel", ["avx512", "avx2"])
def test_the_float32_mlp_kernel_against_float64(kernel: str):
    """Each fused float32 kernel (``csrc/mlp_f32.cpp``, AVX-512 or AVX2; the fused MLP where the
    CPU has no AMX) against autograd in float64: outputs and gradients within 1e-5 relative,
    through ``BiasFreeMLP`` on an input given as two column blocks and straight through the
    extension on widths that are not multiples of 16, a single row and row counts past a block of
    64; a NaN stays in its row. A kernel is built exactly where the CPU has its instructions (a
    clear error elsewhere), the fused field picks the fastest built, and where both are built they
    give the same bits."""
    from objnerf.train import fused
    from objnerf.train.field import ObjectField
    from objnerf.train.mlp import FUSED_FLOAT32_KERNELS, BiasFreeMLP, amx_mlp_here, float32_kernels_here

    assert fused.available(), "the fused extension must build here (make builds it at install time)"
    features = fused.cpu_features().split()
    expected = tuple(k for k in FUSED_FLOAT32_KERNELS if all(f in features for f in CPU_FEATURES_OF_FLOAT32_KERNEL[k]))
    assert float32_kernels_here() == expected, "a build for this CPU holds exactly the kernels it has instructions for"
    if kernel not in float32_kernels_here():
        with pytest.raises(ValueError, match="not built here"):
            BiasFreeMLP([31, 64, 64, 3], float32_kernel=kernel)
        with pytest.raises(RuntimeError, match="not built here"):
            fused.extension().mlp_forward_f32(torch.zeros(3, 4), [torch.zeros(4, 4)], kernel)
        return
    field = ObjectField(torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), HashGridConfig(levels=2, log2_table_size=8), kernels="fused")
    assert field.density_net.fused_kernel(torch.zeros(1, 4)) == ("amx" if amx_mlp_here() else float32_kernels_here()[0])
    ext = fused.extension()
    torch.manual_seed(0)
    _assert_matches_float64_autograd(BiasFreeMLP([31, 64, 64, 3], float32_kernel=kernel), 1e-5)
    for widths, rows in [([5, 16, 7], 65), ([32, 64, 16], 1), ([17, 33, 64, 1], 300), ([64, 64], 128), ([31, 48, 3], 77)]:
        weights = [torch.randn(o, i) / i ** 0.5 for i, o in zip(widths[:-1], widths[1:])]
        x, upstream = torch.randn(rows, widths[0]), torch.randn(rows, widths[-1])
        leaf = x.double().requires_grad_(True)
        exact = [w.double().requires_grad_(True) for w in weights]
        h = leaf
        for w in exact[:-1]:
            h = torch.relu(h @ w.T)
        out = h @ exact[-1].T
        out.backward(upstream.double())
        grad_x, *grad_weights = ext.mlp_backward_f32(x, weights, upstream, True, kernel)
        without_x = ext.mlp_backward_f32(x, weights, upstream, False, kernel)
        assert without_x[0] is None and all(torch.equal(a, b) for a, b in zip(without_x[1:], grad_weights))
        got = [ext.mlp_forward_f32(x, weights, kernel), grad_x, *grad_weights]
        # the forward that keeps its hidden layers, and the backward that reads them: the same bits
        kept_out, *kept = ext.mlp_forward_f32_keeping(x, weights, kernel)
        assert len(kept) == len(weights) - 1 and all(len(h) == -(-rows // 8) * 8 for h in kept)
        h = x.double()
        for w, hidden in zip(weights[:-1], kept):  # each a layer's ReLU output, zero-padded
            h = torch.relu(h @ w.double().T)
            assert torch.allclose(hidden[:rows, :w.shape[0]].double(), h, atol=1e-5) and not hidden[rows:].any()
            assert not hidden[:, w.shape[0]:].any()
        from_kept = ext.mlp_backward_f32(x, weights, upstream, True, kernel, kept)
        assert torch.equal(kept_out, got[0]) and all(torch.equal(a, b) for a, b in zip(from_kept, got[1:])), (widths, rows)
        # the input's gradient in its first columns only (the colour MLP's features, not its view
        # directions): those columns' bits, and the same weight gradients
        for columns in sorted({1, (widths[0] + 1) // 2, 16 if widths[0] > 16 else widths[0]}):
            for hidden in ([], kept):
                part = ext.mlp_backward_f32(x, weights, upstream, True, kernel, hidden, columns)
                assert part[0].shape == (rows, columns) and torch.equal(part[0], grad_x[:, :columns]), (widths, columns)
                assert all(torch.equal(a, b) for a, b in zip(part[1:], grad_weights)), (widths, columns)
        for g, e in zip(got, [out.detach(), leaf.grad] + [w.grad for w in exact]):
            assert g.dtype == torch.float32 and g.shape == e.shape
            assert float((g.double() - e).norm() / e.norm()) <= 1e-5, (widths, rows)
        for other in float32_kernels_here():  # the same sums in the same order: the same bits
            again = [ext.mlp_forward_f32(x, weights, other), *ext.mlp_backward_f32(x, weights, upstream, True, other)]
            assert all(torch.equal(a, b) for a, b in zip(again, got)), (kernel, other, widths, rows)
    x = torch.randn(200, 32)
    x[130, 5] = float("nan")
    out = ext.mlp_forward_f32(x, [torch.randn(64, 32) / 6, torch.randn(16, 64) / 8], kernel)
    assert out[130].isnan().all() and not out[torch.arange(200) != 130].isnan().any()
    with pytest.raises(RuntimeError, match="widths must be 1 to 64"):
        ext.mlp_forward_f32(torch.zeros(3, 65), [torch.zeros(4, 65)], kernel)
    with pytest.raises(RuntimeError, match="takes 5 inputs"):
        ext.mlp_forward_f32(torch.zeros(3, 4), [torch.zeros(4, 5)], kernel)
    weights = [torch.randn(64, 32), torch.randn(16, 64)]
    _, kept = ext.mlp_forward_f32_keeping(torch.zeros(9, 32), weights, kernel)
    with pytest.raises(RuntimeError, match="forward_f32_keeping's for this x"):  # kept from 9 rows, not 20
        ext.mlp_backward_f32(torch.zeros(20, 32), weights, torch.zeros(20, 16), True, kernel, [kept])
    for columns in (0, 33):
        with pytest.raises(RuntimeError, match="input_grad_columns must be -1"):
            ext.mlp_backward_f32(torch.zeros(9, 32), weights, torch.zeros(9, 16), True, kernel, [], columns)


def test_the_amx_mlp_on_odd_shapes_and_row_counts():
    """The AMX kernel pads widths to 16 and rows to blocks of 128 itself: widths that are not
    multiples of 16, a single row, a row count one past a block, and the input's gradient left
    out, against a float64 emulation (as above)."""
    from objnerf.train import fused
    from objnerf.train.mlp import amx_mlp_here

    if not amx_mlp_here():
        with pytest.raises(RuntimeError, match="AMX"):
            fused.extension().mlp_forward(torch.zeros(1, 4), [torch.zeros(4, 4, dtype=torch.bfloat16)])
        return
    ext = fused.extension()

    def bf16(t):
        return t.to(torch.bfloat16).double()

    torch.manual_seed(1)
    for widths, rows in [([5, 16, 7], 129), ([32, 64, 16], 1), ([17, 33, 64, 1], 300), ([64, 64], 128)]:
        weights = [torch.randn(o, i) / i ** 0.5 for i, o in zip(widths[:-1], widths[1:])]
        x, upstream = torch.randn(rows, widths[0]), torch.randn(rows, widths[-1])
        w = [bf16(m) for m in weights]
        hidden = [bf16(x)]
        for m in w[:-1]:
            hidden.append(bf16(torch.relu(hidden[-1] @ m.T)))
        grad, grad_weights = bf16(upstream), [None] * len(w)
        for layer in reversed(range(len(w))):
            grad_weights[layer] = grad.T @ hidden[layer]
            grad = grad @ w[layer]
            if layer:
                grad = bf16(grad) * (hidden[layer] > 0)
        bf = [m.to(torch.bfloat16) for m in weights]
        out = ext.mlp_forward(x, bf)
        grad_x, *got_weights = ext.mlp_backward(x, bf, upstream, True)
        without_x = ext.mlp_backward(x, bf, upstream, False)
        assert without_x[0] is None and all(torch.equal(a, b) for a, b in zip(without_x[1:], got_weights))
        for g, e in zip([out, grad_x, *got_weights], [hidden[-1] @ w[-1].T, grad, *grad_weights]):
            assert g.dtype == torch.float32 and g.shape == e.shape
            assert float((g.double() - e).norm() / e.norm()) <= 2e-5, (widths, rows)
    # a NaN carries through the ReLU to its row's output, as in torch, and touches no other row
    x = torch.randn(200, 32)
    x[130, 5] = float("nan")
    weights = [(torch.randn(64, 32) / 6).to(torch.bfloat16), (torch.randn(16, 64) / 8).to(torch.bfloat16)]
    out = ext.mlp_forward(x, weights)
    assert out[130].isnan().all() and not out[torch.arange(200) != 130].isnan().any()
    with pytest.raises(RuntimeError, match="widths must be 1 to 64"):
        ext.mlp_forward(torch.zeros(3, 65), [torch.zeros(4, 65, dtype=torch.bfloat16)])
    with pytest.raises(RuntimeError, match="takes 5 inputs"):
        ext.mlp_forward(torch.zeros(3, 4), [torch.zeros(4, 5, dtype=torch.bfloat16)])


def test_reusing_the_density_pass_changes_nothing():
    """The training pass takes the kept samples' encoding and density-MLP activations from the
    no-grad early-termination pass (fused path): outputs and every gradient must be those of
    computing them again."""
    from objnerf.train.field import ObjectField

    torch.manual_seed(0)
    config = HashGridConfig(levels=6, log2_table_size=14, base_resolution=4, finest_resolution=200)
    field = ObjectField(torch.tensor([[-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]]), config, kernels="fused")
    with torch.no_grad():
        field.encoding.tables.uniform_(-1, 1)
    positions = (torch.rand(3000, 3) * 0.2 + torch.tensor([-0.1, -0.1, 0.0])).requires_grad_(True)
    directions = torch.nn.functional.normalize(torch.randn(3000, 3), dim=-1)
    upstream = torch.randn(3000, 4)

    def outputs_and_grads(reuse):
        field.zero_grad()
        positions.grad = None
        sigma, rgb = field(positions, directions, reuse=reuse)
        (torch.cat([sigma[:, None], rgb], dim=1) * upstream).sum().backward()
        return [sigma.detach(), rgb.detach(), positions.grad.clone()] + [p.grad.clone() for p in field.parameters()]

    # the first pass of a process sometimes rounds exp differently on one thread (seen on the
    # float32 path too, after other tests ran): compare passes after it
    outputs_and_grads(None)
    fresh = outputs_and_grads(None)
    sigma, density_pass = field.density_pass(positions.detach())
    assert torch.equal(sigma, fresh[0])
    reused = outputs_and_grads(density_pass.subset(torch.ones(3000, dtype=torch.bool)))
    for a, b in zip(fresh, reused):
        assert torch.equal(a, b)
    keep = torch.arange(3000) % 3 == 0
    kept = density_pass.subset(keep)
    assert torch.equal(kept.encoding.features, density_pass.encoding.features[keep])
    with pytest.raises(ValueError, match="do not match"):
        field(positions, directions, reuse=kept)


def test_early_termination_in_rounds_keeps_what_the_one_pass_keeps():
    """``render.terminate_early_in_rounds`` (the density pass a ray at a time in rounds, in C++)
    against the one pass over every marched sample: the same kept samples, encodings and density
    outputs, bit for bit, while evaluating fewer samples; on rays short enough that nothing is
    dropped, the samples come back as they were."""
    from objnerf.train import fused, render
    from objnerf.train.field import ObjectField

    torch.manual_seed(0)
    config = HashGridConfig(levels=6, log2_table_size=14, base_resolution=4, finest_resolution=200)
    field = ObjectField(torch.tensor([[-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]]), config, kernels="fused")
    if not field.rounds_here(torch.zeros(1)):  # no fused MLP here (neither AMX nor AVX-512 nor AVX2): the one pass is the only path
        assert field.density_net.fused_kernel(torch.zeros(1)) is None
        return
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
    samples = render.RaySamples(ray_indices, t_starts.float(), t_starts.float() + 0.2, n_rays)

    counting = CountingRounds(fused.extension())

    for min_transmittance, some_dropped in ((1e-2, True), (1e-30, False)):
        kept, density_pass = render.terminate_early(field, samples, origins, directions, min_transmittance)
        saved, fused.extension = fused.extension, lambda: counting
        try:
            in_rounds, rounds_pass = render.terminate_early(field, samples, origins, directions, min_transmittance,
                                                            in_rounds=True)
        finally:
            fused.extension = saved
        assert torch.equal(in_rounds.ray_indices, kept.ray_indices) and torch.equal(in_rounds.t_starts, kept.t_starts)
        assert torch.equal(rounds_pass.encoding.features, density_pass.encoding.features)
        assert torch.equal(rounds_pass.density_net.output, density_pass.density_net.output)
        assert (len(kept.ray_indices) < len(ray_indices)) == some_dropped, (len(kept.ray_indices), len(ray_indices))
        if some_dropped:
            assert len(kept.ray_indices) <= counting.calls[-1][1] < len(ray_indices)
        else:
            assert in_rounds is samples


def test_fused_and_reference_kernels_train_to_the_same_metrics(cup_close: Path, tmp_path: Path):
    """The same seeded run on the fused kernels and on plain PyTorch: the encodings agree to
    float rounding and the marchers exactly, so the metrics agree closely (not bit for bit:
    rounding differences grow over the steps)."""
    from objnerf.train.evaluate import evaluate_run
    from objnerf.train.trainer import Trainer, prepare

    metrics = {}
    for kernels in ("fused", "reference"):
        cfg = compose("train", [f"data={cup_close}", "object=cup", "out_dir=/nonexistent", "train.steps=120",
                                "eval.split=train", "eval.previews=0", f"train.kernels={kernels}", *SMALL_TRAIN])
        trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
        assert trainer.field.fused == (kernels == "fused")
        for _ in range(cfg.train.steps):
            trainer.train_step()
        metrics[kernels] = evaluate_run(cfg, trainer, tmp_path / kernels)
    fused_run, reference_run = metrics["fused"], metrics["reference"]
    assert fused_run["iou"] > 0.8, fused_run
    assert abs(fused_run["iou"] - reference_run["iou"]) < 0.005, metrics
    assert abs(fused_run["depth_mae_cm"] - reference_run["depth_mae_cm"]) < 0.05, metrics


def test_the_tables_stepped_in_the_backward_train_the_field_the_optimiser_would(cup_close: Path):
    """The trainer hands the tables' Adam step to the fused backward (``fused.TableStepInBackward``,
    ``optim.Adam.hand_over``): 30 steps from one seed with it and with the optimiser stepping the
    tables end with the same field, bit for bit where torch runs its AVX2 Adam kernel (which
    ``csrc/adam.h`` rounds as) and to float rounding elsewhere, and the same step counts."""
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", "out_dir=/nonexistent", "train.steps=30", *SMALL_TRAIN])
    fields, counts = [], []
    for hand_over in (True, False):
        trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
        assert trainer.field.fused and trainer.field.encoding.table_step is not None, "the trainer hands the step over"
        if not hand_over:
            trainer.field.encoding.table_step = None
        for _ in range(30):
            trainer.train_step()
        assert (trainer.field.encoding.tables.grad is None) == hand_over
        fields.append(trainer.field.state_dict())
        counts.append([float(s["step"]) for s in trainer.field_optimizer.state.values()])
    assert counts[0] == counts[1] == [30.0] * len(counts[0])
    same_bits = torch.backends.cpu.get_cpu_capability() == "AVX2"
    for name, value in fields[0].items():
        if same_bits:
            assert torch.equal(value, fields[1][name]), name
        assert float((value - fields[1][name]).norm()) <= 1e-4 * float(fields[1][name].norm()), name


def test_required_fused_kernels_that_cannot_build_are_a_one_line_error(tiny_dataset: Path, tmp_path: Path):
    env = dict(os.environ, CXX=str(tmp_path / "no-such-compiler"), OBJNERF_BUILD_DIR=str(tmp_path / "builds"))
    result = subprocess.run([sys.executable, "-m", "objnerf.train", f"data={tiny_dataset}", "object=cup",
                             f"out_dir={tmp_path / 'run'}", "train.kernels=fused"], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 2, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith("error: train.kernels: fused was asked for"), result.stderr[-3000:]
    assert "Traceback" not in result.stderr and not (tmp_path / "run").exists()


def test_the_kernels_build_with_the_ninja_the_environment_pins(tmp_path: Path):
    """torch's build runs the first ``ninja`` on ``PATH``; a system ninja of another version
    (this machine's /usr/bin has 1.11) discards the other's build log and rebuilds every kernel,
    so the build puts the environment's own first: the one ``environment.lock`` pins, whatever
    ``PATH`` the process was started with (``make`` runs the environment's Python without it)."""
    import re
    import shutil

    from objnerf.train import fused

    environment_bin = tmp_path / "env-bin"
    environment_bin.mkdir()
    assert fused.path_with_environment_ninja_first(f"/usr/bin{os.pathsep}{environment_bin}", environment_bin) == (
        f"/usr/bin{os.pathsep}{environment_bin}")  # no ninja there: unchanged
    (environment_bin / "ninja").write_text("")
    assert fused.path_with_environment_ninja_first(f"/usr/bin{os.pathsep}{environment_bin}", environment_bin) == (
        f"{environment_bin}{os.pathsep}/usr/bin")
    pinned = re.search(r"^ninja==(\S+)$", (REPO / "environment.lock").read_text(), re.MULTILINE).group(1)
    before = os.environ["PATH"]
    try:
        os.environ["PATH"] = os.defpath  # as make starts it: the environment's folder not on it
        with fused.environment_ninja_first():
            ninja = shutil.which("ninja")
            version = subprocess.run([ninja, "--version"], capture_output=True, text=True, timeout=60).stdout
        assert os.environ["PATH"] == os.defpath
    finally:
        os.environ["PATH"] = before
    assert Path(ninja).parent == Path(sys.executable).parent and version.startswith(pinned), (ninja, version, pinned)


def test_subnormals_are_flushed_in_every_thread():
    """torch.set_flush_denormal flags the calling thread only; ours flags every OpenMP thread, so
    a parallel product that makes subnormals gives exact zeros in every element (checked on the
    bits: a thread that flushes also reads subnormals as zero, so float comparisons would not
    tell)."""
    from objnerf.train import fused

    ext = fused.extension()
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        ext.flush_subnormals_everywhere(False)
        torch.set_flush_denormal(True)
        assert ext.flush_subnormals_everywhere(False) == [True, False]  # the main thread only
        tiny = torch.full((1 << 20,), 3e-39)  # parallel ops split it between the two threads

        def subnormal_bits(values: torch.Tensor) -> int:
            bits = values.view(torch.int32) & 0x7FFFFFFF
            return int(((bits > 0) & (bits < 0x00800000)).sum())

        torch.set_flush_denormal(False)
        assert subnormal_bits(tiny * 0.5) == 1 << 20  # nothing flushed anywhere
        assert fused.flush_subnormals_in_every_thread() == [False, False]
        assert subnormal_bits(tiny * 0.5) == 0
        assert ext.flush_subnormals_everywhere(True) == [True, True]
    finally:
        ext.flush_subnormals_everywhere(False)
        torch.set_num_threads(threads)


def test_the_fused_marcher_checks_its_inputs():
    from objnerf.train import fused

    ext = fused.extension()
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


@pytest.mark.slow
def test_the_bench_runs_and_writes_the_contract_json(tmp_path: Path, monkeypatch):
    """The bench as a user runs it (quick: no time-to-quality). What it measures is not checked
    here: speed belongs in the bench's output, not in a test."""
    monkeypatch.setenv("OBJNERF_BENCH_DATA", str(tmp_path / "data"))
    out = tmp_path / "bench.json"
    result = run_stage("objnerf.bench", f"out={out}", "quick=true")
    assert result.returncode == 0, result.stderr[-3000:]
    bench = json.loads(out.read_text())
    for key in ("encoding_points_per_s", "train_samples_per_s", "train_rays_per_s", "grid_update_s", "surface_metrics_s"):
        assert set(bench[key]) == {"default", "reference"} and all(v > 0 for v in bench[key].values()), key
    if bench["mesh_faces"]:  # the two distances score the 40-step field's mesh alike
        assert bench["surface_chamfer_cm"]["default"] == pytest.approx(bench["surface_chamfer_cm"]["reference"], rel=1e-6)
    assert set(bench["adam_step_s"]) == {"default", "every_entry"} and all(v > 0 for v in bench["adam_step_s"].values())
    assert bench["time_to_quality_s"] is None and "cores" in bench["machine"]
    assert provenance.cpu_identity() in bench["machine"]
    assert "| train_samples_per_s |" in result.stdout
    from objnerf.train.field import fused_kernels_here
    from objnerf.train.mlp import fast_bfloat16_here

    speedup = bench["mlp_bfloat16_speedup"]  # null where the MLPs run in float32 anyway
    assert (speedup is None) == (not (fused_kernels_here("auto") and fast_bfloat16_here()))
    assert speedup is None or speedup > 0
    _check_the_spread_of_bench_runs(bench, tmp_path)


SAPPHIRE_RAPIDS_CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8480+
stepping\t: 8
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw amx_bf16 amx_tile amx_int8

processor\t: 1
model name\t: another
"""


def test_the_bench_names_the_cpu_by_generation_and_the_kernels_vector_features():
    """"AMD EPYC" alone names Zen 2 and Zen 3 alike (both ran the bench), so the bench's
    ``machine`` gives family, model and stepping, and which vector paths the kernels can take."""
    assert provenance.describe_cpu(SAPPHIRE_RAPIDS_CPUINFO) == (
        "Intel(R) Xeon(R) Platinum 8480+ (family 6 model 143 stepping 8; avx2 fma avx512f amx_bf16)")
    zen2 = SAPPHIRE_RAPIDS_CPUINFO.replace("flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw amx_bf16 amx_tile amx_int8",
                                           "flags\t\t: fpu avx avx2 fma").replace("cpu family\t: 6", "cpu family\t: 23")
    assert provenance.describe_cpu(zen2).endswith("(family 23 model 143 stepping 8; avx2 fma, no avx512f amx_bf16)")
    assert provenance.describe_cpu("flags: sse2\n") == "(no avx2 fma avx512f amx_bf16)"
    assert provenance.describe_cpu("") == ""
    here = Path("/proc/cpuinfo").read_text()
    flags = set(next(line for line in here.splitlines() if line.startswith("flags")).split(":", 1)[1].split())
    assert ("no avx512f" in provenance.cpu_identity()) == ("avx512f" not in flags)
    assert "family" in provenance.cpu_identity()


def _check_the_spread_of_bench_runs(bench: dict, tmp_path: Path) -> None:
    """``python -m objnerf.bench_spread`` on this real result and two copies of it with other
    schedules: the medians, minima and maxima, the targets judged on full runs only, and runs
    from another machine refused."""
    from objnerf import bench_spread

    seconds = bench["paper_schedule_s"]
    runs = [bench, {**bench, "paper_schedule_s": 3 * seconds}, {**bench, "paper_schedule_s": 2 * seconds}]
    paths = [tmp_path / f"run{i}.json" for i in range(3)]
    for path, run in zip(paths, runs):
        path.write_text(json.dumps(run))
    result = run_stage("objnerf.bench_spread", *map(str, paths))
    assert result.returncode == 0, result.stderr
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in result.stdout.splitlines() if line.startswith("| ")}
    assert rows["paper_schedule_s"] == [f"{2 * seconds:.1f}", f"{seconds:.1f}", f"{3 * seconds:.1f}", "<= 120.0", ""]
    assert rows["peak_rss_mb"][:3] == [f"{bench['peak_rss_mb']:,.0f}"] * 3
    assert rows["time_to_quality_s"][0] == "null in 3 of 3 runs (not reached)"
    assert bench["machine"] in result.stdout

    full = [{**run, "paper_schedule": {**run["paper_schedule"], "steps": 2000}, "paper_schedule_s": s}
            for run, s in zip(runs, (100.0, 130.0, 110.0))]
    judged = {line.split("|")[1].strip(): line.split("|")[-2].strip() for line in bench_spread.table(full, 2000).splitlines()
              if line.startswith("| ")}
    assert judged["paper_schedule_s"] == "yes" and judged["time_to_quality_s"] == "no"  # median 110 s; never reached
    assert judged["peak_rss_mb"] == ("yes" if bench["peak_rss_mb"] <= 2000 else "no")
    assert judged["train_samples_per_s, reference"] == ""  # no target
    paths[1].write_text(json.dumps({**bench, "machine": "another machine"}))
    refused = run_stage("objnerf.bench_spread", *map(str, paths))
    assert refused.returncode != 0 and "differ in their machine" in refused.stderr


def test_the_mask_robust_mode_never_reads_the_true_masks(cup_close: Path, tmp_path: Path):
    """Two datasets that differ only in their true instance maps (one of them blank) train to
    bit-identical fields in the mask-robust mode, for either method: what it ignores comes from
    the field and the given masks alone."""
    from objnerf import io
    from objnerf.dataset import dataset_to_json, load_dataset
    from objnerf.train.trainer import Trainer, prepare

    dataset = load_dataset(cup_close)
    blank = tmp_path / "blank_ids.png"
    io.write_instances(blank, np.zeros((dataset.intrinsics.h, dataset.intrinsics.w), np.uint16))
    for frame in dataset.frames:
        frame.gt_instance_path = blank
    altered = tmp_path / "altered"
    altered.mkdir()
    io.write_json(altered / "transforms.json", dataset_to_json(dataset, altered))
    for method in ("agreement", "trimmed"):
        fields = []
        for data in (cup_close, altered):
            cfg = compose("train", [f"data={data}", "object=cup", "out_dir=/nonexistent", "train.steps=30",
                                    "train.robust_masks=true", f"train.robust.method={method}",
                                    "train.robust.warmup_fraction=0.3", *SMALL_TRAIN])
            trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
            for _ in range(30):
                trainer.train_step()
            fields.append(trainer.field.state_dict())
        for name, value in fields[0].items():
            assert torch.equal(value, fields[1][name]), (method, name)


def test_the_mask_robust_mode_ignores_the_rays_the_field_disputes(cup_close: Path):
    """After the warm-up, the loss of a batch equals the loss over the rays the rule keeps:
    recomputed by hand from the same render (closed form: ignored rays weigh 0)."""
    from objnerf.train import losses
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", "out_dir=/nonexistent", "train.steps=40",
                            "train.robust_masks=true", "train.robust.warmup_fraction=0.5", *SMALL_TRAIN])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    assert not trainer.robust_now()
    for _ in range(20):
        trainer.train_step()
    assert trainer.robust_now()
    seen = {}
    original = losses.total_loss

    def spy(out, positive, pixel, background, distance, weights, batch_size, ray_weights=None, robust=None):
        seen.update(out=out, positive=positive, pixel=pixel, background=background, distance=distance)
        return original(out, positive, pixel, background, distance, weights, batch_size, ray_weights, robust)

    losses.total_loss = spy
    try:
        loss, _ = trainer.optimise()
    finally:
        losses.total_loss = original
    out, positive = seen["out"], seen["positive"]
    plain = original(out, positive, seen["pixel"], seen["background"], seen["distance"], cfg.train, batch_size=1024)
    keep = ~torch.where(positive, out.opacity < cfg.train.robust.empty_opacity, out.opacity > cfg.train.robust.solid_opacity)
    assert 0 < int(keep.sum()) <= len(keep)
    target = torch.where(positive[:, None], seen["pixel"], seen["background"])
    per_ray = losses.photometric_error(out.colour, target) + cfg.train.surface_colour_weight * \
        losses.surface_colour_error(out.surface_colour, seen["pixel"], positive) + \
        cfg.train.positive_opacity_weight * losses.positive_opacity_error(out.opacity, positive)
    supervised = losses.depth_supervised(positive, seen["distance"], out.final_transmittance, cfg.train.depth_max_transmittance)
    per_ray = per_ray + cfg.train.depth_weight * losses.depth_error(out.depth, seen["distance"], supervised)
    assert loss == pytest.approx(float((per_ray * keep).sum().detach()) / 1024, rel=1e-5)
    assert float(plain.detach()) >= loss - 1e-9
