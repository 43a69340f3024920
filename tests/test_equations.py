"""The paper's equations as functions (``objnerf/train/engine/losses.py``, ``objnerf/evaluation/image.py``), the
occupancy grid's update rule, and the point-to-triangle distance, each against values worked out
by hand or by a slow independent computation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from objnerf.evaluation import image as metrics
from objnerf.evaluation.run import RenderedView, pooled_metrics, score_view
from objnerf.mesh import point_triangle_distance
from objnerf.train.engine import losses
from objnerf.train.renderer import RenderedRays
from objnerf.train.sampling.occupancy import OccupancyGrid


def rendered(colour, surface_colour, opacity, depth, final_transmittance) -> RenderedRays:
    as_tensor = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    return RenderedRays(colour=as_tensor(colour), surface_colour=as_tensor(surface_colour), opacity=as_tensor(opacity),
                        depth=as_tensor(depth), final_transmittance=as_tensor(final_transmittance), n_samples=0,
                        n_marched=0)


WEIGHTS = OmegaConf.create({"rgb_loss": "norm", "depth_weight": 3.0, "depth_max_transmittance": 1e-4,
                            "surface_colour_weight": 0.5, "positive_opacity_weight": 0.0})


def test_total_loss_by_hand():
    # ray 0: positive, nearly opaque, depth known; ray 1: negative; ray 2: positive but half transparent
    out = rendered(colour=[[0.3, 0.4, 0.0], [0.1, 0.1, 0.1], [0.5, 0.5, 0.5]],
                   surface_colour=[[0.2, 0.4, 0.0], [0.9, 0.9, 0.9], [0.5, 0.5, 0.5]],
                   opacity=[1.0, 0.2, 0.5], depth=[1.2, 0.3, 0.4], final_transmittance=[1e-5, 0.8, 0.5])
    positive = torch.tensor([True, False, True])
    pixel = torch.tensor([[0.0, 0.0, 0.0], [0.7, 0.7, 0.7], [0.5, 0.5, 0.1]], dtype=torch.float64)
    background = torch.tensor([[0.9, 0.9, 0.9], [0.1, 0.1, 0.4], [0.0, 0.0, 0.0]], dtype=torch.float64)
    distance = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)
    # colour: ray 0 against its pixel: |(0.3, 0.4, 0)| = 0.5; ray 1 against its background: 0.3;
    # ray 2 against its pixel: 0.4. Depth: ray 0 only (ray 2 has T_N = 0.5): 3 * |1.2 - 1.0| = 0.6.
    # Surface colour: ray 0 |(0.2, 0.4, 0)| = sqrt(0.2), ray 2: 0.4 (ray 1 is negative), times 0.5.
    expected = (0.5 + 0.3 + 0.4 + 3.0 * 0.2 + 0.5 * (math.sqrt(0.2) + 0.4)) / 4  # 4 rays drawn, one missed the box
    got = losses.total_loss(out, positive, pixel, background, distance, WEIGHTS, batch_size=4)
    assert float(got) == pytest.approx(expected, abs=1e-6)
    without_depth = losses.total_loss(out, positive, pixel, background, None, WEIGHTS, batch_size=4)
    assert float(without_depth) == pytest.approx(expected - 3.0 * 0.2 / 4, abs=1e-6)
    paper = OmegaConf.merge(WEIGHTS, {"surface_colour_weight": 0.0})
    assert float(losses.total_loss(out, positive, pixel, background, distance, paper, batch_size=4)) == \
        pytest.approx((0.5 + 0.3 + 0.4 + 0.6) / 4, abs=1e-6)
    # positive opacity: -log O on the positive rays 0 (O = 1: nothing) and 2 (O = 0.5: log 2), times 0.2
    with_opacity = OmegaConf.merge(WEIGHTS, {"positive_opacity_weight": 0.2})
    assert float(losses.total_loss(out, positive, pixel, background, distance, with_opacity, batch_size=4)) == \
        pytest.approx(expected + 0.2 * math.log(2) / 4, abs=1e-5)
    # Instant-NGP's colour term: per channel x^2 / 0.2 up to 0.1, |x| - 0.05 past it, over 5, summed:
    # ray 0's errors (0.3, 0.4, 0): 0.25 + 0.35; ray 1's against its background (0, 0, 0.3): 0.25;
    # ray 2's (0, 0, 0.4): 0.35
    huber = OmegaConf.merge(paper, {"rgb_loss": "huber"})
    by_hand = ((0.25 + 0.35) / 5 + 0.25 / 5 + 0.35 / 5 + 0.6) / 4
    assert float(losses.total_loss(out, positive, pixel, background, distance, huber, batch_size=4)) == \
        pytest.approx(by_hand, abs=1e-6)
    with pytest.raises(ValueError, match="rgb_loss"):
        losses.total_loss(out, positive, pixel, background, distance, OmegaConf.merge(paper, {"rgb_loss": "l1"}), batch_size=4)


def test_positive_opacity_term_keeps_its_pull_on_an_empty_ray():
    """On a ray through two samples of raw density ``x`` (``sigma = exp(x)``), the gradient of
    the paper's colour error with respect to ``x`` vanishes like ``O`` as the ray empties; that of
    ``-log O`` tends to -1 (float64, against the closed form ``d(-log O)/dx = -(1 - O) s / O`` with
    ``s = sum sigma_i delta_i``, ``O = 1 - exp(-s)``)."""
    from objnerf.train.volrend import compositing_weights, sum_by_ray

    def gradients(x: float) -> tuple[float, float, float]:
        raw = torch.tensor([x, x], dtype=torch.float64, requires_grad=True)
        deltas = torch.full((2,), 0.01, dtype=torch.float64)
        weights, _ = compositing_weights(torch.exp(raw), deltas, torch.tensor([0, 0]), 1)
        opacity = sum_by_ray(weights, torch.tensor([0, 0]), 1)
        colour = opacity[:, None] * torch.tensor([[0.8, 0.2, 0.2]], dtype=torch.float64)  # over a black background
        colour_grad = torch.autograd.grad(losses.photometric_error(colour, torch.tensor([[0.8, 0.2, 0.2]],
                                                                                         dtype=torch.float64)).sum(), raw,
                                          retain_graph=True)[0]
        opacity_grad = torch.autograd.grad(losses.positive_opacity_error(opacity, torch.tensor([True]), eps=0.0).sum(), raw)[0]
        s = 2 * math.exp(x) * 0.01
        closed = -math.exp(-s) * s / -math.expm1(-s)
        return float(colour_grad.sum()), float(opacity_grad.sum()), closed

    for x in (-5.0, -10.0, -15.0):
        colour_grad, opacity_grad, closed = gradients(x)
        assert opacity_grad == pytest.approx(closed, rel=1e-6)
        assert opacity_grad == pytest.approx(-1.0, abs=1e-3)
        assert abs(colour_grad) < 1e-3 * math.exp(x + 5)  # the colour's pull dies with the density


def test_depth_term_needs_a_positive_opaque_ray_with_depth():
    positive = torch.tensor([True, True, True, False])
    depth = torch.tensor([0.5, 0.0, 0.5, 0.5])
    transmittance = torch.tensor([5e-5, 5e-5, 2e-4, 5e-5])
    assert losses.depth_supervised(positive, depth, transmittance, 1e-4).tolist() == [True, False, False, False]
    assert losses.depth_error(torch.tensor([0.7, 9.0, 9.0, 9.0]), depth, torch.tensor([True, False, False, False])).tolist() \
        == pytest.approx([0.2, 0.0, 0.0, 0.0])


def test_surface_colour_term_reaches_the_colours_only():
    """Through :func:`render_rays`' surface colour, the gradient reaches the sample colours but
    not the densities (its weights are constants)."""
    from objnerf.train.volrend import compositing_weights, sum_by_ray

    sigmas = torch.tensor([2.0, 5.0], requires_grad=True)
    colours = torch.tensor([[0.2, 0.2, 0.2], [0.8, 0.8, 0.8]], requires_grad=True)
    ray_indices = torch.tensor([0, 0])
    weights, _ = compositing_weights(sigmas, torch.full((2,), 0.1), ray_indices, 1)
    opacity = sum_by_ray(weights, ray_indices, 1)
    fixed = weights.detach() / opacity.detach()[ray_indices]
    surface = sum_by_ray(fixed[:, None] * colours, ray_indices, 1)
    losses.surface_colour_error(surface, torch.zeros(1, 3), torch.tensor([True])).sum().backward()
    assert sigmas.grad is None or torch.all(sigmas.grad == 0)
    assert torch.all(colours.grad > 0)


def test_metrics_by_hand():
    assert metrics.iou(3, 4) == 0.75 and metrics.iou(0, 0) == 1.0
    assert metrics.mask_iou(np.zeros(4, bool), np.zeros(4, bool)) == 1.0  # the same convention for masks
    assert math.isnan(metrics.depth_mae(0.0, 0)) and metrics.depth_mae(0.6, 3) == pytest.approx(0.2)
    assert metrics.psnr(0.04, 4) == pytest.approx(20.0)


def test_colour_is_scored_only_where_the_image_shows_the_object():
    """Amodal truth: 4 pixels of the object, 2 of them hidden behind another object whose colour
    (white) the image holds there. The render is nearly right where the object shows (black, off
    by 0.01): PSNR over the visible pixels is 40 dB; over all four the hidden pixels' error of
    0.99 would count too."""
    truth = np.array([True, True, True, True, False])
    visible = np.array([True, True, False, False, False])
    image = np.where(visible[:, None], 0, 255).astype(np.uint8).repeat(3, axis=1)
    colour = np.full((5, 3), 0.01, np.float32)
    opacity = np.where(truth, 1.0, 0.0).astype(np.float32)
    view = RenderedView(colour, opacity, np.zeros(5, np.float32), np.zeros(5, np.float32))
    everywhere = pooled_metrics([score_view(view, truth, None, image, 0.5)])["psnr"]
    where_seen = pooled_metrics([score_view(view, truth, None, image, 0.5, visible=visible)])["psnr"]
    assert where_seen == pytest.approx(40.0, abs=1e-3)  # error 0.01 everywhere it is scored
    assert everywhere == pytest.approx(-10 * np.log10((2 * 0.01**2 + 2 * 0.99**2) / 4), abs=1e-3)


def test_pooled_metrics_weigh_views_by_their_pixels():
    """Two views: a 2-pixel object rendered right, and an 8-pixel one half covered. Pooled IoU is
    (2 + 4) / (2 + 8) = 0.6, not the mean of 1.0 and 0.5."""
    def view(truth_pixels: int, rendered_pixels: int, depth_error: float):
        truth = np.zeros(10, bool)
        truth[:truth_pixels] = True
        opacity = np.zeros(10, np.float32)
        opacity[:rendered_pixels] = 0.9
        true_depth = np.where(truth, 1.0, 0.0)
        rendered_depth = np.where(opacity > 0, 1.0 + depth_error, 0.0).astype(np.float32)
        colour = np.zeros((10, 3), np.float32)
        return score_view(RenderedView(colour, opacity, rendered_depth, rendered_depth * opacity), truth, true_depth,
                          np.zeros((10, 3)), 0.5)

    pooled = pooled_metrics([view(2, 2, 0.01), view(8, 4, 0.04)])
    assert pooled["iou"] == pytest.approx(0.6)
    assert pooled["depth_mae_cm"] == pytest.approx(100 * (2 * 0.01 + 4 * 0.04) / 6, rel=1e-5)


class HalfSpaceField:
    """Density ``inside`` where x < 0.5, else 0."""

    def __init__(self, inside: float):
        self.inside = inside

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        return torch.where(positions[:, 0] < 0.5, self.inside, 0.0)


def test_occupancy_grid_update_rule():
    aabb = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    step = 0.01
    grid = OccupancyGrid(aabb, 4, step, decay=0.9, threshold_opacity=0.01)
    threshold = -math.log(0.99) / step  # about 1.005
    generator = torch.Generator().manual_seed(0)
    assert not grid.warm and grid.is_occupied(torch.tensor([[0.9, 0.9, 0.9]])).all()
    grid.update(HalfSpaceField(100.0), generator)
    x_cell = torch.arange(64) % 4  # cells 0 and 1 along x lie in x < 0.5
    assert torch.equal(grid.density, torch.where(x_cell < 2, 100.0, 0.0))
    assert torch.equal(grid.occupied, x_cell < 2) and grid.warm
    grid.update(HalfSpaceField(0.0), generator)  # the field emptied: the estimate decays
    assert torch.allclose(grid.density, torch.where(x_cell < 2, 90.0, 0.0))
    grid.update(HalfSpaceField(0.5), generator)  # a fresh 0.5 is below the decayed 81: the estimate keeps 81
    assert torch.allclose(grid.density, torch.where(x_cell < 2, 81.0, 0.0))
    assert float(grid.density.mean()) > threshold and torch.equal(grid.occupied, x_cell < 2)
    young = OccupancyGrid(aabb, 4, step, decay=0.9, threshold_opacity=0.01)
    young.update(HalfSpaceField(0.5), generator)  # all below the threshold: the cells above the mean stay
    assert 0.5 < threshold and float(young.density.mean()) == pytest.approx(0.25)
    assert torch.equal(young.occupied, x_cell < 2)
    restored = OccupancyGrid(aabb, 4, step, decay=0.9, threshold_opacity=0.01)
    restored.load_state_dict(grid.state_dict())
    assert restored.warm and torch.equal(restored.occupied, grid.occupied)


class RecordingHalfSpaceField:
    """Density ``inside`` where x < 0.5, else ``outside``; keeps every position it was asked."""

    def __init__(self, inside: float, outside: float):
        self.inside, self.outside, self.asked = inside, outside, []

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        self.asked.append(positions.clone())
        return torch.where(positions[:, 0] < 0.5, self.inside, self.outside)


def test_a_partial_occupancy_refresh_evaluates_the_occupied_cells_and_a_share_of_the_others():
    aabb = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    step, decay = 0.01, 0.9

    def warm_grid() -> OccupancyGrid:
        grid = OccupancyGrid(aabb, 8, step, decay=decay, threshold_opacity=0.01)
        grid.update(RecordingHalfSpaceField(100.0, 0.5), torch.Generator().manual_seed(0))
        return grid

    grid = warm_grid()
    x_cell = torch.arange(512) % 8
    assert torch.equal(grid.occupied, x_cell < 4)  # 0.5 is below the threshold (about 1.005)
    field = RecordingHalfSpaceField(200.0, 0.7)
    grid.update(field, torch.Generator().manual_seed(1), unoccupied_share=0.25)
    evaluated = torch.zeros(512, dtype=torch.bool)
    cells = grid.cell_index(torch.cat(field.asked))
    evaluated[cells] = True
    assert len(cells) == int(evaluated.sum())  # each evaluated cell once
    assert evaluated[x_cell < 4].all()  # every occupied cell
    others = int(evaluated[x_cell >= 4].sum())
    assert 32 < others < 96  # of 256 cells, each with probability 1/4 (mean 64, sd 6.9)
    # evaluated: max(decay x estimate, fresh); the others only decay
    assert torch.equal(grid.density[x_cell < 4], torch.full((256,), 200.0))
    assert torch.allclose(grid.density[evaluated & (x_cell >= 4)], torch.tensor(0.7))
    assert torch.allclose(grid.density[~evaluated], torch.tensor(decay * 0.5))
    assert torch.equal(grid.occupied, x_cell < 4)

    again = warm_grid()  # the same generator state draws the same cells
    repeat = RecordingHalfSpaceField(200.0, 0.7)
    again.update(repeat, torch.Generator().manual_seed(1), unoccupied_share=0.25)
    assert torch.equal(torch.cat(repeat.asked), torch.cat(field.asked)) and torch.equal(again.density, grid.density)

    full = warm_grid()  # share 1: every cell, as update() without it
    every = RecordingHalfSpaceField(200.0, 0.7)
    full.update(every, torch.Generator().manual_seed(1), unoccupied_share=1.0)
    assert torch.equal(torch.sort(full.cell_index(torch.cat(every.asked))).values, torch.arange(512))
    cold = OccupancyGrid(aabb, 8, step, decay=decay, threshold_opacity=0.01)  # not warm: every cell
    first = RecordingHalfSpaceField(200.0, 0.7)
    cold.update(first, torch.Generator().manual_seed(1), unoccupied_share=0.25)
    assert len(torch.cat(first.asked)) == 512
    with pytest.raises(ValueError, match="unoccupied_share"):
        grid.update(field, torch.Generator(), unoccupied_share=0.0)


def test_point_triangle_distance_against_dense_sampling():
    """Against the minimum over a dense barycentric sampling of each triangle (an upper bound
    that converges to the distance), for points above faces, beyond edges and past corners."""
    rng = np.random.default_rng(3)
    triangles = rng.normal(size=(5, 3, 3))
    points = rng.normal(size=(40, 3)) * 2.0
    n = 200
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    samples = np.concatenate([(1 - u - v)[:, None] * t[0] + u[:, None] * t[1] + v[:, None] * t[2] for t in triangles])
    brute = np.sqrt(((points[:, None, :] - samples[None]) ** 2).sum(-1)).min(1)
    exact = point_triangle_distance(points, triangles)
    spacing = max(np.linalg.norm(t[i] - t[j]) for t in triangles for i in range(3) for j in range(3)) / (n - 1)
    assert np.all(exact <= brute + 1e-12)
    assert np.all(brute - exact <= spacing)
    # a point straight above a face's interior is at its height; one beyond a corner at the corner
    flat = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    assert point_triangle_distance(np.array([[0.2, 0.2, 0.3], [-3.0, -4.0, 0.0]]), flat) == pytest.approx([0.3, 5.0])


def test_run_diagnostics_against_hand_made_renders(tiny_dataset: Path, tmp_path: Path):
    """``objnerf.report.diagnostics`` on a run folder written by hand: the cup's 4 pixels in the
    test view rendered 5 cm too near in one pixel and exact elsewhere, opacity 1; the preview
    is the image itself, so only the blurred comparisons are finite."""
    from objnerf import io
    from objnerf.dataset import load_dataset
    from objnerf.report.diagnostics import diagnose

    frame = load_dataset(tiny_dataset).split("test")[0]
    truth = io.read_depth(frame.depth_path)
    cup = io.read_instances(frame.gt_instance_path) == 1
    depth = truth.copy()
    depth[1, 1] -= 0.05
    renders = tmp_path / "run" / "renders"
    renders.mkdir(parents=True)
    np.save(renders / f"{frame.name}_depth.npy", depth)
    np.save(renders / f"{frame.name}_opacity.npy", np.where(cup, 1.0, 0.0).astype(np.float32))
    io.write_rgb(renders / f"{frame.name}_colour.png", io.read_rgb(frame.image_path))
    colour, report = diagnose(tmp_path / "run", tiny_dataset, 1)
    assert colour["render"] == float("inf") and np.isfinite(colour["image vs its blur 1.0 px"])
    assert report["pixels_opacity_0.99_1"] == 4 and report["share_off_by_more_than_2cm"] == 0.25
    assert report["mae_cm_opacity_0.99_1"] == pytest.approx(5.0 / 4, rel=1e-4)
    assert report["mae_cm_of_the_rest"] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("fused", [True, False])
def test_adam_matches_torch_optim_bitwise(fused: bool):
    """objnerf's Adam against torch.optim.Adam (the reference it replaces): the same parameters
    after steps with changing learning rates and a parameter without a gradient in one step, and a
    state dict that each loads from the other."""
    import torch.optim

    from objnerf.train.engine.optim import Adam

    generator = torch.Generator().manual_seed(0)
    start = [torch.randn(1000, 2, generator=generator), torch.randn(7, generator=generator)]
    ours_params = [torch.nn.Parameter(t.clone()) for t in start]
    reference_params = [torch.nn.Parameter(t.clone()) for t in start]
    ours = Adam(ours_params, lr=1e-2, betas=(0.9, 0.99), eps=1e-15 if fused else 1e-9, fused=fused)
    reference = torch.optim.Adam(reference_params, lr=1e-2, betas=(0.9, 0.99), eps=ours.eps, fused=fused)

    def step(k: int) -> None:
        grads = [torch.randn(t.shape, generator=generator) * 10.0 ** (k % 3 - 1) for t in start]
        ours.zero_grad()
        reference.zero_grad(set_to_none=True)
        for i, (p, q) in enumerate(zip(ours_params, reference_params)):
            if not (k == 1 and i == 1):  # the second parameter has no gradient in step 1
                p.grad, q.grad = grads[i].clone(), grads[i].clone()
        ours.lr = 1e-2 * 0.5 ** k
        for group in reference.param_groups:
            group["lr"] = 1e-2 * 0.5 ** k
        ours.step()
        reference.step()

    for k in range(5):
        step(k)
    for p, q in zip(ours_params, reference_params):
        assert torch.equal(p, q)
    assert float(ours.state[1]["step"]) == 4.0  # skipped once
    # checkpoints: ours into torch.optim and back, then more steps on both
    reference.load_state_dict(ours.state_dict())
    ours.load_state_dict(reference.state_dict())
    for k in range(5, 8):
        step(k)
    for p, q in zip(ours_params, reference_params):
        assert torch.equal(p, q)
    first = Adam([torch.nn.Parameter(torch.zeros(1))], lr=0.1, betas=(0.9, 0.99), eps=1e-15, fused=fused)
    first.params[0].grad = torch.tensor([2.0])
    first.step()
    assert first.params[0].item() == pytest.approx(-0.1, rel=1e-6)  # the docstring's worked example
    with pytest.raises(ValueError, match="shape"):
        Adam([torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(7))], lr=0.1, betas=(0.9, 0.99),
             eps=1e-15, fused=fused).load_state_dict(ours.state_dict())


def adam_float64(p, g, m, v, lr: float, betas: tuple[float, float], eps: float, step: int):
    """One Adam step in float64 (the optimiser module's equations), as an independent reference."""
    p, g, m, v = (t.double() for t in (p, g, m, v))
    m = betas[0] * m + (1 - betas[0]) * g
    v = betas[1] * v + (1 - betas[1]) * g * g
    p = p - lr / (1 - betas[0] ** step) * m / (v.sqrt() / math.sqrt(1 - betas[1] ** step) + eps)
    return p, m, v


@pytest.mark.parametrize("betas", [(0.9, 0.99), (0.3, 0.999)])
def test_the_encodings_backward_takes_the_tables_adam_step(betas: tuple[float, float]):
    """``HashGridFused.take_step_in_backward`` (``csrc/hashgrid.cpp``, ``csrc/adam.h``) against
    the plain backward and the optimiser's fused step: the same tables, moments and point
    gradients, bit for bit where torch runs its AVX2 kernel and to float rounding elsewhere, and
    a float64 step from the plain gradient. Two dense levels whose live values are not a
    multiple of 8 (torch steps the rest), rows beyond them untouched, no gradient left on the
    tables, and a second backward in one step refused. A beta1 below 0.5 takes torch's other
    lerp."""
    from objnerf import kernels
    from objnerf.train.engine.optim import Adam
    from objnerf.train.field.encoding import HashGridConfig, HashGridFused

    assert kernels.available(), "the fused extension must build here (make builds it at install time)"
    config = HashGridConfig(levels=4, log2_table_size=12, features_per_level=2, base_resolution=4, finest_resolution=64)
    in_backward, plain = HashGridFused(config), HashGridFused(config)
    plain.tables.data.copy_(in_backward.tables.data)
    live = in_backward.live_blocks()
    assert [block.stop * 2 % 8 for _, block in live[:2]] == [2, 6] and live[2][1].stop == 4096  # 5^3, 11^3 corners; hashed
    optimisers = [Adam([e.tables], lr=1e-2, betas=betas, eps=1e-15, fused=True, live_blocks={e.tables: live})
                  for e in (in_backward, plain)]
    in_backward.take_step_in_backward(optimisers[0].hand_over(in_backward.tables))
    start = in_backward.tables.detach().clone()
    same_bits = torch.backends.cpu.get_cpu_capability() == "AVX2"  # torch's AVX2 kernel rounds as csrc/adam.h
    generator = torch.Generator().manual_seed(5)
    for step in range(1, 5):
        points = torch.rand(3000, 3, generator=generator)
        upstream = torch.randn(3000, config.output_dim, generator=generator)
        before = [plain.tables.detach().clone()] + [optimisers[1].state[0][k].clone() if step > 1 else torch.zeros_like(start)
                                                    for k in ("exp_avg", "exp_avg_sq")]
        point_grads = []
        for encoding, optimiser in zip((in_backward, plain), optimisers):
            optimiser.zero_grad()
            optimiser.lr = 1e-2 * 0.7 ** step
            x = points.clone().requires_grad_(step == 2)  # one step with the points' gradients too
            (encoding(x) * upstream).sum().backward()
            optimiser.step()
            point_grads.append(x.grad)
        gradient = plain.tables.grad
        assert in_backward.tables.grad is None, "the backward took the step and left no gradient"
        if step == 2:
            assert torch.equal(point_grads[0], point_grads[1]), "the points' gradients read the tables before their step"
        ours, theirs = optimisers[0].state[0], optimisers[1].state[0]
        assert float(ours["step"]) == float(theirs["step"]) == step
        for a, b in ((in_backward.tables, plain.tables), (ours["exp_avg"], theirs["exp_avg"]),
                     (ours["exp_avg_sq"], theirs["exp_avg_sq"])):
            if same_bits:
                assert torch.equal(a, b)
            # elsewhere a moment's last bit may differ, and more where its sum cancels
            assert float((a - b).detach().norm() / b.detach().norm()) <= 1e-6
        for level, block in live:
            p, m, v = adam_float64(before[0][level, block], gradient[level, block], before[1][level, block],
                                   before[2][level, block], 1e-2 * 0.7 ** step, betas, 1e-15, step)
            np.testing.assert_allclose(in_backward.tables.detach()[level, block].double(), p, rtol=1e-5, atol=1e-9)
            np.testing.assert_allclose(ours["exp_avg"][level, block].double(), m, rtol=1e-5, atol=1e-7)  # m ~ 0.1
            np.testing.assert_allclose(ours["exp_avg_sq"][level, block].double(), v, rtol=1e-5, atol=1e-10)
    assert torch.equal(in_backward.tables.detach()[0, 125:], start[0, 125:]), "rows no point reaches stay as they were"
    assert not torch.equal(in_backward.tables.detach()[0, :125], start[0, :125])
    with pytest.raises(RuntimeError, match="second backward"):  # no zero_grad since the last step's
        in_backward(torch.rand(10, 3)).sum().backward()
    optimisers[0].zero_grad()
    with pytest.raises(RuntimeError, match="second backward"):  # two passes in one graph
        (in_backward(torch.rand(10, 3)).sum() + in_backward(torch.rand(10, 3)).sum()).backward()
    in_backward.enabled = False  # the plain path: a gradient, stepped by the optimiser as before
    optimisers[0].zero_grad()
    in_backward(torch.rand(10, 3)).sum().backward()
    assert in_backward.tables.grad is not None
    with pytest.raises(ValueError, match="not one of the parameters"):
        optimisers[0].hand_over(plain.tables)
    with pytest.raises(ValueError, match="fused step"):
        Adam([plain.tables], lr=1e-2, betas=betas, eps=1e-15, fused=False).hand_over(plain.tables)


def test_adam_live_blocks_change_nothing_but_the_work():
    """The fused step over a hash encoding's live blocks only (its dense levels' reachable rows)
    gives bitwise the parameters and moments of the step over every entry, for gradients from
    real encodings; a gradient outside the blocks would show (it is the blocks' promise)."""
    from objnerf.train.engine.optim import Adam
    from objnerf.train.field.encoding import HashGridConfig, HashGridReference

    torch.manual_seed(0)
    config = HashGridConfig(levels=3, log2_table_size=8, features_per_level=2, base_resolution=2, finest_resolution=12)
    encoding = HashGridReference(config)
    blocks = encoding.live_blocks()
    assert blocks[0] == (0, slice(0, 27)) and blocks[2] == (2, slice(0, 256))  # 3^3 dense corners; hashed: all
    start = encoding.tables.detach().clone()
    every, live = torch.nn.Parameter(start.clone()), torch.nn.Parameter(start.clone())
    optimisers = [Adam([every], lr=1e-2, betas=(0.9, 0.99), eps=1e-15, fused=True),
                  Adam([live], lr=1e-2, betas=(0.9, 0.99), eps=1e-15, fused=True, live_blocks={live: blocks})]
    generator = torch.Generator().manual_seed(1)
    for step in range(4):
        points = torch.rand(200, 3, generator=generator)
        upstream = torch.randn(200, encoding.output_dim, generator=generator)
        encoding.tables.grad = None
        (encoding(points) * upstream).sum().backward()
        for param, optimiser in zip((every, live), optimisers):
            param.grad = encoding.tables.grad.clone()
            optimiser.lr = 1e-2 * 0.7 ** step
            optimiser.step()
    assert torch.equal(every, live)
    for key in ("exp_avg", "exp_avg_sq", "step"):
        assert torch.equal(optimisers[0].state[0][key], optimisers[1].state[0][key])
    assert not torch.equal(every[0, :27], start[0, :27])  # the live rows did move
    live.grad = torch.zeros_like(live)
    live.grad[0, 30] = 1.0  # a row of the dense level no point reaches
    every.grad = live.grad.clone()
    optimisers[0].step()
    optimisers[1].step()
    assert not torch.equal(every, live)
    with pytest.raises(ValueError, match="contiguous"):
        Adam([every], lr=1e-2, betas=(0.9, 0.99), eps=1e-15, fused=True, live_blocks={every: [(slice(None), 0)]})
    with pytest.raises(ValueError, match="not one of the parameters"):
        Adam([every], lr=1e-2, betas=(0.9, 0.99), eps=1e-15, fused=True, live_blocks={live: blocks})
