"""The paper's instance-mask noise: circular patches on the boundary until IoU ~ target.

For one object in one frame, repeat: pick a point of the current mask's boundary, and with equal
probability add or remove a disc there (radius a random fraction of the object's equivalent
radius ``sqrt(area / pi)``, so big objects get big patches); keep the patch unless it takes the
IoU with the true mask below ``target - tolerance``, in which case undo it and try smaller ones.
Stop when ``|IoU - target| <= tolerance``.

Several objects share one instance map. A patch of one object only adds pixels that no object
owns in the truth and that no earlier object's patches took, and it only removes its own pixels,
so one object's noise never changes another's IoU.
"""

from __future__ import annotations

import cv2
import numpy as np

MIN_RADIUS_FRACTION, MAX_RADIUS_FRACTION = 0.05, 0.25
MAX_PATCHES = 20000


def boundary_points(mask: np.ndarray) -> np.ndarray:
    """(row, col) of mask pixels with a 4-neighbour outside the mask."""
    eroded = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0)
    return np.argwhere(mask & ~eroded.astype(bool))


def disc(shape: tuple[int, int], centre: tuple[int, int], radius: float) -> tuple[slice, slice, np.ndarray]:
    """The window of ``shape`` around a disc and the disc's pixels inside it."""
    r0, c0 = centre
    reach = int(np.ceil(radius))
    rows = slice(max(0, r0 - reach), min(shape[0], r0 + reach + 1))
    cols = slice(max(0, c0 - reach), min(shape[1], c0 + reach + 1))
    rr, cc = np.ogrid[rows, cols]
    return rows, cols, (rr - r0) ** 2 + (cc - c0) ** 2 <= radius**2


def corrupt_mask(truth: np.ndarray, free: np.ndarray, target_iou: float, tolerance: float,
                 rng: np.random.Generator) -> np.ndarray:
    """A noisy version of the boolean mask ``truth`` with IoU within ``tolerance`` of the target.

    ``free``: pixels the mask may grow into (nobody else's). The IoU is tracked incrementally:
    adding a pixel inside the truth raises the intersection, outside it raises the union; removing
    does the reverse.
    """
    if target_iou >= 1.0 - tolerance:
        return truth.copy()
    mask = truth.copy()
    intersection = union = int(truth.sum())
    base_radius = np.sqrt(union / np.pi)
    shrink = 1.0  # patch sizes shrink after overshooting, so the process lands in the band
    for _ in range(MAX_PATCHES):
        if abs(intersection / union - target_iou) <= tolerance:
            return mask
        edge = boundary_points(mask)
        if len(edge) == 0:
            break
        r0, c0 = edge[rng.integers(len(edge))]
        radius = max(1.0, shrink * base_radius * rng.uniform(MIN_RADIUS_FRACTION, MAX_RADIUS_FRACTION))
        add = rng.random() < 0.5
        rows, cols, inside = disc(mask.shape, (int(r0), int(c0)), radius)
        window, window_truth = mask[rows, cols], truth[rows, cols]
        if add:
            changed = inside & ~window & free[rows, cols]
            gain_i, gain_u = int((changed & window_truth).sum()), int((changed & ~window_truth).sum())
        else:
            changed = inside & window
            gain_i, gain_u = -int((changed & window_truth).sum()), -int((changed & ~window_truth).sum())
        new_i, new_u = intersection + gain_i, union + gain_u
        if new_u == 0 or new_i / new_u < target_iou - tolerance:
            shrink = max(shrink * 0.7, 0.02)
            continue
        window[changed] = add
        intersection, union = new_i, new_u
    raise RuntimeError(f"mask noise did not reach IoU {target_iou} +- {tolerance} (at {intersection / union:.3f})")


def corrupt_instances(ids: np.ndarray, object_ids: list[int], target_iou: float, tolerance: float,
                      min_pixels: int, rng: np.random.Generator) -> np.ndarray:
    """A noisy instance map: every object with at least ``min_pixels`` visible pixels corrupted
    to the target IoU (others left as they are); objects handled in ``object_ids`` order."""
    noisy = ids.copy()
    free = ids == 0  # background pixels nobody has claimed yet
    for obj_id in object_ids:
        truth = ids == obj_id
        if truth.sum() < min_pixels:
            continue
        mask = corrupt_mask(truth, free, target_iou, tolerance, rng)
        noisy[truth & ~mask] = 0
        grown = mask & ~truth
        noisy[grown] = obj_id
        free &= ~grown
    return noisy
