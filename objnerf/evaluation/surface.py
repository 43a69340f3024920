"""Surface metrics of a reconstructed mesh against the true one (docs/interface.md, "Training run
folder"), as DTU and Tanks and Temples compare surfaces.

Both surfaces are sampled uniformly by area (``n`` points each, seeded). For the reconstruction
``R`` and the truth ``G`` (only the part of ``G`` some training view sees, as DTU crops to the
observed surface; :func:`observed`):

- ``accuracy_cm = mean_{p on R} d(p, G)``: how far the reconstruction lies from the truth;
- ``completeness_cm = mean_{q on G_observed} d(q, R)``: how much of the seen truth is covered;
- ``chamfer_cm``: their mean;
- ``fscore_tau = 2 P R / (P + R)`` with precision ``P`` the share of ``R``'s samples within
  ``tau`` of ``G`` and recall the share of ``G_observed``'s within ``tau`` of ``R``.

Distances are exact point-to-triangle distances (:func:`distance_to_mesh`), not distances to
the other surface's samples, which would add about half the sample spacing to every figure.

Worked example: a surface against itself scores 0 cm and an F-score of 1; a sphere of radius r
against one of radius r + 1 cm scores 1 cm both ways (``tests/test_surface.py``).
"""

from __future__ import annotations

import numpy as np

from objnerf.geometry import project
from objnerf.mesh import TriMesh, _closest_on_triangles, point_triangle_distance


def triangle_areas(mesh: TriMesh) -> np.ndarray:
    tri = mesh.triangles()
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def sample_surface(mesh: TriMesh, n: int, seed: int) -> np.ndarray:
    """``n`` points uniform by area on the mesh (n x 3): a triangle drawn in proportion to its
    area, then a uniform point in it (``sqrt`` of the first barycentric draw keeps it uniform)."""
    areas = triangle_areas(mesh)
    if len(areas) == 0 or areas.sum() <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    tri = mesh.triangles()[rng.choice(len(areas), size=n, p=areas / areas.sum())]
    r1, r2 = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
    return (1 - r1) * tri[:, 0] + r1 * (1 - r2) * tri[:, 1] + r1 * r2 * tri[:, 2]


def finely_divided(mesh: TriMesh, parts_of_diagonal: int = 60) -> TriMesh:
    """The same surface with no edge longer than its bounding box's diagonal / ``parts_of_diagonal``
    (``trimesh.remesh.subdivide_to_size``): the nearest-centroid search of :func:`distance_to_mesh_by_centroids`
    is exact only within about a triangle's size, and the true meshes have faces as large as a
    laptop's lid."""
    import trimesh

    if len(mesh.faces) == 0:
        return mesh
    limit = float(np.linalg.norm(mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0))) / parts_of_diagonal
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=limit, max_iter=30)
    return TriMesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))


def keep_subnormals() -> None:
    """Turn the CPU's flushing of subnormal floats off again in this thread. Training turns it on
    (``objnerf/train/engine/trainer.py``), and scipy's ``cKDTree`` crashes (a segmentation fault) building
    a tree of these centroids with it on; nothing after training needs it."""
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_flush_denormal(False)


def finite_points(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if not np.isfinite(points).all():
        raise ValueError("distance_to_mesh: the points must be finite")
    return points


def proper_triangles(mesh: TriMesh) -> np.ndarray:
    """The mesh's triangles (F x 3 x 3) less the degenerate ones: those have no closest-point
    formula (marching cubes makes a few), and their points lie on their neighbours' edges anyway."""
    triangles = mesh.triangles()
    return triangles[0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0],
                                                   triangles[:, 2] - triangles[:, 0]), axis=1) > 1e-16]


def distance_to_mesh(points: np.ndarray, mesh: TriMesh) -> np.ndarray:
    """Exact distance from each point (P x 3) to the mesh's surface, through a bounding-volume
    hierarchy in C++ (``objnerf/kernels/csrc/distance.cpp``): 10 to 20 times faster than
    :func:`distance_to_mesh_by_centroids`, which runs where the fused kernels cannot be built, and
    exact for far points too. Infinite for a mesh without proper triangles."""
    from objnerf import kernels

    points = finite_points(points)
    if not kernels.available():
        return distance_to_mesh_by_centroids(points, mesh)
    triangles = proper_triangles(mesh)
    if len(triangles) == 0:
        return np.full(len(points), np.inf)
    import torch

    return kernels.extension().point_mesh_distance(torch.from_numpy(points), torch.from_numpy(np.ascontiguousarray(triangles))).numpy()


def distance_to_mesh_by_centroids(points: np.ndarray, mesh: TriMesh, neighbours: int = 16,
                                  most_neighbours: int = 1024) -> np.ndarray:
    """Distance from each point to the mesh's surface, in numpy: exact near the surface, an upper
    bound within a known gap far from it. The reference of :func:`distance_to_mesh`'s fused
    kernel, and what runs where it cannot be built.

    For each point, the exact distance ``d`` to the ``neighbours`` triangles with the nearest
    centroids. No other triangle can be nearer when ``d <= c_k - r_max`` (``c_k``: the farthest
    of those centroids, ``r_max``: the largest distance from any triangle's centroid to its
    corners). Points where that does not hold are redone with 8 times the neighbours, up to
    ``most_neighbours`` (beyond, the search would need memory in proportion to the mesh for every
    point). A point still not certain then is far from the surface (a floater several
    centimetres out, on the field's meshes): it keeps ``d``, which exceeds its true distance by
    less than ``d - (c_k - r_max)``.
    """
    points = finite_points(points)
    triangles = proper_triangles(finely_divided(mesh))
    if len(triangles) == 0:
        return np.full(len(points), np.inf)
    if len(triangles) <= neighbours:
        return point_triangle_distance(points, triangles)
    from scipy.spatial import (
        cKDTree,  # imported here: 0.8 s that the fused path does not need
    )

    centroids = triangles.mean(axis=1)
    r_max = float(np.linalg.norm(triangles - centroids[:, None], axis=2).max())
    keep_subnormals()
    tree = cKDTree(centroids)
    result = np.empty(len(points))
    todo = np.arange(len(points))
    k = neighbours
    while len(todo):
        k = min(k, len(triangles))
        chunk = max(1, 65536 // k)  # P x k x 3 x 3 doubles a chunk: about 40 MB
        best, bound = np.empty(len(todo)), np.empty(len(todo))
        for start in range(0, len(todo), chunk):
            rows = todo[start:start + chunk]
            centroid_distance, index = tree.query(points[rows], k=k)
            p = points[rows, None, :]
            tri = triangles[index.reshape(len(rows), k)]
            closest = _closest_on_triangles(p, tri[:, :, 0], tri[:, :, 1], tri[:, :, 2])
            best[start:start + chunk] = np.sqrt(((closest - p) ** 2).sum(-1)).min(axis=1)
            bound[start:start + chunk] = centroid_distance.reshape(len(rows), k)[:, -1] - r_max
        certain = (best <= bound) | (k >= len(triangles)) | (k >= most_neighbours)
        result[todo[certain]] = best[certain]
        todo, k = todo[~certain], 8 * k
    return result


def observed(points: np.ndarray, views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], intrinsics,
             tolerance_m: float) -> np.ndarray:
    """Which surface points some view sees: a point is seen when it projects inside a view's
    object mask and its z-depth there is within ``tolerance_m`` of the view's depth map (not
    hidden behind the object itself or another one). ``views``: (camera-to-world in the
    dataset's OpenGL convention, object mask H x W, z-depth H x W metres)."""
    seen = np.zeros(len(points), dtype=bool)
    for c2w, mask, depth in views:
        pixel, z = project(points, c2w, intrinsics.fl_x, intrinsics.fl_y, intrinsics.cx, intrinsics.cy)
        col, row = np.floor(pixel[:, 0]).astype(np.int64), np.floor(pixel[:, 1]).astype(np.int64)
        inside = (z > 1e-6) & (col >= 0) & (col < mask.shape[1]) & (row >= 0) & (row < mask.shape[0])
        r, c = row[inside], col[inside]
        hit = np.zeros(len(points), dtype=bool)
        hit[inside] = mask[r, c] & (np.abs(depth[r, c] - z[inside]) <= tolerance_m)
        seen |= hit
    return seen


def fscore(precision: float, recall: float) -> float:
    """``2 P R / (P + R)``, 0 when both are 0."""
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def surface_metrics(reconstruction: TriMesh, truth: TriMesh, truth_seen, n: int, seed: int,
                    thresholds_m: dict[str, float], distance=None) -> dict[str, float]:
    """The module's metrics, in cm. ``truth_seen(points) -> bool mask`` crops the truth to its
    observed part (:func:`observed`); ``thresholds_m``: F-score name -> distance, e.g.
    ``{"fscore_5mm": 0.005}``; ``distance(points, mesh)``: :func:`distance_to_mesh` unless given
    (the bench times its reference too). An empty reconstruction scores infinite distances and
    F = 0."""
    distance = distance or distance_to_mesh
    recon_points = sample_surface(reconstruction, n, seed)
    truth_points = sample_surface(truth, n, seed + 1)
    truth_points = truth_points[truth_seen(truth_points)]
    if len(recon_points) == 0 or len(truth_points) == 0:
        return {"accuracy_cm": float("inf"), "completeness_cm": float("inf"), "chamfer_cm": float("inf"),
                **{name: 0.0 for name in thresholds_m}, "observed_fraction": 0.0 if len(truth_points) == 0 else 1.0}
    to_truth = distance(recon_points, truth)
    to_recon = distance(truth_points, reconstruction)
    accuracy, completeness = 100 * float(to_truth.mean()), 100 * float(to_recon.mean())
    result = {"accuracy_cm": accuracy, "completeness_cm": completeness, "chamfer_cm": 0.5 * (accuracy + completeness)}
    for name, tau in thresholds_m.items():
        result[name] = fscore(float((to_truth < tau).mean()), float((to_recon < tau).mean()))
    result["observed_fraction"] = len(truth_points) / n
    return result
