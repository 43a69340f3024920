"""Surface metrics and mesh extraction against closed forms and brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from objnerf import kernels
from objnerf.dataset import Intrinsics
from objnerf.evaluation.extract import density_grid, density_level, extract_mesh, fill_inside, outside, surface_mesh
from objnerf.evaluation.surface import (
    distance_to_mesh,
    distance_to_mesh_by_centroids,
    fscore,
    observed,
    sample_surface,
    surface_metrics,
)
from objnerf.geometry import look_at
from objnerf.mesh import TriMesh, point_triangle_distance

THRESHOLDS = {"fscore_5mm": 0.005, "fscore_1cm": 0.01}


def sphere(radius: float, centre=(0.0, 0.0, 0.0), subdivisions: int = 4) -> TriMesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return TriMesh(np.asarray(mesh.vertices) + np.asarray(centre), np.asarray(mesh.faces, dtype=np.int64))


def box(size: float) -> TriMesh:
    mesh = trimesh.creation.box(extents=(size, size, size))
    return TriMesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64))


def everything(points):
    return np.ones(len(points), dtype=bool)


@pytest.mark.parametrize("distance", [distance_to_mesh, distance_to_mesh_by_centroids], ids=["bvh", "centroids"])
def test_distance_to_mesh_is_the_brute_force_distance(distance):
    """Points near and far from a fine sphere and a coarse box (large triangles, so that the
    nearest centroids are often not the nearest triangles): the same as every triangle tried,
    by the fused kernel's hierarchy and by the numpy reference's centroid search."""
    assert kernels.available(), kernels.build_error  # else distance_to_mesh would be the reference again
    rng = np.random.default_rng(0)
    for mesh in (sphere(0.05, subdivisions=3), box(0.1)):
        points = np.concatenate([sample_surface(mesh, 300, 1) + rng.normal(0, 0.003, (300, 3)),
                                 rng.uniform(-0.3, 0.3, (200, 3))])
        np.testing.assert_allclose(distance(points, mesh), point_triangle_distance(points, mesh.triangles()),
                                   rtol=0, atol=1e-12)


@pytest.mark.slow
def test_bvh_distance_is_exact_for_floaters_on_a_fine_mesh():
    """A finely divided sphere (82 k small triangles, as marching cubes makes) and points up to a
    metre away, where the centroid search gives up at 1024 neighbours and keeps an upper bound:
    the hierarchy still gives the brute-force distance, and never more than the reference's
    bound."""
    mesh = sphere(0.05, subdivisions=6)
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(300, 3))
    points = directions / np.linalg.norm(directions, axis=1, keepdims=True) * rng.uniform(0.0, 1.0, (300, 1))
    exact = point_triangle_distance(points, mesh.triangles())
    by_hierarchy = distance_to_mesh(points, mesh)
    np.testing.assert_allclose(by_hierarchy, exact, rtol=0, atol=1e-12)
    assert (by_hierarchy <= distance_to_mesh_by_centroids(points, mesh) + 1e-12).all()
    assert len(mesh.faces) > 1024 * 8  # so that the centroid search can run out of neighbours


def test_a_surface_against_itself_scores_zero():
    cup_like = sphere(0.04)
    metrics = surface_metrics(cup_like, cup_like, everything, 20000, 0, THRESHOLDS)
    assert metrics["accuracy_cm"] < 1e-10 and metrics["completeness_cm"] < 1e-10 and metrics["chamfer_cm"] < 1e-10
    assert metrics["fscore_5mm"] == metrics["fscore_1cm"] == 1.0


def test_concentric_spheres_are_their_radii_apart():
    """Radius 5 cm against 6 cm: 1 cm both ways (up to the icosphere's flat faces, whose
    distance to the sphere is below 0.01 cm at this subdivision); no point within 5 mm."""
    inner, outer = sphere(0.05, subdivisions=5), sphere(0.06, subdivisions=5)
    metrics = surface_metrics(outer, inner, everything, 20000, 0, THRESHOLDS)
    assert metrics["accuracy_cm"] == pytest.approx(1.0, abs=0.01)
    assert metrics["completeness_cm"] == pytest.approx(1.0, abs=0.01)
    assert metrics["fscore_5mm"] == 0.0


def test_a_moved_box_against_brute_force():
    """A 10 cm box moved 3 mm along x: the metrics from exact distances computed over every
    triangle; along the moved faces the distance is exactly 3 mm."""
    truth = box(0.1)
    moved = truth.transformed(translation=(0.003, 0.0, 0.0))
    metrics = surface_metrics(moved, truth, everything, 4000, 7, THRESHOLDS)
    recon_points, truth_points = sample_surface(moved, 4000, 7), sample_surface(truth, 4000, 8)
    to_truth = point_triangle_distance(recon_points, truth.triangles())
    to_recon = point_triangle_distance(truth_points, moved.triangles())
    assert metrics["accuracy_cm"] == pytest.approx(100 * to_truth.mean(), rel=1e-9)
    assert metrics["completeness_cm"] == pytest.approx(100 * to_recon.mean(), rel=1e-9)
    on_moved_face = recon_points[:, 0] > 0.05 + 0.003 - 1e-9
    np.testing.assert_allclose(to_truth[on_moved_face], 0.003, atol=1e-12)
    expected = fscore((to_truth < 0.005).mean(), (to_recon < 0.005).mean())
    assert metrics["fscore_5mm"] == pytest.approx(expected) and metrics["fscore_5mm"] == 1.0  # all within 3 mm


def test_fscore():
    assert fscore(1.0, 1.0) == 1.0 and fscore(0.0, 0.0) == 0.0
    assert fscore(0.5, 1.0) == pytest.approx(2 / 3)


def test_observed_keeps_what_a_view_sees():
    """A camera 0.5 m above a sphere looking down: its upper cap is seen where the depth map
    (the sphere's own, ray-cast) agrees; its lower half never is; a mask over the left half of
    the image hides the points that project there."""
    ball = sphere(0.05, subdivisions=4)
    # 1.1 mm pixels at the sphere: the depth across a pixel of its cap varies less than the tolerance
    intr = Intrinsics(fl_x=400.0, fl_y=400.0, cx=160.0, cy=120.0, w=320, h=240)
    c2w = look_at(np.array([0.0, 0.0, 0.5]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    v, u = np.mgrid[0:240, 0:320]
    # z-depth of the sphere along each pixel ray, in closed form (0 where it misses)
    dirs = np.stack([(u + 0.5 - 160) / 400, -(v + 0.5 - 120) / 400, -np.ones_like(u, dtype=float)], -1) @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    a, b, c = (dirs**2).sum(-1), 2 * (dirs * origin).sum(-1), (origin**2).sum() - 0.05**2
    disc = b * b - 4 * a * c
    hit = disc > 0
    depth = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)  # z-depth: the camera z of the hit is -t
    points = sample_surface(ball, 5000, 3)
    seen = observed(points, [(c2w, hit, depth)], intr, 0.003)
    assert not seen[points[:, 2] < -0.005].any()
    assert seen[points[:, 2] > 0.03].mean() > 0.99
    left = hit & (u < 160)
    seen_left = observed(points, [(c2w, left, depth)], intr, 0.003)
    assert not seen_left[points[:, 0] > 0.002].any() and seen_left[(points[:, 0] < -0.005) & (points[:, 2] > 0.03)].all()


class AnalyticBall:
    """A field with a closed-form density (a ball of radius 3 cm, its edge 1 mm soft) and the
    two things extraction asks of a field: its box and its density."""

    def __init__(self):
        self.aabb = torch.tensor([[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]])

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        return 1e4 * torch.sigmoid((0.03 - positions.norm(dim=-1)) / 0.001)


class EveryCellOccupied:
    def is_occupied(self, positions: torch.Tensor) -> torch.Tensor:
        return torch.ones(len(positions), dtype=torch.bool)


class HalfOccupied:
    """An occupancy grid whose cells at x >= 1 cm are empty."""

    def is_occupied(self, positions: torch.Tensor) -> torch.Tensor:
        return positions[:, 0] < 0.01


class CountingBall(AnalyticBall):
    def __init__(self):
        super().__init__()
        self.points_asked = 0

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        self.points_asked += len(positions)
        return super().density(positions)


def test_density_grid_is_zero_in_empty_cells_and_asks_the_field_only_for_the_others():
    ball = CountingBall()
    values, origin, cell = density_grid(ball, HalfOccupied(), 40, chunk=10000)
    index = np.stack(np.meshgrid(*[np.arange(n) for n in values.shape], indexing="ij"), axis=-1)
    corners = torch.from_numpy(origin + cell * index).float().reshape(-1, 3)
    occupied = HalfOccupied().is_occupied(corners).numpy().reshape(values.shape)
    expected = AnalyticBall().density(corners).numpy().reshape(values.shape)
    assert 0.2 < occupied.mean() < 0.8
    np.testing.assert_allclose(values[occupied], expected[occupied], rtol=1e-6)
    assert (values[~occupied] == 0).all()
    assert ball.points_asked == occupied.sum()


def test_extracted_surface_of_a_closed_form_ball():
    """The level set at half the peak density is the sphere of radius 3 cm: within a small
    fraction of a cell (100 cells over 10 cm: 1 mm)."""
    mesh = extract_mesh(AnalyticBall(), EveryCellOccupied(), 100, 5e3)
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radii - 0.03).max() < 1e-4
    metrics = surface_metrics(mesh, sphere(0.03, subdivisions=5), everything, 20000, 0, THRESHOLDS)
    assert metrics["chamfer_cm"] < 0.01
    assert len(extract_mesh(AnalyticBall(), EveryCellOccupied(), 20, 2e4).faces) == 0  # never that dense: no surface


def test_density_level_is_the_opacity_of_one_step():
    step = 0.002
    sigma = density_level(0.5, step)
    assert 1 - math.exp(-sigma * step) == pytest.approx(0.5)


class HollowBall(AnalyticBall):
    """A shell between radii 1.5 and 3 cm (edges 0.1 mm soft) around an empty cavity, as a
    field's unseen inside can be, with a hole through it at +x: density 100 there, below the
    surface level, the way a fill at the surface level would leak in."""

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        radius = positions.norm(dim=-1)
        shell = torch.sigmoid((0.03 - radius) / 1e-4) * torch.sigmoid((radius - 0.015) / 1e-4)
        return torch.where(positions[:, 0] > 0.01, 100.0, 1e4) * shell


class SolidBall(AnalyticBall):
    """A ball of radius 3 cm with a sharp edge: 10^4 inside, 0 outside."""

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        return torch.where(positions.norm(dim=-1) < 0.03, 1e4, 0.0)


def radii_of(mesh: TriMesh) -> np.ndarray:
    return np.linalg.norm(mesh.vertices, axis=1)


def test_the_fill_cuts_away_an_inner_shell_and_closes_a_soft_patch():
    """Raw, the level set is two spheres (3 cm, and the cavity's 1.5 cm) with a hole where the
    shell is soft; filled, it is the 3 cm sphere alone, whole."""
    raw = extract_mesh(HollowBall(), EveryCellOccupied(), 100, 5e3)
    assert (radii_of(raw) < 0.017).mean() > 0.1  # the cavity's surface is there
    assert (raw.vertices[:, 0] > 0.029).sum() == 0  # and the soft patch is a hole
    outer = extract_mesh(HollowBall(), EveryCellOccupied(), 100, 5e3, closing_level=10.0)
    # within a cell (1 mm) of the outer sphere, and all of it: no hole at +x
    assert np.abs(radii_of(outer) - 0.03).max() < 1.5e-3
    assert outer.vertices[:, 0].max() > 0.0295
    metrics = surface_metrics(outer, sphere(0.03, subdivisions=5), everything, 20000, 0, THRESHOLDS)
    assert metrics["accuracy_cm"] < 0.1 and metrics["fscore_5mm"] == 1.0  # a cell is 0.1 cm
    # with a 3 mm skirt the hole's surface sits up to 3 cells in, and the cavity is still gone
    skirted = extract_mesh(HollowBall(), EveryCellOccupied(), 100, 5e3, closing_level=10.0, skirt_m=0.003)
    assert radii_of(skirted).min() > 0.03 - 0.004 and outer.vertices[:, 0].max() > 0.0295


def test_a_closing_level_above_the_hole_leaks_into_the_cavity():
    """The hole (density 100) is a way in for a closing level above 100: the cavity then counts
    as outside and its surface stays."""
    values, _, _ = density_grid(HollowBall(), EveryCellOccupied(), 60)
    centre = tuple(n // 2 for n in values.shape)
    assert not outside(values, 10.0)[centre]
    assert outside(values, 200.0)[centre]


def test_the_fill_leaves_a_field_without_an_inside_unchanged():
    values, origin, cell = density_grid(SolidBall(), EveryCellOccupied(), 80)
    filled, raised = fill_inside(values, 5e3, 10.0)
    assert raised == 0
    np.testing.assert_array_equal(filled, values)
    raw, outer = surface_mesh(values, origin, cell, 5e3), surface_mesh(filled, origin, cell, 5e3)
    np.testing.assert_array_equal(raw.vertices, outer.vertices)
    np.testing.assert_array_equal(raw.faces, outer.faces)
    assert len(raw.faces) > 1000


def test_the_soft_edge_is_kept_within_the_skirt_and_fattens_the_surface_without_it():
    """The 1 mm soft ball: its density falls from 5000 (the 3 cm sphere) to 10 over 7 mm. With a
    skirt that deep the edge is left as it is and the level set is the sphere, unchanged;
    with none, the fill counts the edge as the object and the surface moves out towards the
    radius where the density is 10. (The skirt counts 6-connected steps: 7 mm along a diagonal
    is 7 sqrt(3), about 12.1 of them.)"""
    values, origin, cell = density_grid(AnalyticBall(), EveryCellOccupied(), 100)
    kept, raised = fill_inside(values, 5e3, 10.0, skirt_cells=13)
    assert raised == 0
    np.testing.assert_array_equal(kept, values)
    filled, raised = fill_inside(values, 5e3, 10.0)
    assert raised > 0
    radii = radii_of(surface_mesh(filled, origin, cell, 5e3))
    closing_radius = 0.03 + 0.001 * math.log(1e4 / 10.0 - 1)  # where 10^4 sigmoid((3 cm - r) / 1 mm) = 10
    assert radii.min() > 0.03 - 1e-3 and radii.max() < closing_radius + 1e-3 and radii.mean() > 0.031


def test_decimation_keeps_the_closed_form_ball():
    """A tenth of the faces, and still within 0.01 cm of the sphere on average."""
    values, origin, cell = density_grid(AnalyticBall(), EveryCellOccupied(), 100)
    full = surface_mesh(values, origin, cell, 5e3)
    fewer = surface_mesh(values, origin, cell, 5e3, max_faces=len(full.faces) // 10)
    assert len(fewer.faces) <= len(full.faces) // 10
    metrics = surface_metrics(fewer, sphere(0.03, subdivisions=5), everything, 20000, 0, THRESHOLDS)
    assert metrics["accuracy_cm"] < 0.01 and metrics["completeness_cm"] < 0.01
