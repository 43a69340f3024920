"""Volume rendering over packed samples (``objnerf/train/volrend.py``): transmittance, weights
and the fused compositing against float64 references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from objnerf.train.volrend import RaySamples, composite, composite_reference, compositing_weights, exclusive_sum_by_ray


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
    from objnerf import kernels

    assert kernels.available(), "the fused extension must build here (make builds it at install time)"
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
    # the surface colour sum (w_i / O) c_i of a nearly empty ray (O ~ 1e-8), and its gradient into
    # the ray's colours, are rounding in any float32 (O is 1 - exp(-tau) rounded; how depends on
    # the CPU's exp): against the plain path they are compared on rays with O >= 1e-4, against
    # float64 below on every ray
    solid = expected[1] >= 1e-4
    keep = {"surface": solid, "colour gradient": solid[samples64.ray_indices]}
    for name, g, e, p in zip(names, got, expected, plain32):
        assert g.dtype == torch.float32
        g32, p32 = (g[keep[name]], p[keep[name]]) if name in keep else (g, p)
        assert relative_error(g32, p32.double()) < 1e-5, name
        # and each value, to 1e-5 of the tensor's largest
        assert torch.allclose(g32, p32, rtol=1e-4, atol=1e-5 * float(p32.abs().max())), name
        # against float64, as close as float32 arithmetic allows: the surface colour of a ray of
        # opacity 1e-8 is 1 - exp(-tau) rounded, in both (3e-4 relative over the batch)
        assert relative_error(g, e) <= 1.1 * relative_error(p, e) + 1e-7, name
    empty = samples32.ray_indices.bincount(minlength=samples32.n_rays) == 0
    assert bool(empty.any()) and torch.equal(got[3][empty], torch.ones(int(empty.sum())))  # nothing in the way


def test_fused_compositing_checks_its_inputs():
    from objnerf import kernels

    ext = kernels.extension()
    sigmas, colours, t = torch.ones(3), torch.ones(3, 3), torch.ones(3)
    ext.composite_forward(sigmas, colours, t, t, torch.tensor([0, 0, 2]), 3)
    with pytest.raises(RuntimeError, match="non-decreasing"):
        ext.composite_forward(sigmas, colours, t, t, torch.tensor([0, 2, 1]), 3)
    with pytest.raises(RuntimeError, match="out of range"):
        ext.composite_forward(sigmas, colours, t, t, torch.tensor([0, 1, 3]), 3)
    with pytest.raises(RuntimeError, match="S x 3"):
        ext.composite_forward(sigmas, torch.ones(3, 2), t, t, torch.tensor([0, 1, 2]), 3)
