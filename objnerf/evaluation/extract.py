"""The trained field's outer surface as a triangle mesh (``R/mesh.ply``).

Three steps, each its own function (settings in ``objnerf/conf/eval/default.yaml``, ``mesh``):

1. :func:`density_grid`: the density at the corners of cubic cells over the object's loose box
   (``resolution`` cells along its longest side), zero in cells the occupancy grid marks empty,
   as rendering sees them.
2. :func:`fill_inside`: the field's inside, which no ray ever sees, holds whatever density
   training left, and marching cubes would draw iso-surfaces there too (a ball came out as 2.6 M
   faces, half of them inside it). The *outside* is what the box's boundary reaches through
   corners of density at most the closing level (a 6-connected flood fill). Every other corner
   below the surface level and more than ``skirt_steps`` marching steps from the outside is the
   inside, and is raised to ``2 * level``; nearer than that is the surface's soft edge, left as
   it is so that thin walls and stems are not fattened. The closing level is far below the
   surface level because a trained field's shell is soft and porous: a ray gathers its opacity
   over a few millimetres, and at the surface level the shell has holes a fill would leak
   through.
3. :func:`surface_mesh`: marching cubes (scikit-image's, Lewiner et al.) at the surface level,
   then quadric decimation (``fast_simplification``) to at most ``max_faces`` faces.

Both levels are given as the opacity one marching step would have there: ``sigma = -ln(1 -
opacity) / step`` (:func:`density_level`), so they mean the same in any box. Vertices are world
metres. ``outer_only=false`` skips step 2 (the raw level set); ``max_faces: null`` keeps every face.

Worked example: a shell of density 10^4 between radii 1.5 and 3 cm around an empty cavity, with a
hole of density 100 through it, gives two spheres and a hole raw, and the 3 cm sphere alone,
whole, with the fill (``tests/test_surface.py``).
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


def outside(values: np.ndarray, closing_level: float) -> np.ndarray:
    """The corners the grid's boundary reaches through 6-connected corners of density at most
    ``closing_level`` (bool, the shape of ``values``).

    >>> v = np.zeros((5, 5, 5)); v[1:4, 1:4, 1:4] = 9; v[2, 2, 2] = 0  # a cube around one empty corner
    >>> outside(v, 1.0)[2, 2, 2], outside(v, 1.0)[0, 0, 0]
    (False, True)
    """
    from scipy import ndimage

    labels, _ = ndimage.label(values <= closing_level)  # the default structure: 6-connected
    faces = [labels[[0, -1]], labels[:, [0, -1]], labels[:, :, [0, -1]]]
    reached = np.unique(np.concatenate([face.ravel() for face in faces]))
    return np.isin(labels, reached[reached > 0])


def fill_inside(values: np.ndarray, level: float, closing_level: float, skirt_cells: float = 0.0) -> tuple[np.ndarray, int]:
    """``values`` with the field's inside raised to ``2 * level`` (so that marching cubes puts
    the surface half-way to the last corner left as it was), and how many corners that was.

    The inside is every corner below ``level`` that is not :func:`outside` and lies more than
    ``skirt_cells`` (rounded) 6-connected steps from the outside: nearer than that is the
    surface's soft edge (its skirt), which keeps its density, so that a thin wall or stem is not
    fattened. A field with no corner that far inside below the level comes back unchanged. (A
    dilation, not a Euclidean distance transform: the same within a cell, and 0.6 s at 256 cells
    where the transform took 9.)"""
    from scipy import ndimage

    reached = outside(values, closing_level)
    inside = ~reached & (values <= level)
    steps = int(skirt_cells + 0.5)
    if steps > 0 and inside.any():
        inside &= ~ndimage.binary_dilation(reached, iterations=steps)
    if not inside.any():
        return values, 0
    filled = values.copy()
    filled[inside] = 2.0 * level
    return filled, int(inside.sum())


def surface_mesh(values: np.ndarray, origin: np.ndarray, cell: float, level: float,
                 max_faces: int | None = None) -> TriMesh:
    """The level set ``sigma = level`` of corner values (marching cubes), decimated to at most
    ``max_faces`` faces; an empty mesh where the density never reaches the level."""
    from skimage.measure import marching_cubes

    if not (values.max() > level > values.min()):
        return TriMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    # "descent": the object holds the larger values (skimage's default, named for clarity)
    vertices, faces, _, _ = marching_cubes(values, level=level, spacing=(cell, cell, cell),
                                           gradient_direction="descent")
    if max_faces is not None and len(faces) > max_faces:
        import fast_simplification

        vertices, faces = fast_simplification.simplify(vertices.astype(np.float32), faces.astype(np.int32),
                                                       target_reduction=1.0 - max_faces / len(faces))
    return TriMesh(vertices.astype(np.float64) + origin, faces.astype(np.int64))


def extract_mesh(field: ObjectField, grid: OccupancyGrid, resolution: int, level: float,
                 closing_level: float | None = None, max_faces: int | None = None, skirt_m: float = 0.0) -> TriMesh:
    """The field's surface ``sigma = level`` (module docstring): its outer surface where
    ``closing_level`` is given, the raw level set where it is None."""
    values, origin, cell = density_grid(field, grid, resolution)
    if closing_level is not None:
        values, _ = fill_inside(values, level, closing_level, skirt_m / cell)
    return surface_mesh(values, origin, cell, level, max_faces)


def extract_mesh_as_configured(field: ObjectField, grid: OccupancyGrid, settings, step: float) -> TriMesh:
    """:func:`extract_mesh` with ``eval.mesh``'s settings, for a field marched at ``step``."""
    closing = density_level(settings.closing_opacity, step) if settings.outer_only else None
    return extract_mesh(field, grid, settings.resolution, density_level(settings.level_opacity, step),
                        closing, settings.max_faces, settings.skirt_steps * step)
