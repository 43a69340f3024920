"""The trained field's surface as a triangle mesh (``R/mesh.ply``): marching cubes
(scikit-image's, Lewiner et al.) on the density sampled over the object's loose box.

The grid has ``resolution`` cells along the box's longest side (cubic cells), and density is
taken at the cell corners, zero in cells the occupancy grid marks empty (as rendering sees
them). The surface is the level set ``sigma = level``, with ``level`` given as the opacity one
marching step would have there (``objnerf/conf/eval/default.yaml``, ``mesh.level_opacity``):
``sigma = -ln(1 - opacity) / step``, so the level means the same for any box size. Vertices are
world metres.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from objnerf.mesh import TriMesh
from objnerf.train.field.nerf import ObjectField
from objnerf.train.sampling.occupancy import OccupancyGrid


def density_level(level_opacity: float, step: float) -> float:
    """The density whose opacity over one marching step is ``level_opacity``.

    >>> round(density_level(0.5, 0.001), 1)  # half the light over 1 mm: ln 2 / 1 mm
    693.1
    """
    return -math.log(1.0 - level_opacity) / step


@torch.no_grad()
def density_grid(field: ObjectField, grid: OccupancyGrid, resolution: int, chunk: int = 262144
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """Density at the corners of cubic cells over the field's box: (values X x Y x Z, the
    first corner's position, the cell size). Empty occupancy cells read 0."""
    lower, upper = field.aabb[0].cpu().numpy().astype(np.float64), field.aabb[1].cpu().numpy().astype(np.float64)
    cell = float((upper - lower).max()) / resolution
    counts = np.maximum(np.ceil((upper - lower) / cell).astype(int), 1) + 1
    axes = [lower[a] + cell * np.arange(counts[a]) for a in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    positions = torch.from_numpy(np.stack([x, y, z], axis=-1).reshape(-1, 3)).float()
    device = field.aabb.device
    values = []
    for start in range(0, len(positions), chunk):
        part = positions[start:start + chunk].to(device)
        # only the occupied corners go through the field: most of the box is empty
        rows = grid.is_occupied(part).nonzero(as_tuple=True)[0]
        sigma = torch.zeros(len(part), device=device)
        if len(rows):
            sigma[rows] = field.density(part.index_select(0, rows)).float()
        # exp overflows to inf where the raw density is large; marching cubes interpolates
        # between corner values, and an infinite one would put a vertex at NaN
        values.append(torch.nan_to_num(sigma, nan=0.0, posinf=1e30).clamp(max=1e30).cpu())
    return torch.cat(values).numpy().reshape(*counts), lower, cell


def extract_mesh(field: ObjectField, grid: OccupancyGrid, resolution: int, level: float) -> TriMesh:
    """The level set ``sigma = level`` of the field (module docstring); an empty mesh where the
    density never reaches the level."""
    from skimage.measure import marching_cubes

    values, origin, cell = density_grid(field, grid, resolution)
    if not (values.max() > level > values.min()):
        return TriMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    # "descent": the object holds the larger values (skimage's default, named for clarity)
    vertices, faces, _, _ = marching_cubes(values, level=level, spacing=(cell, cell, cell),
                                           gradient_direction="descent")
    return TriMesh(vertices.astype(np.float64) + origin, faces.astype(np.int64))
