"""Training one object's field: what a run is set up from, and the optimisation step by step.

:func:`prepare` reads the dataset and builds the pool of training rays; :class:`Trainer` holds
the field, the pose corrections, the occupancy grid and the optimisers, and takes steps
(``python -m objnerf.train``, the bench and the tests all drive it). The loss is
``objnerf/train/engine/losses.py``'s terms; every hyperparameter comes from the config
(``objnerf/conf/train/default.yaml``).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from objnerf import provenance
from objnerf.config import plain, settings
from objnerf.dataset import Dataset, Frame, SceneObject, load_dataset
from objnerf.errors import ConfigError
from objnerf.train.engine import losses
from objnerf.train.engine.allocator import reuse_freed_memory
from objnerf.train.engine.data import PixelPool, build_pool
from objnerf.train.engine.optim import Adam
from objnerf.train.engine.rays import PoseCorrection, camera_directions, intersect_aabb, world_rays
from objnerf.train.engine.schedules import field_learning_rate, march_step, next_ray_count
from objnerf.train.field.encoding import HashGridConfig
from objnerf.train.field.nerf import ObjectField
from objnerf.train.renderer import render_rays
from objnerf.train.sampling.occupancy import OccupancyGrid
from objnerf.train.sampling.termination import ROUNDS_BELOW_KEPT_SHARE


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


def fingerprint(cfg: DictConfig, compute: dict) -> str:
    """What a checkpoint must match to be resumed: the whole config except where it is written,
    and how it is computed (``compute``: another host may pick other kernels or MLP precision)."""
    relevant = {k: v for k, v in plain(cfg).items() if k != "out_dir"}
    relevant["data"] = str(Path(cfg.data).absolute())
    relevant["compute"] = compute
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:16]


class Trainer:
    def __init__(self, cfg: DictConfig, setup: Setup, device: torch.device):
        reuse_freed_memory()
        if device.type == "cpu":
            # Adam's moments of table entries that no ray touches decay geometrically into
            # subnormal floats, which x86 computes about a hundred times slower: after 2000 steps
            # the optimiser step took 32 ms instead of 10 (a third of the step). Flushing them to
            # zero changes nothing that matters (they are below 1.2e-38).
            torch.set_flush_denormal(True)
            # numpy notices the flag the first time it looks at a float type's limits, and says
            # so in every run's log: it is ours, on purpose
            warnings.filterwarnings("ignore", message="The value of the smallest subnormal", category=UserWarning)
        self.cfg, self.setup, self.device = cfg, setup, device
        self.train_cfg = settings(cfg.train)  # what the steps read (a DictConfig reads slowly)
        torch.manual_seed(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        grid_cfg = HashGridConfig(**plain(cfg.train.field))
        aabb = torch.from_numpy(setup.target.aabb).float()
        self.field = ObjectField(aabb, grid_cfg, kernels=cfg.train.kernels, hidden=cfg.train.mlp_width,
                                 density_unit=cfg.train.density_unit).to(device)
        if device.type == "cpu" and self.field.fused:
            from objnerf import kernels

            kernels.flush_subnormals_in_every_thread()  # the flag above is the main thread's only
        self.compute = provenance.compute_record(device, self.field.fused, self.field.mlp_dtype)
        initial = torch.from_numpy(np.stack([f.transform_matrix for f in setup.train_frames])).float()
        self.poses = PoseCorrection(initial, learnable=cfg.train.optimize_extrinsics).to(device)
        self.grid = OccupancyGrid(self.field.aabb, cfg.train.occupancy_resolution, setup.step,
                                  decay=cfg.train.occupancy_decay, threshold_opacity=cfg.train.occupancy_threshold).to(device)
        # fused Adam: one pass over the table entries instead of several (6x faster here), and
        # only over those points can reach (the dense levels' unused rows never change)
        encoding = self.field.encoding
        self.field_optimizer = Adam(self.field.parameters(), lr=cfg.train.lr, fused=True,
                                    betas=tuple(cfg.train.adam_betas), eps=cfg.train.adam_eps,
                                    live_blocks={encoding.tables: encoding.live_blocks()})
        if hasattr(encoding, "take_step_in_backward"):
            # the fused backward steps each level's table while its gradient is in cache
            encoding.take_step_in_backward(self.field_optimizer.hand_over(encoding.tables))
        self.pose_optimizer = Adam(self.poses.parameters(), lr=cfg.train.extrinsics_lr_start, fused=False,
                                   betas=tuple(cfg.train.extrinsics_adam_betas), eps=cfg.train.extrinsics_adam_eps)
        self.pool = setup.pool.to(device)
        self.positive_rays = self.pool.positive.nonzero(as_tuple=True)[0]
        self.negative_rays = (~self.pool.positive).nonzero(as_tuple=True)[0]
        intr = setup.dataset.intrinsics
        self.intrinsics = intr
        self.step_index = 0
        self.rays_per_step = cfg.train.rays_per_step  # adapted each step when samples_per_step is set
        self.rays_seen = 0
        self.terminate_in_rounds = False  # termination.terminate_early_in_rounds: decided by the last step
        self.samples_seen = 0
        self.train_seconds = 0.0

    # -- schedules --------------------------------------------------------------------
    def set_learning_rates(self) -> None:
        t = self.train_cfg
        self.field_optimizer.lr = field_learning_rate(self.step_index, t.steps, t.lr, t.lr_end_fraction,
                                                      t.lr_start_factor, t.lr_start_steps)
        progress = self.step_index / max(1, t.steps)
        start, end = t.extrinsics_lr_start, t.extrinsics_lr_end
        self.pose_optimizer.lr = start * (end / start) ** progress  # the paper: exponential decay

    def march_step(self) -> float:
        """This step's metres between samples (:func:`march_step`: coarser for the first steps)."""
        t = self.train_cfg
        return march_step(self.step_index, self.setup.step, t.samples_per_diagonal,
                          [(t.coarse_samples_per_diagonal, t.coarse_march_steps),
                           (t.medium_samples_per_diagonal, t.medium_march_steps)])

    # -- one step ---------------------------------------------------------------------
    def train_step(self) -> tuple[float, int]:
        """One optimisation step, then the occupancy grid's refresh when due; (loss, samples)."""
        loss, samples = self.optimise()
        self.finish_step()
        return loss, samples

    def finish_step(self) -> bool:
        """Count the step and refresh the occupancy grid when due (after each of the first
        ``occupancy_update_every_step_until`` steps, then every ``occupancy_update_every``;
        from step ``occupancy_refresh_all_until`` on, every occupied cell and a share
        ``occupancy_refresh_unoccupied_share`` of the others); True if it was refreshed."""
        self.step_index += 1
        cfg = self.train_cfg
        if self.step_index < cfg.occupancy_update_every_step_until or self.step_index % cfg.occupancy_update_every == 0:
            share = cfg.occupancy_refresh_unoccupied_share if self.step_index >= cfg.occupancy_refresh_all_until else 1.0
            self.grid.update(self.field, self.generator, unoccupied_share=share)
            return True
        return False

    def optimise(self) -> tuple[float, int]:
        """Sample rays, render, backpropagate the loss, step the optimisers, and with
        ``samples_per_step`` set, size the next step's batch by :func:`next_ray_count`."""
        cfg = self.train_cfg
        n_rays = self.rays_per_step
        pick, ray_weights = self.draw_rays(n_rays)
        camera = self.pool.camera.index_select(0, pick)
        c2w = self.poses()[camera]
        dirs = camera_directions(self.pool.u.index_select(0, pick), self.pool.v.index_select(0, pick),
                                 self.intrinsics.fl_x, self.intrinsics.fl_y, self.intrinsics.cx, self.intrinsics.cy)
        origins, directions, cos_theta = world_rays(c2w, dirs)
        t_near, t_far = intersect_aabb(origins, directions, self.field.aabb)
        hits = torch.isfinite(t_near)  # corrected poses can swing a ray off the box
        background = torch.rand(n_rays, 3, generator=self.generator).to(self.device)
        jitter = torch.rand(n_rays, generator=self.generator).to(self.device)
        rays = hits.nonzero(as_tuple=True)[0]
        every_ray_hits = len(rays) == n_rays  # the pool's rays meet the box: all of them unless poses moved
        # index_select: several times faster here than indexing
        hit = pick if every_ray_hits else pick.index_select(0, rays)

        def of_hits(values: torch.Tensor) -> torch.Tensor:
            return values if every_ray_hits else values.index_select(0, rays)

        out = render_rays(self.field, of_hits(origins), of_hits(directions), of_hits(t_near), of_hits(t_far), self.grid,
                          self.march_step(), self.setup.max_samples, of_hits(background), of_hits(jitter),
                          early_stop_transmittance=cfg.early_stop_transmittance,
                          terminate_in_rounds=self.terminate_in_rounds)
        # the next step's termination pass in rounds where this one dropped many samples (the same
        # samples either way)
        self.terminate_in_rounds = out.n_samples < ROUNDS_BELOW_KEPT_SHARE * out.n_marched
        depth = self.pool.depth_z.index_select(0, hit) / of_hits(cos_theta) if cfg.depth else None
        loss = losses.total_loss(out, self.pool.positive.index_select(0, hit), self.pool.rgb.index_select(0, hit),
                                 of_hits(background), depth, cfg, batch_size=n_rays,
                                 ray_weights=None if ray_weights is None else of_hits(ray_weights),
                                 robust=cfg.robust if self.robust_now() else None)
        self.set_learning_rates()
        self.field_optimizer.zero_grad()
        self.pose_optimizer.zero_grad()
        loss.backward()
        self.field_optimizer.step()
        if cfg.optimize_extrinsics:
            self.pose_optimizer.step()
        self.rays_seen += n_rays
        if cfg.samples_per_step is not None:
            self.rays_per_step = next_ray_count(n_rays, cfg.samples_per_step, out.n_samples, cfg.max_rays_per_step)
        return loss.item(), out.n_samples

    def robust_now(self) -> bool:
        """Whether this step's loss ignores disputed rays (``train.robust_masks``, after its
        warm-up)."""
        cfg = self.train_cfg
        return cfg.robust_masks and self.step_index >= cfg.robust.warmup_fraction * cfg.steps

    def draw_rays(self, n_rays: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Pool indices of one batch, and their importance weights: a uniform draw from the
        pool (the paper; weights None), or with ``train.positive_fraction`` set, that fraction
        from the positive rays and the rest from the negative ones
        (:func:`~objnerf.train.engine.losses.stratified_ray_weights`)."""
        fraction = self.train_cfg.positive_fraction
        if fraction is None or len(self.negative_rays) == 0 or n_rays < 2:
            return torch.randint(len(self.pool), (n_rays,), generator=self.generator).to(self.device), None
        # the weights use the fraction the batch really holds, so rounding biases nothing
        n_positive = min(max(int(round(fraction * n_rays)), 1), n_rays - 1)
        positive = self.positive_rays[torch.randint(len(self.positive_rays), (n_positive,), generator=self.generator).to(self.device)]
        negative = self.negative_rays[torch.randint(len(self.negative_rays), (n_rays - n_positive,), generator=self.generator).to(self.device)]
        pick = torch.cat([positive, negative])
        share = len(self.positive_rays) / len(self.pool)
        return pick, losses.stratified_ray_weights(self.pool.positive[pick], share, n_positive / n_rays)

    # -- checkpoints ------------------------------------------------------------------
    def state(self) -> dict:
        return {"field": self.field.state_dict(), "poses": self.poses.state_dict(),
                "field_optimizer": self.field_optimizer.state_dict(), "pose_optimizer": self.pose_optimizer.state_dict(),
                "grid": self.grid.state_dict(), "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                "step": self.step_index, "samples_seen": self.samples_seen, "train_seconds": self.train_seconds,
                "rays_per_step": self.rays_per_step, "rays_seen": self.rays_seen}

    def load(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        self.poses.load_state_dict(state["poses"])
        self.field_optimizer.load_state_dict(state["field_optimizer"])
        self.pose_optimizer.load_state_dict(state["pose_optimizer"])
        self.grid.load_state_dict(state["grid"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.step_index, self.samples_seen, self.train_seconds = state["step"], state["samples_seen"], state["train_seconds"]
        self.rays_per_step, self.rays_seen = state["rays_per_step"], state["rays_seen"]


def save_checkpoint(path: Path, trainer: Trainer, key: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)  # the run folder's parent may not exist yet
    partial = path.with_name(path.name + ".partial")
    torch.save({"fingerprint": key, **trainer.state()}, partial)
    os.replace(partial, path)
