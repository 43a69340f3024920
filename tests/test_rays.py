"""Rays, regions and SE(3) (``objnerf/train/engine/rays.py``, ``data.py``) against brute force and
closed forms."""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch

from objnerf.train.engine.rays import (
    MASKED,
    MISSES,
    NEGATIVE,
    POSITIVE,
    assign_regions,
    camera_directions,
    hat,
    intersect_aabb,
    se3_exp,
    world_rays,
)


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
    from objnerf.train.engine.data import box_window, pixel_regions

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


def test_world_rays_per_ray_and_shared_poses():
    """Origins and unit directions against a float64 hand computation, for one pose per ray and
    for one pose shared; the origins come back contiguous (the samples gather them row by row,
    several times slower from the strided view of the poses)."""
    from objnerf.geometry import look_at

    rng = np.random.default_rng(3)
    c2w = np.stack([look_at(rng.normal(size=3) + [0.0, 0.0, 2.0], np.zeros(3)) for _ in range(7)])
    dirs = torch.from_numpy(rng.normal(size=(7, 3)))
    for poses, expected_rotation, expected_origin in ((c2w, c2w[:, :3, :3], c2w[:, :3, 3]),
                                                      (c2w[0], np.repeat(c2w[None, 0, :3, :3], 7, 0), np.repeat(c2w[None, 0, :3, 3], 7, 0))):
        origins, directions, cos_theta = world_rays(torch.from_numpy(poses).float(), dirs.float())
        assert origins.is_contiguous() and origins.shape == (7, 3)
        world = np.einsum("nij,nj->ni", expected_rotation, dirs.numpy())
        norm = np.linalg.norm(world, axis=1)
        np.testing.assert_allclose(origins.numpy(), expected_origin, rtol=0, atol=1e-6)
        np.testing.assert_allclose(directions.numpy(), world / norm[:, None], rtol=0, atol=1e-6)
        np.testing.assert_allclose(cos_theta.numpy(), 1.0 / norm, rtol=1e-6)
