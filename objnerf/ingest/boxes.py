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


def agreement(points: np.ndarray, views: list[MaskedView], object_id: int) -> tuple[np.ndarray, np.ndarray]:
    """For each point: how many views see it, and how many of those label it ``object_id``."""
    seen = np.zeros(len(points), np.int64)
    agree = np.zeros(len(points), np.int64)
    for view in views:
        k = view.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels, z = project(points, view.c2w, k.fl_x, k.fl_y, k.cx, k.cy)
        pixels = np.where(np.isfinite(pixels), pixels, -1.0)
        col, row = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
        in_view = (z > 0) & (col >= 0) & (col < k.w) & (row >= 0) & (row < k.h)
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
        raise ObjnerfError("depths", f"object {name!r}: without depth maps or structure-from-motion points "
                           "there is nothing to find its box from (give depths=, or a model with points)")
    seen, agree = agreement(candidates, views, object_id)
    keep = (seen >= MIN_VIEWS) & (agree >= MIN_AGREEMENT * np.maximum(seen, 1))
    kept = candidates[keep]
    if len(kept) < 4:
        raise ObjnerfError("instances", f"object {name!r} (id {object_id}): only {len(kept)} of {len(candidates)} "
                           f"{source} land in its masks in {MIN_VIEWS} or more views; check its masks and poses")
    tight = np.quantile(kept, [TRIM_QUANTILE, 1 - TRIM_QUANTILE], axis=0)
    tight[1] = np.maximum(tight[1], tight[0] + 1e-6)  # a flat object still gets a box
    return ObjectBox(tight=tight, loose=loose_box(tight), candidates=len(candidates), kept=len(kept), source=source)
