"""Evaluation of a trained object field (CONTRACT.md, "Training run folder").

- ``iou``: the rendered mask (opacity > 0.5) against the true instance mask, pooled over the
  evaluation views (sum of intersections over sum of unions);
- ``depth_mae_cm``: mean |rendered z-depth - true z-depth| over the pixels both masks call
  object, pooled over the views;
- ``psnr``: of the rendered colour inside the true mask.

Rendered z-depth is the expected termination distance given the ray terminates,
``(sum w_i t_i / sum w_i) cos(theta)``, where ``theta`` is the angle between the ray and the
camera's axis: that is what a z-depth map holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from objnerf import io
from objnerf.dataset import Intrinsics
from objnerf.train.field import ObjectField
from objnerf.train.rays import camera_directions, intersect_aabb, world_rays
from objnerf.train.render import OccupancyGrid, render_rays

OPACITY_THRESHOLD = 0.5


@dataclass
class RenderedView:
    colour: np.ndarray  # H x W x 3 in [0, 1], over black
    opacity: np.ndarray  # H x W float32
    depth_z: np.ndarray  # H x W float32 metres, 0 where nothing was rendered


@torch.no_grad()
def render_view(field: ObjectField, grid: OccupancyGrid, c2w: torch.Tensor, intrinsics: Intrinsics,
                step: float, max_samples: int, chunk: int = 8192) -> RenderedView:
    device = field.aabb.device
    h, w = intrinsics.h, intrinsics.w
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                          torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    dirs = camera_directions(u.reshape(-1), v.reshape(-1), intrinsics.fl_x, intrinsics.fl_y, intrinsics.cx, intrinsics.cy)
    origins, directions, cos_theta = world_rays(c2w.float(), dirs)
    t_near, t_far = intersect_aabb(origins, directions, field.aabb)
    hits = torch.isfinite(t_near).nonzero(as_tuple=True)[0]
    colour = torch.zeros(h * w, 3, device=device)
    opacity = torch.zeros(h * w, device=device)
    depth = torch.zeros(h * w, device=device)
    black = torch.zeros(1, 3, device=device)
    for start in range(0, len(hits), chunk):
        rays = hits[start:start + chunk]
        out = render_rays(field, origins[rays], directions[rays], t_near[rays], t_far[rays], grid, step,
                          max_samples, background=black.expand(len(rays), 3))
        colour[rays] = out.colour
        opacity[rays] = out.opacity
        depth[rays] = torch.where(out.opacity > 1e-6, out.depth / out.opacity.clamp(min=1e-6), torch.zeros_like(out.depth))
    depth_z = depth * cos_theta
    return RenderedView(colour=colour.reshape(h, w, 3).clamp(0, 1).cpu().numpy(),
                        opacity=opacity.reshape(h, w).clamp(0, 1).cpu().numpy().astype(np.float32),
                        depth_z=depth_z.reshape(h, w).cpu().numpy().astype(np.float32))


@dataclass
class ViewScores:
    intersection: int
    union: int
    abs_depth_error_sum: float
    depth_pixels: int
    squared_colour_error_sum: float
    colour_values: int


def score_view(view: RenderedView, true_mask: np.ndarray, true_depth: np.ndarray | None, true_rgb: np.ndarray) -> ViewScores:
    rendered = view.opacity > OPACITY_THRESHOLD
    both = rendered & true_mask
    depth_pixels = both & (true_depth > 0) if true_depth is not None else np.zeros_like(both)
    abs_error = float(np.abs(view.depth_z[depth_pixels].astype(np.float64) - true_depth[depth_pixels]).sum()) \
        if true_depth is not None else 0.0
    colour_error = (view.colour[true_mask].astype(np.float64) - true_rgb[true_mask] / 255.0) ** 2
    return ViewScores(intersection=int(both.sum()), union=int((rendered | true_mask).sum()),
                      abs_depth_error_sum=abs_error, depth_pixels=int(depth_pixels.sum()),
                      squared_colour_error_sum=float(colour_error.sum()), colour_values=int(colour_error.size))


def pooled_metrics(scores: list[ViewScores]) -> dict[str, float]:
    intersection = sum(s.intersection for s in scores)
    union = sum(s.union for s in scores)
    depth_pixels = sum(s.depth_pixels for s in scores)
    colour_values = sum(s.colour_values for s in scores)
    mse = sum(s.squared_colour_error_sum for s in scores) / max(colour_values, 1)
    return {
        "iou": intersection / union if union else float("nan"),
        "depth_mae_cm": 100 * sum(s.abs_depth_error_sum for s in scores) / depth_pixels if depth_pixels else float("nan"),
        "psnr": float(-10 * np.log10(mse)) if colour_values and mse > 0 else float("nan"),
    }


def write_previews(folder: Path, name: str, view: RenderedView, true_mask: np.ndarray) -> None:
    """Colour, depth (near bright), and the silhouette over the truth: white where both say
    object, red where only the NeRF does, blue where only the truth does (the paper's Fig. 1)."""
    io.write_rgb(folder / f"{name}_colour.png", np.round(view.colour * 255).astype(np.uint8))
    depth = view.depth_z
    shown = depth > 0
    grey = np.zeros(depth.shape, np.uint8)
    if shown.any():
        near, far = np.percentile(depth[shown], [1, 99])
        grey[shown] = np.round(255 * (1 - np.clip((depth[shown] - near) / max(far - near, 1e-6), 0, 1)) * 0.8 + 51).astype(np.uint8)
    io.write_rgb(folder / f"{name}_depth.png", np.repeat(grey[..., None], 3, axis=2))
    rendered = view.opacity > OPACITY_THRESHOLD
    overlay = np.zeros(depth.shape + (3,), np.uint8)
    overlay[rendered & true_mask] = (255, 255, 255)
    overlay[rendered & ~true_mask] = (230, 40, 40)
    overlay[~rendered & true_mask] = (40, 90, 230)
    io.write_rgb(folder / f"{name}_silhouette.png", overlay)
