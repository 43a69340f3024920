"""Is the capture's world metric? Checked against its depth maps.

Structure from motion fixes a world only up to scale. Depth maps are in metres (after
``depth_scale``), so they fix it: scale the camera centres by ``s``, back-project view ``i``'s
depth, and view ``j``'s depth agrees only at the true ``s``::

    X = s * C_i + d_i * ray_i          (the point view i sees, in the scaled world)
    z_j(X) = depth of X in view j      (view j's camera at s * C_j)
    inlier  <=>  |z_j(X) - d_j(pixel of X)| < tolerance * d_j     (3 %, then 0.5 %)

:func:`metric_scale` returns the ``s`` with the most inliers over pairs of neighbouring views:
first on a coarse log grid over six orders of magnitude, then finely around the best. Poses
with no baseline (a camera that only turns) cannot fix a scale; the result then says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from objnerf.dataset import Intrinsics
from objnerf.geometry import pixel_rays, project

COARSE_TOLERANCE = 0.03  # relative depth agreement counted as an inlier on the coarse grid ...
FINE_TOLERANCE = 0.005  # ... and on the fine one, where it sets how sharp the best scale is
MIN_INLIER_FRACTION = 0.2  # below this at the best scale (fine tolerance), the depth confirms no scale
SAMPLES_PER_PAIR = 2000
MAX_PAIRS = 40


@dataclass(frozen=True)
class DepthView:
    intrinsics: Intrinsics
    c2w: np.ndarray  # OpenGL axes, the capture's units
    depth: np.ndarray  # H x W z-depth in metres, 0 = unknown


@dataclass(frozen=True)
class ScaleCheck:
    scale: float  # metres per capture unit (multiply the camera centres by it)
    inlier_fraction: float  # of the sampled depth pixels, at that scale
    inlier_fraction_unscaled: float  # ... and at scale 1, for the report
    confirmed: bool  # the depth agreed with some scale (else keep 1 and say so)


def neighbour_pairs(views: list[DepthView]) -> list[tuple[int, int]]:
    """Each view with the other view whose camera is nearest (by centre, then viewing direction),
    at most :data:`MAX_PAIRS` of them evenly spread."""
    centres = np.array([v.c2w[:3, 3] for v in views])
    forward = np.array([-v.c2w[:3, 2] for v in views])
    spread = max(float(np.ptp(centres, axis=0).max()), 1e-12)
    distance = np.linalg.norm(centres[:, None] - centres[None], axis=-1) / spread
    distance += 0.5 * (1.0 - forward @ forward.T)  # prefer views that look the same way
    np.fill_diagonal(distance, np.inf)
    chosen = np.unique(np.linspace(0, len(views) - 1, min(MAX_PAIRS, len(views))).round().astype(int))
    return [(int(i), int(np.argmin(distance[i]))) for i in chosen]


def inlier_counts(first: DepthView, second: DepthView, scales: np.ndarray, tolerance: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """For each candidate scale, how many of ``first``'s sampled depth pixels ``second`` confirms."""
    v, u = np.nonzero(first.depth > 0)
    if len(v) == 0:
        return np.zeros(len(scales)), 0
    pick = rng.choice(len(v), size=min(SAMPLES_PER_PAIR, len(v)), replace=False)
    v, u = v[pick], u[pick]
    k = first.intrinsics
    _, directions = pixel_rays(first.c2w, k.fl_x, k.fl_y, k.cx, k.cy, u, v)
    offsets = first.depth[v, u, None] * directions  # from the camera centre, already metric
    counts = np.zeros(len(scales))
    t = second.intrinsics
    for index, s in enumerate(scales):
        c2w = second.c2w.copy()
        c2w[:3, 3] *= s
        with np.errstate(divide="ignore", invalid="ignore"):  # points at z = 0 project nowhere
            pixels, z = project(s * first.c2w[:3, 3] + offsets, c2w, t.fl_x, t.fl_y, t.cx, t.cy)
        pixels = np.where(np.isfinite(pixels), pixels, -1.0)
        col, row = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
        inside = (z > 0) & (col >= 0) & (col < t.w) & (row >= 0) & (row < t.h)
        observed = second.depth[row[inside], col[inside]]
        counts[index] = np.count_nonzero((observed > 0) & (np.abs(z[inside] - observed) < tolerance * observed))
    return counts, len(v)


def metric_scale(views: list[DepthView], seed: int = 0) -> ScaleCheck:
    """The factor that makes the capture's world agree with its depth maps (module docstring)."""
    pairs = neighbour_pairs(views)

    def inlier_fraction(scales: np.ndarray, tolerance: float) -> np.ndarray:
        rng = np.random.default_rng(seed)  # the same pixels for every candidate
        total, sampled = np.zeros(len(scales)), 0
        for i, j in pairs:
            counts, n = inlier_counts(views[i], views[j], scales, tolerance, rng)
            total += counts
            sampled += n
        return total / max(sampled, 1)

    coarse = np.exp(np.arange(np.log(1e-3), np.log(1e3), np.log(1.03)))
    best = coarse[np.argmax(inlier_fraction(coarse, COARSE_TOLERANCE))]
    fine = best * np.exp(np.linspace(np.log(0.96), np.log(1.04), 81))
    fractions = inlier_fraction(np.append(fine, 1.0), FINE_TOLERANCE)
    top = np.flatnonzero(fractions[:-1] >= fractions[:-1].max() - 1e-12)
    scale = float(np.exp(np.log(fine[top]).mean()))  # the middle of the plateau of best scales
    best_fraction = float(fractions[:-1].max())
    return ScaleCheck(scale=scale, inlier_fraction=best_fraction, inlier_fraction_unscaled=float(fractions[-1]),
                      confirmed=best_fraction >= MIN_INLIER_FRACTION)
