"""Each object's box, found from the capture itself.

Candidate points of an object are its masked depth pixels back-projected (with depth), or the
structure-from-motion points (without). A candidate is kept only if the *other* views agree that
it belongs to the object: of the views that see it, at least :data:`MIN_AGREEMENT` must label its
pixel with the object. A view sees a point where it lands in front of the camera, inside the
image and, with depth, not behind the surface that view's depth shows; without depth, where the
point's SfM track says the view observed it (a table point behind the object is hidden there,
and would otherwise vote for the object). A mask pixel that leaked onto the far wall lands on the wall in every other view
and is dropped; so are the flying pixels of depth edges. The tight box is the kept points' extent
between the 0.5 % and 99.5 % quantiles per axis, and the loose box grows it as the render stage
does (:func:`objnerf.geometry.loose_box`).

With neither depth nor points, the box is carved from the masks (:func:`carved_box`): the visual
hull of the object's masks on a coarse voxel grid, keeping a voxel where at least
:data:`HULL_AGREEMENT` of the views that see it put it inside the mask, so that one bad mask
does not empty the hull. A box the user gives (``objects.json``) is used as it is, as the paper
used a manually estimated one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from objnerf.dataset import Intrinsics
from objnerf.errors import ObjnerfError
from objnerf.geometry import loose_box, pixel_rays, project

MIN_AGREEMENT = 0.5  # of the views that see a candidate point, the share that must call it the object
MIN_VIEWS = 3  # ... and at least this many views must see it
DEPTH_SLACK = 0.03  # a point this far (relative) behind a view's depth surface is hidden there
TRIM_QUANTILE = 0.005  # per side and axis, of the kept points
POINTS_PER_VIEW = 3000  # masked depth pixels drawn from each view
HULL_AGREEMENT = 0.8  # of the views that see a voxel, the share whose masks must hold it
HULL_CELLS = 64  # voxels along each axis of the carving grid


@dataclass(frozen=True)
class MaskedView:
    intrinsics: Intrinsics
    c2w: np.ndarray  # OpenGL axes, metres once the world is metric
    ids: np.ndarray  # H x W uint16 instance ids
    depth: np.ndarray | None  # H x W z-depth, metres, 0 = unknown
    observed: np.ndarray | None = None  # indices of the SfM points this view observed (their tracks)


@dataclass(frozen=True)
class ObjectBox:
    tight: np.ndarray  # 2 x 3
    loose: np.ndarray  # 2 x 3
    candidates: int
    kept: int
    source: str  # "depth" or "sfm points"


def depth_candidates(views: list[MaskedView], object_id: int, rng: np.random.Generator) -> np.ndarray:
    """Up to :data:`POINTS_PER_VIEW` back-projected masked depth pixels of each view, N x 3."""
    points = []
    for view in views:
        v, u = np.nonzero((view.ids == object_id) & (view.depth > 0))
        if len(v) > POINTS_PER_VIEW:
            pick = rng.choice(len(v), size=POINTS_PER_VIEW, replace=False)
            v, u = v[pick], u[pick]
        k = view.intrinsics
        origins, directions = pixel_rays(view.c2w, k.fl_x, k.fl_y, k.cx, k.cy, u, v)
        points.append(origins + view.depth[v, u, None] * directions)
    return np.concatenate(points) if points else np.zeros((0, 3))


def pixels_of(points: np.ndarray, view: MaskedView) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where each point lands in ``view``: column, row, z-depth, and whether that is in front of
    the camera and inside the image."""
    k = view.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels, z = project(points, view.c2w, k.fl_x, k.fl_y, k.cx, k.cy)
    pixels = np.where(np.isfinite(pixels), pixels, -1.0)
    col, row = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
    return col, row, z, (z > 0) & (col >= 0) & (col < k.w) & (row >= 0) & (row < k.h)


def agreement(points: np.ndarray, views: list[MaskedView], object_id: int) -> tuple[np.ndarray, np.ndarray]:
    """For each point: how many views see it, and how many of those label it ``object_id``."""
    seen = np.zeros(len(points), np.int64)
    agree = np.zeros(len(points), np.int64)
    for view in views:
        col, row, z, in_view = pixels_of(points, view)
        if view.observed is not None:
            in_view &= np.isin(np.arange(len(points)), view.observed)
        inside = np.flatnonzero(in_view)
        if view.depth is not None:
            surface = view.depth[row[inside], col[inside]]
            hidden = (surface > 0) & (z[inside] > surface * (1 + DEPTH_SLACK))
            inside = inside[~hidden]
        seen[inside] += 1
        agree[inside] += view.ids[row[inside], col[inside]] == object_id
    return seen, agree


def object_box(views: list[MaskedView], object_id: int, name: str, sfm_points: np.ndarray | None,
               seed: int = 0) -> ObjectBox:
    """The tight and loose boxes of one object (module docstring)."""
    use_depth = all(view.depth is not None for view in views)
    if use_depth:
        candidates, source = depth_candidates(views, object_id, np.random.default_rng([seed, object_id])), "depth"
    elif sfm_points is not None:
        candidates, source = sfm_points, "sfm points"
    else:
        return carved_box(views, object_id, name)
    seen, agree = agreement(candidates, views, object_id)
    keep = (seen >= MIN_VIEWS) & (agree >= MIN_AGREEMENT * np.maximum(seen, 1))
    kept = candidates[keep]
    if len(kept) < 4:
        raise ObjnerfError("instances", f"object {name!r} (id {object_id}): only {len(kept)} of {len(candidates)} "
                           f"{source} land in its masks in {MIN_VIEWS} or more views; check its masks and poses")
    tight = np.quantile(kept, [TRIM_QUANTILE, 1 - TRIM_QUANTILE], axis=0)
    tight[1] = np.maximum(tight[1], tight[0] + 1e-6)  # a flat object still gets a box
    return ObjectBox(tight=tight, loose=loose_box(tight), candidates=len(candidates), kept=len(kept), source=source)


def mask_rays(views: list[MaskedView], object_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each view whose mask holds the object: the ray through the mask's centroid (origin,
    unit direction) and the mask's angular radius (the largest angle from that ray to a mask pixel)."""
    origins, directions, radii = [], [], []
    for view in views:
        v, u = np.nonzero(view.ids == object_id)
        if len(v) == 0:
            continue
        k = view.intrinsics
        o, d = pixel_rays(view.c2w, k.fl_x, k.fl_y, k.cx, k.cy, np.array([u.mean(), *u]), np.array([v.mean(), *v]))
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        origins.append(o[0])
        directions.append(d[0])
        radii.append(np.arccos(np.clip(d[1:] @ d[0], -1.0, 1.0)).max())
    return np.array(origins), np.array(directions), np.array(radii)


def nearest_point_to_rays(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The point with the least summed squared distance to the rays: ``sum_i (I - d_i d_i^T)``
    ``x = sum_i (I - d_i d_i^T) o_i``.

    >>> nearest_point_to_rays(np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.array([[0.0, 1, 0], [0.0, 0, 1]]))
    array([0.5, 0. , 0. ])
    """
    projectors = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    return np.linalg.lstsq(projectors.sum(0), (projectors @ origins[:, :, None]).sum(0)[:, 0], rcond=None)[0]


def carved_box(views: list[MaskedView], object_id: int, name: str) -> ObjectBox:
    """The object's box from its masks alone (module docstring). The grid is centred where the
    rays through the masks' centroids pass nearest, and spans twice the largest extent any view's
    mask allows at that distance."""
    origins, directions, radii = mask_rays(views, object_id)
    if len(origins) < MIN_VIEWS:
        raise ObjnerfError("instances", f"object {name!r} (id {object_id}): in the masks of {len(origins)} training "
                           f"views; a box from masks alone needs {MIN_VIEWS}")
    centre = nearest_point_to_rays(origins, directions)
    half = 2.0 * float((np.linalg.norm(centre - origins, axis=1) * np.tan(np.minimum(radii, 1.2))).max())
    for _ in range(3):  # a hull that touches the grid's side may be cut off: carve again, twice as wide
        axis = np.linspace(-half, half, HULL_CELLS)
        voxels = centre + np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
        keep = hull(voxels, views, object_id)
        if not keep.any():
            raise ObjnerfError("instances", f"object {name!r} (id {object_id}): no voxel lies inside its masks in "
                               f"{HULL_AGREEMENT:.0%} of the views that see it; check its masks and poses")
        index = np.stack(np.unravel_index(np.flatnonzero(keep), (HULL_CELLS,) * 3), axis=-1)
        if index.min() > 0 and index.max() < HULL_CELLS - 1:
            break
        half *= 2.0
    kept = voxels[keep]
    step = axis[1] - axis[0]
    tight = np.stack([kept.min(axis=0) - step / 2, kept.max(axis=0) + step / 2])
    return ObjectBox(tight=tight, loose=loose_box(tight), candidates=len(voxels), kept=len(kept), source="masks (visual hull)")


def hull(voxels: np.ndarray, views: list[MaskedView], object_id: int) -> np.ndarray:
    """Which voxels (N x 3) at least :data:`MIN_VIEWS` views see and at least
    :data:`HULL_AGREEMENT` of those put inside the object's mask."""
    seen = np.zeros(len(voxels), np.int64)
    inside = np.zeros(len(voxels), np.int64)
    for view in views:
        col, row, _, in_view = pixels_of(voxels, view)
        in_view = np.flatnonzero(in_view)
        seen[in_view] += 1
        inside[in_view] += view.ids[row[in_view], col[in_view]] == object_id
    return (seen >= MIN_VIEWS) & (inside >= HULL_AGREEMENT * np.maximum(seen, 1))
