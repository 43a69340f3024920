"""The paper's evaluation metrics, one equation a function (paper, Evaluation: "Metrics").

Each takes explicit arrays and is pooled over views by summing its parts first, so that a view
with more object pixels weighs more, as when the metric is taken over all pixels at once:

- :func:`iou`: ``|A and B| / |A or B|`` of the rendered mask (opacity above a threshold) and the
  true one; one convention everywhere: two empty masks agree perfectly (IoU 1);
- :func:`depth_mae`: ``mean |D_rendered - D_true|`` over the pixels both masks call object
  ("correctly categorised areas") where the truth has depth;
- :func:`psnr`: ``-10 log10(MSE)`` of colours in [0, 1].
"""

from __future__ import annotations

import numpy as np


def iou(intersection: int | float, union: int | float) -> float:
    """IoU from pixel counts (pooled: sums over views). An empty union is a perfect match.

    >>> iou(3, 4), iou(0, 0)
    (0.75, 1.0)
    """
    return float(intersection / union) if union else 1.0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boolean masks.

    >>> mask_iou(np.array([True, True, False]), np.array([True, False, False]))
    0.5
    """
    return iou(int(np.logical_and(a, b).sum()), int(np.logical_or(a, b).sum()))


def depth_mae(abs_error_sum: float, pixels: int) -> float:
    """Mean absolute depth error from its parts (pooled: sums over views); NaN without pixels
    (nothing was both rendered and true: no depth to judge).

    >>> depth_mae(0.5, 4), depth_mae(0.0, 0)
    (0.125, nan)
    """
    return abs_error_sum / pixels if pixels else float("nan")


def depth_abs_error(rendered: np.ndarray, true: np.ndarray, pixels: np.ndarray) -> float:
    """``sum |rendered - true|`` over ``pixels`` (bool), in float64.

    >>> depth_abs_error(np.array([1.0, 2.0, 5.0]), np.array([1.5, 2.0, 0.0]), np.array([True, True, False]))
    0.5
    """
    return float(np.abs(rendered[pixels].astype(np.float64) - true[pixels]).sum())


def psnr(squared_error_sum: float, values: int) -> float:
    """PSNR in dB of colours in [0, 1] from the summed squared error over ``values`` entries;
    NaN without values or for a perfect match.

    >>> round(psnr(0.04, 4), 6)  # MSE 0.01
    20.0
    """
    mse = squared_error_sum / values if values else 0.0
    return float(-10 * np.log10(mse)) if mse > 0 else float("nan")
