"""Evaluation of a trained object field (docs/interface.md, "Training run folder").

- ``iou``: the rendered mask (opacity > ``eval.opacity_threshold``, 0.5) against the true
  mask, pooled over the evaluation views (sum of intersections over sum of unions);
- ``depth_mae_cm``: mean |rendered z-depth - true z-depth| over the pixels both masks call
  object, pooled over the views;
- ``psnr``: of the rendered colour inside the true mask, where the image shows the object.

The equations are :mod:`objnerf.evaluation.image`. The true mask and depth of a view are the object's
amodal truth where the frame has one (``gt_amodal``), else the instance map and depth map. Without
amodal truth, the pixels where another object may hide this one (the masked region ``R_m``, by
the rule training uses, :func:`occluded_region`) say nothing about it, and every metric leaves
them out (``eval.occluded: leave_out``; ``score`` counts them, as the visible mask says).

Rendered z-depth is the expected termination distance given the ray terminates,
``(sum w_i t_i / sum w_i) cos(theta)``, where ``theta`` is the angle between the ray and the
camera's axis: that is what a z-depth map holds. The paper's ``D_hat = sum w_i t_i`` is not
divided by the opacity ``O = sum w_i``; it is reported too (``depth_mae_cm_unnormalised``). We
score the normalised one because depth is scored only where ``O > 0.5``, and there the
unnormalised depth is pulled towards the camera by the missing ``(1 - O) t_mean``: a pixel of
opacity 0.9 at 0.6 m reads 6 cm too near. Where ``O`` is near 1 the two agree (README).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from omegaconf import DictConfig
from tqdm import tqdm

from objnerf import io
from objnerf.dataset import Dataset, Frame, Intrinsics, SceneObject
from objnerf.evaluation import image as metrics
from objnerf.evaluation.poses import aligned_pose_error_summary, pose_error_summary
from objnerf.train.engine.data import box_window, pixel_regions
from objnerf.train.engine.rays import MASKED, camera_directions, intersect_aabb, se3_exp, world_rays
from objnerf.train.field.nerf import ObjectField
from objnerf.train.renderer import render_rays
from objnerf.train.sampling.occupancy import OccupancyGrid
from objnerf.train.sampling.termination import ROUNDS_BELOW_KEPT_SHARE

if TYPE_CHECKING:
    from objnerf.train.engine.trainer import Trainer


@dataclass
class RenderedView:
    colour: np.ndarray  # H x W x 3 in [0, 1], over black
    opacity: np.ndarray  # H x W float32
    depth_z: np.ndarray  # H x W float32 metres, 0 where nothing was rendered
    depth_z_unnormalised: np.ndarray  # H x W float32: the paper's (sum w_i t_i) cos(theta), not divided by opacity


@torch.no_grad()
def render_view(field: ObjectField, grid: OccupancyGrid, c2w: torch.Tensor, intrinsics: Intrinsics,
                step: float, max_samples: int, early_stop_transmittance: float, chunk: int = 8192,
                in_rounds: bool | None = None, whole_image: bool = False) -> RenderedView:
    """Every pixel of one view, ``chunk`` rays at a time. ``in_rounds``: whether early
    termination evaluates in rounds (``termination.terminate_early_in_rounds``: the same samples kept,
    fewer evaluated; a trained field keeps about a third of its marched samples, and the bench's
    cup renders its views in 30 to 40 % less time); None decides as training does, each chunk by
    the one before: in rounds after a chunk that kept under ``ROUNDS_BELOW_KEPT_SHARE`` of its
    marched samples.

    Rays are cast only in the window of pixels that can meet the field's box
    (:func:`~objnerf.train.engine.data.box_window`); every other pixel renders nothing, as its ray
    would miss the box. ``whole_image``: cast every pixel's ray (the same view: a test checks).
    """
    device = field.aabb.device
    h, w = intrinsics.h, intrinsics.w
    if whole_image:
        rows, cols = slice(0, h), slice(0, w)
    else:
        rows, cols = box_window(field.aabb.double().cpu().numpy(), c2w.double().cpu().numpy(), intrinsics)
    v, u = torch.meshgrid(torch.arange(rows.start, rows.stop, device=device),
                          torch.arange(cols.start, cols.stop, device=device), indexing="ij")
    pixels = (v * w + u).reshape(-1)  # row-major, as the image: the chunks are the whole image's
    dirs = camera_directions(u.reshape(-1).float(), v.reshape(-1).float(), intrinsics.fl_x, intrinsics.fl_y,
                             intrinsics.cx, intrinsics.cy)
    origins, directions, cos_theta = world_rays(c2w.float(), dirs)
    t_near, t_far = intersect_aabb(origins, directions, field.aabb)
    hits = torch.isfinite(t_near).nonzero(as_tuple=True)[0]
    colour = torch.zeros(h * w, 3, device=device)
    opacity = torch.zeros(h * w, device=device)
    depth_z = torch.zeros(h * w, device=device)
    depth_z_unnormalised = torch.zeros(h * w, device=device)
    black = torch.zeros(1, 3, device=device)
    rounds_now = bool(in_rounds)
    for start in range(0, len(hits), chunk):
        rays = hits[start:start + chunk]
        out = render_rays(field, origins[rays], directions[rays], t_near[rays], t_far[rays], grid, step,
                          max_samples, background=black.expand(len(rays), 3), early_stop_transmittance=early_stop_transmittance,
                          terminate_in_rounds=rounds_now)
        if in_rounds is None:
            rounds_now = out.n_samples < ROUNDS_BELOW_KEPT_SHARE * out.n_marched
        at = pixels[rays]
        colour[at] = out.colour
        opacity[at] = out.opacity
        depth = torch.where(out.opacity > 1e-6, out.depth / out.opacity.clamp(min=1e-6), torch.zeros_like(out.depth))
        depth_z[at] = depth * cos_theta[rays]
        depth_z_unnormalised[at] = out.depth * cos_theta[rays]
    return RenderedView(colour=colour.reshape(h, w, 3).clamp(0, 1).cpu().numpy(),
                        opacity=opacity.reshape(h, w).clamp(0, 1).cpu().numpy().astype(np.float32),
                        depth_z=depth_z.reshape(h, w).cpu().numpy().astype(np.float32),
                        depth_z_unnormalised=depth_z_unnormalised.reshape(h, w).cpu().numpy().astype(np.float32))


@dataclass
class ViewScores:
    intersection: int
    union: int
    abs_depth_error_sum: float
    abs_depth_error_unnormalised_sum: float  # the same pixels, the paper's unnormalised depth
    depth_pixels: int
    squared_colour_error_sum: float
    colour_values: int


def score_view(view: RenderedView, true_mask: np.ndarray, true_depth: np.ndarray | None, true_rgb: np.ndarray,
               opacity_threshold: float, visible: np.ndarray | None = None, left_out: np.ndarray | None = None) -> ViewScores:
    """The parts of every metric in one view (summed over views by :func:`pooled_metrics`).
    ``visible``: where the image shows the object (its colour truth); PSNR is taken over
    ``true_mask & visible``, since where another object hides it the image holds that object's
    colour. None: all of ``true_mask``. ``left_out``: pixels no metric counts (None: none)."""
    rendered = view.opacity > opacity_threshold
    if left_out is not None:
        rendered, true_mask = rendered & ~left_out, true_mask & ~left_out
    both = rendered & true_mask
    depth_pixels = both & (true_depth > 0) if true_depth is not None else np.zeros_like(both)
    abs_error = metrics.depth_abs_error(view.depth_z, true_depth, depth_pixels) if true_depth is not None else 0.0
    abs_error_unnormalised = (metrics.depth_abs_error(view.depth_z_unnormalised, true_depth, depth_pixels)
                              if true_depth is not None else 0.0)
    coloured = true_mask if visible is None else true_mask & visible
    colour_error = (view.colour[coloured].astype(np.float64) - true_rgb[coloured] / 255.0) ** 2
    return ViewScores(intersection=int(both.sum()), union=int((rendered | true_mask).sum()),
                      abs_depth_error_sum=abs_error, abs_depth_error_unnormalised_sum=abs_error_unnormalised,
                      depth_pixels=int(depth_pixels.sum()),
                      squared_colour_error_sum=float(colour_error.sum()), colour_values=int(colour_error.size))


def pooled_metrics(scores: list[ViewScores]) -> dict[str, float]:
    def total(name: str) -> float:
        return sum(getattr(s, name) for s in scores)

    return {
        "iou": metrics.iou(total("intersection"), total("union")),
        "depth_mae_cm": 100 * metrics.depth_mae(total("abs_depth_error_sum"), int(total("depth_pixels"))),
        "depth_mae_cm_unnormalised": 100 * metrics.depth_mae(total("abs_depth_error_unnormalised_sum"), int(total("depth_pixels"))),
        "psnr": metrics.psnr(total("squared_colour_error_sum"), int(total("colour_values"))),
    }


def write_previews(folder: Path, name: str, view: RenderedView, true_mask: np.ndarray, opacity_threshold: float,
                   left_out: np.ndarray | None = None) -> None:
    """Colour, depth (near bright), and the silhouette over the truth: white where both say
    object, red where only the NeRF does, blue where only the truth does (the paper's Fig. 1),
    grey where nothing is scored (``left_out``)."""
    io.write_rgb(folder / f"{name}_colour.png", np.round(view.colour * 255).astype(np.uint8))
    depth = view.depth_z
    shown = depth > 0
    grey = np.zeros(depth.shape, np.uint8)
    if shown.any():
        near, far = np.percentile(depth[shown], [1, 99])
        grey[shown] = np.round(255 * (1 - np.clip((depth[shown] - near) / max(far - near, 1e-6), 0, 1)) * 0.8 + 51).astype(np.uint8)
    io.write_rgb(folder / f"{name}_depth.png", np.repeat(grey[..., None], 3, axis=2))
    rendered = view.opacity > opacity_threshold
    overlay = np.zeros(depth.shape + (3,), np.uint8)
    overlay[rendered & true_mask] = (255, 255, 255)
    overlay[rendered & ~true_mask] = (230, 40, 40)
    overlay[~rendered & true_mask] = (40, 90, 230)
    if left_out is not None:
        overlay[left_out] = (110, 110, 110)
    io.write_rgb(folder / f"{name}_silhouette.png", overlay)


def evaluation_truth(dataset: Dataset, frame: Frame, target: SceneObject,
                     amodal: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """The object's true mask and z-depth (metres) in ``frame``: its amodal truth where the frame
    has one and ``amodal`` is set (the object alone, as its NeRF renders it: another object in
    front hides nothing), else the instance map and the depth map of the scene."""
    truth = frame.gt_amodal.get(target.id) if amodal else None
    if truth is not None:
        return io.read_mask(truth.mask_path), io.read_depth(truth.depth_path)
    true_mask = io.read_instances(frame.gt_instance_path) == target.id
    if frame.depth_path is None:
        return true_mask, None
    return true_mask, io.read_depth(frame.depth_path) * dataset.depth_unit_scale_factor


def occluded_region(dataset: Dataset, frame: Frame, target: SceneObject, c2w: np.ndarray) -> np.ndarray:
    """The frame's masked region ``R_m`` for ``target`` (H x W bool), seen from ``c2w``: pixels of
    another object whose box the ray meets before the target's, which may hide the target
    (:func:`~objnerf.train.engine.rays.assign_regions`, as training builds it), in the frame's
    true instance map."""
    ids = io.read_instances(frame.gt_instance_path).astype(np.int64)
    return pixel_regions(ids, np.asarray(c2w, dtype=np.float64), dataset.intrinsics, target, dataset.objects) == MASKED


TRUTH_AMODAL, TRUTH_VISIBLE_LEFT_OUT, TRUTH_VISIBLE = "amodal", "visible, occluded left out", "visible"  # metrics.json's eval_truth


def view_pose(cfg: DictConfig, frame: Frame, final_poses: np.ndarray, train_index: dict[str, int]) -> np.ndarray:
    """Where an evaluation view is rendered from. A training view: the pose the model ends with
    (poses may drift as a whole, paper Sec. V-C). A test view: its estimated pose
    (``transform_matrix``, ``eval.test_poses=estimated``) or its true one (``ground_truth``)."""
    if cfg.eval.split == "train":
        return final_poses[train_index[frame.name]]
    return frame.transform_matrix if cfg.eval.test_poses == "estimated" else frame.gt_transform_matrix


def evaluate_run(cfg: DictConfig, trainer: "Trainer", staging: Path) -> dict:
    """Render every evaluation view into ``staging/renders`` and score it (module docstring),
    with the pose errors before and after training."""
    setup = trainer.setup
    # in float64, so that poses which were not optimised come back exactly as they went in
    initial = np.stack([f.transform_matrix for f in setup.train_frames])
    final_poses = initial @ se3_exp(trainer.poses.twist.detach().cpu().double()).numpy()
    renders = staging / "renders"
    renders.mkdir(parents=True, exist_ok=True)
    scores, truth, masked_pixels = [], {}, 0
    train_index = {frame.name: i for i, frame in enumerate(setup.train_frames)}
    for n, frame in enumerate(tqdm(setup.eval_frames, desc="evaluate", unit="view", dynamic_ncols=True)):
        c2w = view_pose(cfg, frame, final_poses, train_index)
        view = render_view(trainer.field, trainer.grid, torch.from_numpy(c2w).float().to(trainer.device),
                           setup.dataset.intrinsics, setup.step, setup.max_samples, cfg.train.early_stop_transmittance,
                           in_rounds=trainer.terminate_in_rounds)  # as the last training step decided
        true_mask, true_depth = evaluation_truth(setup.dataset, frame, setup.target, cfg.eval.amodal)
        visible = io.read_instances(frame.gt_instance_path) == setup.target.id
        left_out = None
        if cfg.eval.amodal and setup.target.id in frame.gt_amodal:
            truth[frame.name] = TRUTH_AMODAL
        elif cfg.eval.occluded == "leave_out":
            left_out = occluded_region(setup.dataset, frame, setup.target, c2w)
            truth[frame.name] = TRUTH_VISIBLE_LEFT_OUT
            masked_pixels += int(left_out.sum())
        else:
            truth[frame.name] = TRUTH_VISIBLE
        scores.append(score_view(view, true_mask, true_depth, io.read_rgb(frame.image_path), cfg.eval.opacity_threshold,
                                 visible, left_out))
        np.save(renders / f"{frame.name}_depth.npy", view.depth_z)
        np.save(renders / f"{frame.name}_opacity.npy", view.opacity)
        if n < cfg.eval.previews:
            write_previews(renders, frame.name, view, true_mask, cfg.eval.opacity_threshold, left_out)
    result = pooled_metrics(scores)
    result.update(eval_masked_pixels=masked_pixels, eval_truth=truth)
    truth = np.stack([f.gt_transform_matrix for f in setup.train_frames])
    for when, poses in (("init", initial), ("final", final_poses)):
        # raw, and after the rigid motion that best aligns them: a drift of every pose together
        # moves the object with the cameras and costs it nothing
        for suffix, summary in (("", pose_error_summary), ("_aligned", aligned_pose_error_summary)):
            errors = summary(poses, truth)
            result[f"pose_rot_err_deg_{when}{suffix}"] = errors["rot_err_deg_mean"]
            result[f"pose_trans_err_cm_{when}{suffix}"] = errors["trans_err_cm_mean"]
    return result


FSCORE_THRESHOLDS_M = {"fscore_5mm": 0.005, "fscore_1cm": 0.01}  # docs/interface.md's metric names


def evaluate_surface(cfg: DictConfig, trainer: "Trainer", staging: Path) -> dict:
    """Extract the field's surface into ``staging/mesh.ply`` (``objnerf/evaluation/extract.py``) and,
    where the dataset has the object's true mesh, score it (``objnerf/evaluation/surface.py``): against the
    part of the true surface that some training view sees, by the true poses, masks and depth."""
    from objnerf.evaluation.extract import extract_mesh_as_configured
    from objnerf.evaluation.surface import surface_metrics
    from objnerf.mesh import read_mesh, write_ply

    settings, setup = cfg.eval.mesh, trainer.setup
    mesh = extract_mesh_as_configured(trainer.field, trainer.grid, settings, setup.step)
    write_ply(staging / "mesh.ply", mesh)
    result: dict = {"mesh_vertices": len(mesh.vertices), "mesh_faces": len(mesh.faces)}
    if setup.target.mesh_path is None:
        return result
    result.update(surface_metrics(mesh, read_mesh(setup.target.mesh_path), seen_by_training_views(setup, settings.visibility_tolerance_m),
                                  settings.samples, cfg.seed, FSCORE_THRESHOLDS_M))
    return result


def seen_by_training_views(setup, tolerance_m: float):
    """``points -> bool mask``: which points of the true surface some training view sees, by its
    true pose, instance map and depth (:func:`objnerf.evaluation.surface.observed`); every point where the
    views have no depth to tell."""
    from objnerf.evaluation.surface import observed

    if any(frame.depth_path is None for frame in setup.train_frames):
        return lambda points: np.ones(len(points), dtype=bool)
    views = [(frame.gt_transform_matrix, io.read_instances(frame.gt_instance_path) == setup.target.id,
              io.read_depth(frame.depth_path) * setup.dataset.depth_unit_scale_factor) for frame in setup.train_frames]
    return lambda points: observed(points, views, setup.dataset.intrinsics, tolerance_m)
