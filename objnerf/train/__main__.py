"""``python -m objnerf.train``: train one object's NeRF and evaluate it.

    python -m objnerf.train data=E object=cup out_dir=R train.steps=2000 train.depth=true \\
        train.optimize_extrinsics=false eval.split=test seed=0

The paper's method (Abou-Chakra et al. 2022, Method): positive rays are trained towards the
pixel colour, negative rays towards a random colour drawn anew every step (composited as the
background, as Instant-NGP does, so empty space is the only way to match it), masked rays are
left out. ``L = mean_R ||e_rgb||_2 + w_depth * sum_{R_d} |e_depth| / |R|``: the paper's sums
divided by the batch size. Optionally a learnable SE(3) correction per training camera.

Writes ``R/metrics.json``, ``R/config.yaml`` and ``R/renders/`` (CONTRACT.md). A checkpoint
beside ``R`` (``.R.checkpoint.pt``) lets an interrupted run resume; it is removed once ``R`` is
written.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from objnerf import io
from objnerf.cli import flatten, plain, stage_main
from objnerf.dataset import Dataset, Frame, SceneObject, load_dataset
from objnerf.errors import ConfigError
from objnerf.poses.metrics import pose_error_summary
from objnerf.train.allocator import reuse_freed_memory
from objnerf.train.data import PixelPool, build_pool
from objnerf.train.encoding import HashGridConfig
from objnerf.train.evaluate import pooled_metrics, render_view, score_view, write_previews
from objnerf.train.field import KERNELS, ObjectField
from objnerf.train.rays import PoseCorrection, camera_directions, intersect_aabb, se3_exp, world_rays
from objnerf.train.render import OccupancyGrid, render_rays

OCCUPANCY_UPDATE_EVERY = 16
# ours: the occupancy grid is updated after every one of the first steps, then every 16 (as
# Instant-NGP). Before its first update a step marches every cell (~10x the samples), and while
# the field changes fast, frequent updates let cells pruned too early come back: the bluebell's
# stems (300 steps x 1024 rays) reached IoU 0.52 this way against 0.33 with updates at steps 2,
# 4, 8 and every 16, and 0.43 with a 200-step warm-up marching every cell.
GRID_UPDATE_EVERY_STEP_UNTIL = 64
DEPTH_LOSS_MAX_TRANSMITTANCE = 1e-4  # the paper: depth supervises rays with T_N < 1e-4
FIELD_ADAM = {"betas": (0.9, 0.99), "eps": 1e-15}  # Instant-NGP
POSE_ADAM = {"betas": (0.9, 0.99), "eps": 1e-9}  # the paper
FIELD_LR_END_FRACTION = 0.1  # ours: the field's learning rate decays exponentially to 10 %


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device", "cuda was asked for but no CUDA device is available")
    if name not in ("cpu", "cuda"):
        raise ConfigError("train.device", f"unknown device {name!r}; allowed: auto, cpu, cuda")
    return torch.device(name)


def check_config(cfg: DictConfig) -> None:
    t = cfg.train
    for key in ("steps", "rays_per_step", "samples_per_diagonal", "occupancy_resolution", "checkpoint_every"):
        if t[key] < 1:
            raise ConfigError(f"train.{key}", f"must be at least 1, got {t[key]}")
    if t.n_views is not None and t.n_views < 1:
        raise ConfigError("train.n_views", f"must be null (every view) or at least 1, got {t.n_views}")
    if t.kernels not in KERNELS:
        raise ConfigError("train.kernels", f"unknown kernels {t.kernels!r}; allowed: {', '.join(KERNELS)}")
    if cfg.eval.split not in ("test", "train"):
        raise ConfigError("eval.split", f"must be test or train, got {cfg.eval.split!r}")
    grid = t.field
    if grid.levels < 1 or grid.features_per_level < 1 or not 4 <= grid.log2_table_size <= 24:
        raise ConfigError("train.field", "need levels >= 1, features_per_level >= 1, 4 <= log2_table_size <= 24")
    if not 1 <= grid.base_resolution <= grid.finest_resolution:
        raise ConfigError("train.field.base_resolution", f"need 1 <= base_resolution <= finest_resolution, got {grid.base_resolution}, {grid.finest_resolution}")


@dataclass
class Setup:
    dataset: Dataset
    target: SceneObject
    train_frames: list[Frame]
    eval_frames: list[Frame]
    pool: PixelPool
    step: float  # metres between samples
    max_samples: int


def prepare(cfg: DictConfig) -> Setup:
    dataset = load_dataset(cfg.data)
    target = dataset.object_named(cfg.object)
    train_frames = dataset.split("train")
    if cfg.train.n_views is not None:
        if cfg.train.n_views > len(train_frames):
            raise ConfigError("train.n_views", f"{cfg.train.n_views} asked, the dataset has {len(train_frames)} training views")
        train_frames = train_frames[: cfg.train.n_views]
    eval_frames = train_frames if cfg.eval.split == "train" else dataset.split("test")
    if not eval_frames:
        raise ConfigError("eval.split", f"the dataset has no {cfg.eval.split} views")
    if cfg.eval.max_views is not None:
        eval_frames = eval_frames[: cfg.eval.max_views]
    pool = build_pool(dataset, train_frames, target)
    diagonal = float(np.linalg.norm(target.aabb[1] - target.aabb[0]))
    return Setup(dataset, target, train_frames, eval_frames, pool, diagonal / cfg.train.samples_per_diagonal,
                 cfg.train.samples_per_diagonal + 1)


def fingerprint(cfg: DictConfig) -> str:
    """What a checkpoint must match to be resumed: the whole config except where it is written."""
    relevant = {k: v for k, v in plain(cfg).items() if k != "out_dir"}
    relevant["data"] = str(Path(cfg.data).absolute())
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:16]


class Trainer:
    def __init__(self, cfg: DictConfig, setup: Setup, device: torch.device):
        reuse_freed_memory()
        self.cfg, self.setup, self.device = cfg, setup, device
        torch.manual_seed(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        grid_cfg = HashGridConfig(**plain(cfg.train.field))
        aabb = torch.from_numpy(setup.target.aabb).float()
        self.field = ObjectField(aabb, grid_cfg, kernels=cfg.train.kernels).to(device)
        initial = torch.from_numpy(np.stack([f.transform_matrix for f in setup.train_frames])).float()
        self.poses = PoseCorrection(initial, learnable=cfg.train.optimize_extrinsics).to(device)
        self.grid = OccupancyGrid(self.field.aabb, cfg.train.occupancy_resolution, setup.step, device)
        # fused Adam: one pass over the 16.7 M table entries instead of several (6x faster here)
        self.field_optimizer = torch.optim.Adam(self.field.parameters(), lr=cfg.train.lr, fused=True, **FIELD_ADAM)
        self.pose_optimizer = torch.optim.Adam(self.poses.parameters(), lr=cfg.train.extrinsics_lr_start, **POSE_ADAM)
        self.pool = setup.pool.to(device)
        intr = setup.dataset.intrinsics
        self.intrinsics = intr
        self.step_index = 0
        self.samples_seen = 0
        self.train_seconds = 0.0

    # -- schedules --------------------------------------------------------------------
    def set_learning_rates(self) -> None:
        progress = self.step_index / max(1, self.cfg.train.steps)
        for group in self.field_optimizer.param_groups:
            group["lr"] = self.cfg.train.lr * FIELD_LR_END_FRACTION**progress
        start, end = self.cfg.train.extrinsics_lr_start, self.cfg.train.extrinsics_lr_end
        for group in self.pose_optimizer.param_groups:
            group["lr"] = start * (end / start) ** progress  # the paper: exponential decay

    # -- one step ---------------------------------------------------------------------
    def train_step(self) -> tuple[float, int]:
        """One optimisation step, then the occupancy grid's refresh when due; (loss, samples)."""
        loss, samples = self.optimise()
        self.finish_step()
        return loss, samples

    def finish_step(self) -> bool:
        """Count the step and refresh the occupancy grid when due; True if it was refreshed."""
        self.step_index += 1
        if self.step_index < GRID_UPDATE_EVERY_STEP_UNTIL or self.step_index % OCCUPANCY_UPDATE_EVERY == 0:
            self.grid.update(self.field, self.generator)
            return True
        return False

    def optimise(self) -> tuple[float, int]:
        """Sample rays, render, backpropagate the loss, step the optimisers."""
        cfg = self.cfg.train
        pick = torch.randint(len(self.pool), (cfg.rays_per_step,), generator=self.generator).to(self.device)
        camera = self.pool.camera[pick]
        c2w = self.poses()[camera]
        dirs = camera_directions(self.pool.u[pick], self.pool.v[pick], self.intrinsics.fl_x, self.intrinsics.fl_y,
                                 self.intrinsics.cx, self.intrinsics.cy)
        origins, directions, cos_theta = world_rays(c2w, dirs)
        t_near, t_far = intersect_aabb(origins, directions, self.field.aabb)
        hits = torch.isfinite(t_near)  # corrected poses can swing a ray off the box
        background = torch.rand(cfg.rays_per_step, 3, generator=self.generator).to(self.device)
        jitter = torch.rand(cfg.rays_per_step, generator=self.generator).to(self.device)
        rays = hits.nonzero(as_tuple=True)[0]
        out = render_rays(self.field, origins[rays], directions[rays], t_near[rays], t_far[rays], self.grid,
                          self.setup.step, self.setup.max_samples, background[rays], jitter[rays])
        positive = self.pool.positive[pick][rays]
        target = torch.where(positive[:, None], self.pool.rgb[pick][rays], background[rays])
        rgb_error = torch.sqrt(((out.colour - target) ** 2).sum(-1) + 1e-10)
        loss = rgb_error.sum() / cfg.rays_per_step
        if cfg.depth:
            true_distance = self.pool.depth_z[pick][rays] / cos_theta[rays]
            supervised = positive & (self.pool.depth_z[pick][rays] > 0) & (out.final_transmittance.detach() < DEPTH_LOSS_MAX_TRANSMITTANCE)
            loss = loss + cfg.depth_weight * ((out.depth - true_distance).abs() * supervised).sum() / cfg.rays_per_step
        self.set_learning_rates()
        self.field_optimizer.zero_grad(set_to_none=True)
        self.pose_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.field_optimizer.step()
        if cfg.optimize_extrinsics:
            self.pose_optimizer.step()
        return loss.item(), out.n_samples

    # -- checkpoints ------------------------------------------------------------------
    def state(self) -> dict:
        return {"field": self.field.state_dict(), "poses": self.poses.state_dict(),
                "field_optimizer": self.field_optimizer.state_dict(), "pose_optimizer": self.pose_optimizer.state_dict(),
                "grid": self.grid.state_dict(), "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                "step": self.step_index, "samples_seen": self.samples_seen, "train_seconds": self.train_seconds}

    def load(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        self.poses.load_state_dict(state["poses"])
        self.field_optimizer.load_state_dict(state["field_optimizer"])
        self.pose_optimizer.load_state_dict(state["pose_optimizer"])
        self.grid.load_state_dict(state["grid"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.step_index, self.samples_seen, self.train_seconds = state["step"], state["samples_seen"], state["train_seconds"]


def save_checkpoint(path: Path, trainer: Trainer, key: str) -> None:
    partial = path.with_name(path.name + ".partial")
    torch.save({"fingerprint": key, **trainer.state()}, partial)
    os.replace(partial, path)


def evaluate(cfg: DictConfig, trainer: Trainer, staging: Path) -> dict:
    setup = trainer.setup
    # in float64, so that poses which were not optimised come back exactly as they went in
    initial = np.stack([f.transform_matrix for f in setup.train_frames])
    final_poses = initial @ se3_exp(trainer.poses.twist.detach().cpu().double()).numpy()
    renders = staging / "renders"
    renders.mkdir(parents=True, exist_ok=True)
    scores = []
    train_index = {frame.name: i for i, frame in enumerate(setup.train_frames)}
    for n, frame in enumerate(tqdm(setup.eval_frames, desc="evaluate", unit="view", dynamic_ncols=True)):
        # on the training split, the poses the model ends with (they may have drifted, paper Sec. V-C)
        c2w = final_poses[train_index[frame.name]] if cfg.eval.split == "train" else frame.gt_transform_matrix
        view = render_view(trainer.field, trainer.grid, torch.from_numpy(c2w).float().to(trainer.device),
                           setup.dataset.intrinsics, setup.step, setup.max_samples)
        true_mask = io.read_instances(frame.gt_instance_path) == setup.target.id
        true_depth = io.read_depth(frame.depth_path) * setup.dataset.depth_unit_scale_factor if frame.depth_path else None
        scores.append(score_view(view, true_mask, true_depth, io.read_rgb(frame.image_path)))
        np.save(renders / f"{frame.name}_depth.npy", view.depth_z)
        np.save(renders / f"{frame.name}_opacity.npy", view.opacity)
        if n < cfg.eval.previews:
            write_previews(renders, frame.name, view, true_mask)
    metrics = pooled_metrics(scores)
    truth = np.stack([f.gt_transform_matrix for f in setup.train_frames])
    for when, poses in (("init", initial), ("final", final_poses)):
        errors = pose_error_summary(poses, truth)
        metrics[f"pose_rot_err_deg_{when}"] = errors["rot_err_deg_mean"]
        metrics[f"pose_trans_err_cm_{when}"] = errors["trans_err_cm_mean"]
    return metrics


def train_and_evaluate(cfg: DictConfig) -> Path:
    check_config(cfg)
    out_dir = Path(cfg.out_dir).absolute()
    io.check_output_dir(out_dir, "metrics.json")
    device = resolve_device(cfg.train.device)
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, device)
    checkpoint = out_dir.with_name(f".{out_dir.name}.checkpoint.pt")
    key = fingerprint(cfg)
    if checkpoint.exists():
        state = torch.load(checkpoint, map_location=device, weights_only=False)
        if state.get("fingerprint") == key:
            trainer.load(state)
            print(f"{out_dir.name}: resuming from step {trainer.step_index} ({checkpoint.name})", file=sys.stderr)
    total = cfg.train.steps
    bar = tqdm(total=total, initial=trainer.step_index, desc=f"train {setup.target.name}", unit="step", dynamic_ncols=True)
    while trainer.step_index < total:
        start = time.perf_counter()
        loss, samples = trainer.train_step()
        trainer.train_seconds += time.perf_counter() - start
        trainer.samples_seen += samples
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4f}", samples_per_s=f"{trainer.samples_seen / max(trainer.train_seconds, 1e-9):.3g}")
        if trainer.step_index % cfg.train.checkpoint_every == 0 and trainer.step_index < total:
            save_checkpoint(checkpoint, trainer, key)
    bar.close()
    with io.StagedDir(out_dir, marker="metrics.json") as staging:
        metrics = evaluate(cfg, trainer, staging.path)
        resolved = plain(cfg)
        metrics = {
            "object": setup.target.name, **metrics, "n_eval_views": len(setup.eval_frames), "eval_split": cfg.eval.split,
            "train_seconds": trainer.train_seconds, "steps": trainer.step_index,
            "samples_per_second": trainer.samples_seen / max(trainer.train_seconds, 1e-9),
            "device": str(device), "ray_counts": setup.pool.counts, "config": flatten(resolved),
        }
        io.write_json(staging.path / "metrics.json", metrics)
        (staging.path / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    checkpoint.unlink(missing_ok=True)
    return out_dir


@stage_main("train")
def main(cfg: DictConfig) -> None:
    out = train_and_evaluate(cfg)
    metrics = io.read_json(out / "metrics.json")
    print(f"wrote {out}: depth MAE {metrics['depth_mae_cm']:.3f} cm, IoU {metrics['iou']:.4f}, "
          f"PSNR {metrics['psnr']:.2f} dB, {metrics['samples_per_second']:.3g} samples/s")


if __name__ == "__main__":
    main()
