"""``python -m objnerf.train``: train one object's NeRF and evaluate it.

    python -m objnerf.train data=E object=cup out_dir=R train.steps=2000 train.depth=true \\
        train.optimize_extrinsics=false eval.split=test seed=0

The paper's method (Abou-Chakra et al. 2022, Method): positive rays are trained towards the
pixel colour, negative rays towards a random colour drawn anew every step (composited as the
background, as Instant-NGP does, so empty space is the only way to match it), masked rays are
left out. ``L = mean_R ||e_rgb||_2 + w_depth * sum_{R_d} |e_depth| / |R|``: the paper's sums
divided by the batch size (``objnerf/train/engine/losses.py``). Ours: ``w_surf * sum_{R_p}
||c_surf - c||_2 / |R|``, which keeps dark objects from training into a black fog
(``train.surface_colour_weight``), and ``w_opacity * sum_{R_p} -log O / |R|``, which keeps
thin parts from dying out early (``train.positive_opacity_weight``); both 0 are the paper's
loss, ``train=paper``. Optionally a
learnable SE(3) correction per training camera.

The training itself is :mod:`objnerf.train.engine.trainer`, the evaluation
:mod:`objnerf.evaluation.run`. Writes ``R/metrics.json``, ``R/config.yaml`` and ``R/renders/`` (docs/interface.md). A checkpoint
beside ``R`` (``.R.checkpoint.pt``) lets an interrupted run resume; it is removed once ``R`` is
written.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from objnerf import io, provenance
from objnerf.cli import stage_main
from objnerf.config import flatten, plain
from objnerf.errors import ConfigError, ObjnerfError
from objnerf.evaluation.run import evaluate_run, evaluate_surface
from objnerf.train.engine.trainer import Trainer, fingerprint, prepare, save_checkpoint
from objnerf.train.field.nerf import DENSITY_UNITS, KERNELS


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device", "cuda was asked for but no CUDA device is available")
    if name not in ("cpu", "cuda"):
        raise ConfigError("train.device", f"unknown device {name!r}; allowed: auto, cpu, cuda")
    return torch.device(name)


def method_of(train: DictConfig) -> str:
    """``paper`` where every term and mode of ours is off (``train=paper``), else ``ours``.

    >>> method_of(OmegaConf.create({"surface_colour_weight": 0.0, "positive_opacity_weight": 0.0,
    ...                             "robust_masks": False, "positive_fraction": None}))
    'paper'
    """
    papers = (train.surface_colour_weight == 0 and train.positive_opacity_weight == 0 and not train.robust_masks
              and train.positive_fraction is None)
    return "paper" if papers else "ours"


def check_config(cfg: DictConfig) -> None:
    t = cfg.train
    for key in ("steps", "rays_per_step", "max_rays_per_step", "samples_per_diagonal", "occupancy_resolution", "checkpoint_every",
                "occupancy_update_every", "mlp_width"):
        if t[key] < 1:
            raise ConfigError(f"train.{key}", f"must be at least 1, got {t[key]}")
    for key in ("depth_weight", "surface_colour_weight", "positive_opacity_weight", "threads", "occupancy_update_every_step_until",
                "occupancy_refresh_all_until", "coarse_march_steps", "medium_march_steps"):
        if t[key] < 0:
            raise ConfigError(f"train.{key}", f"must be at least 0, got {t[key]}")
    if not 0 < t.occupancy_refresh_unoccupied_share <= 1:
        raise ConfigError("train.occupancy_refresh_unoccupied_share",
                          f"must be in (0, 1] (1: every refresh evaluates every cell), got {t.occupancy_refresh_unoccupied_share}")
    if t.samples_per_step is not None and t.samples_per_step < 1:
        raise ConfigError("train.samples_per_step", f"must be null (a fixed rays_per_step) or at least 1, got {t.samples_per_step}")
    for key in ("coarse_samples_per_diagonal", "medium_samples_per_diagonal"):
        if t[key] is not None and t[key] < 1:
            raise ConfigError(f"train.{key}", f"must be null (off: that phase at samples_per_diagonal) or at least 1, got {t[key]}")
    if t.positive_fraction is not None and not 0 < t.positive_fraction < 1:
        raise ConfigError("train.positive_fraction", f"must be null (a uniform draw) or in (0, 1), got {t.positive_fraction}")
    if t.density_unit not in DENSITY_UNITS:
        raise ConfigError("train.density_unit", f"must be metre (ours) or box (Instant-NGP's), got {t.density_unit!r}")
    if t.rgb_loss not in ("norm", "huber"):
        raise ConfigError("train.rgb_loss", f"must be norm (the paper's equation) or huber (Instant-NGP's), got {t.rgb_loss!r}")
    robust = t.robust
    if robust.method not in ("agreement", "trimmed"):
        raise ConfigError("train.robust.method", f"must be agreement or trimmed, got {robust.method!r}")
    if not 0 <= robust.warmup_fraction < 1:
        raise ConfigError("train.robust.warmup_fraction", f"must be in [0, 1), got {robust.warmup_fraction}")
    if not 0 <= robust.empty_opacity < robust.solid_opacity <= 1:
        raise ConfigError("train.robust.empty_opacity", f"need 0 <= empty_opacity < solid_opacity <= 1, got {robust.empty_opacity}, {robust.solid_opacity}")
    if not 0 < robust.inlier_quantile <= 1:
        raise ConfigError("train.robust.inlier_quantile", f"must be in (0, 1], got {robust.inlier_quantile}")
    m = cfg.eval.mesh
    if m.resolution < 2 or m.samples < 1 or not 0 < m.level_opacity < 1 or m.visibility_tolerance_m <= 0:
        raise ConfigError("eval.mesh", "need resolution >= 2, samples >= 1, 0 < level_opacity < 1, visibility_tolerance_m > 0")
    if not 0 < m.closing_opacity < m.level_opacity:
        raise ConfigError("eval.mesh.closing_opacity", f"must be in (0, level_opacity={m.level_opacity}), got {m.closing_opacity}")
    if m.skirt_steps < 0:
        raise ConfigError("eval.mesh.skirt_steps", f"must be at least 0, got {m.skirt_steps}")
    if m.max_faces is not None and m.max_faces < 4:
        raise ConfigError("eval.mesh.max_faces", f"must be null (every face) or at least 4, got {m.max_faces}")
    if t.rays_per_step > t.max_rays_per_step:
        raise ConfigError("train.rays_per_step", f"{t.rays_per_step} is above train.max_rays_per_step ({t.max_rays_per_step})")
    if t.n_views is not None and t.n_views < 1:
        raise ConfigError("train.n_views", f"must be null (every view) or at least 1, got {t.n_views}")
    if t.kernels not in KERNELS:
        raise ConfigError("train.kernels", f"unknown kernels {t.kernels!r}; allowed: {', '.join(KERNELS)}")
    for key in ("occupancy_decay", "depth_max_transmittance", "early_stop_transmittance", "lr_end_fraction"):
        if not 0 <= t[key] <= 1:
            raise ConfigError(f"train.{key}", f"must be in [0, 1], got {t[key]}")
    if t.lr_start_factor < 1:
        raise ConfigError("train.lr_start_factor", f"must be at least 1 (1: no boosted start), got {t.lr_start_factor}")
    if t.lr_start_steps < 0:
        raise ConfigError("train.lr_start_steps", f"must be at least 0, got {t.lr_start_steps}")
    if not 0 < t.occupancy_threshold < 1:
        raise ConfigError("train.occupancy_threshold", f"must be in (0, 1), got {t.occupancy_threshold}")
    for key in ("adam_betas", "extrinsics_adam_betas"):
        if len(t[key]) != 2 or not all(0 <= beta < 1 for beta in t[key]):
            raise ConfigError(f"train.{key}", f"must be two numbers in [0, 1), got {list(t[key])}")
    if not 0 < cfg.eval.opacity_threshold < 1:
        raise ConfigError("eval.opacity_threshold", f"must be in (0, 1), got {cfg.eval.opacity_threshold}")
    if cfg.eval.split not in ("test", "train"):
        raise ConfigError("eval.split", f"must be test or train, got {cfg.eval.split!r}")
    if cfg.eval.occluded not in ("leave_out", "score"):
        raise ConfigError("eval.occluded", f"must be leave_out or score, got {cfg.eval.occluded!r}")
    if cfg.eval.test_poses not in ("estimated", "ground_truth"):
        raise ConfigError("eval.test_poses", f"must be estimated or ground_truth, got {cfg.eval.test_poses!r}")
    grid = t.field
    if grid.levels < 1 or grid.features_per_level < 1 or not 4 <= grid.log2_table_size <= 24:
        raise ConfigError("train.field", "need levels >= 1, features_per_level >= 1, 4 <= log2_table_size <= 24")
    if not 1 <= grid.base_resolution <= grid.finest_resolution:
        raise ConfigError("train.field.base_resolution", f"need 1 <= base_resolution <= finest_resolution, got {grid.base_resolution}, {grid.finest_resolution}")


def checkpoint_path(out_dir: Path) -> Path:
    """Where a run's checkpoint waits while it trains: ``.R.checkpoint.pt`` beside ``R``."""
    return out_dir.with_name(f".{out_dir.name}.checkpoint.pt")


def train_and_evaluate(cfg: DictConfig, startup_seconds: float | None = None, keep_checkpoint: bool = False) -> Path:
    """Train the run and write ``out_dir``. ``keep_checkpoint``: leave the final checkpoint beside
    it (:mod:`objnerf.train.batch` removes its runs' checkpoints once all are written)."""
    # where a job's wall time goes (metrics.json "phase_seconds"): startup is the imports and the
    # config's composition, before this call (a batch's later runs: their composition only)
    phases = {"startup": provenance.process_age_seconds() if startup_seconds is None else startup_seconds}
    clock = time.perf_counter()
    check_config(cfg)
    out_dir = Path(cfg.out_dir).absolute()
    io.check_output_dir(out_dir, "metrics.json")
    provenance.set_threads(cfg.train.threads)
    device = resolve_device(cfg.train.device)
    setup = prepare(cfg)
    if cfg.train.depth and any(frame.depth_path is None for frame in setup.train_frames):
        raise ConfigError("train.depth", f"{cfg.data} has no depth maps for its training frames: set train.depth=false")
    trainer = Trainer(cfg, setup, device)
    phases["prepare"], clock = time.perf_counter() - clock, time.perf_counter()
    checkpoint = checkpoint_path(out_dir)
    key = fingerprint(cfg, trainer.compute)
    if checkpoint.exists():
        state = torch.load(checkpoint, map_location=device, weights_only=False)
        if state.get("fingerprint") == key:
            trainer.load(state)
            print(f"{out_dir.name}: resuming from step {trainer.step_index} ({checkpoint.name})", file=sys.stderr)
        else:
            print(f"{out_dir.name}: {checkpoint.name} is from another config or machine; starting afresh", file=sys.stderr)
    total, checkpoint_every = cfg.train.steps, cfg.train.checkpoint_every
    bar = tqdm(total=total, initial=trainer.step_index, desc=f"train {setup.target.name}", unit="step", dynamic_ncols=True)
    while trainer.step_index < total:
        start = time.perf_counter()
        loss, samples = trainer.train_step()
        trainer.train_seconds += time.perf_counter() - start
        trainer.samples_seen += samples
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4f}", samples_per_s=f"{trainer.samples_seen / max(trainer.train_seconds, 1e-9):.3g}")
        if trainer.step_index % checkpoint_every == 0 and trainer.step_index < total:
            save_checkpoint(checkpoint, trainer, key)
    bar.close()
    phases["train"] = time.perf_counter() - clock
    try:
        write_run(cfg, trainer, out_dir, phases)
    except BaseException:
        # a finished training is never lost to its evaluation: the rerun resumes here
        save_checkpoint(checkpoint, trainer, key)
        print(f"{out_dir.name}: evaluation failed; the trained field is kept in {checkpoint.name}", file=sys.stderr)
        raise
    if keep_checkpoint:
        save_checkpoint(checkpoint, trainer, key)
    else:
        checkpoint.unlink(missing_ok=True)
    return out_dir


def summary(out_dir: Path) -> str:
    """The line a finished run prints: where it went and its headline metrics."""
    metrics = io.read_json(out_dir / "metrics.json")
    value = lambda key: metrics.get(key, float("nan"))
    return (f"wrote {out_dir}: depth MAE {value('depth_mae_cm'):.3f} cm, IoU {value('iou'):.4f}, "
            f"PSNR {value('psnr'):.2f} dB, {metrics['samples_per_second']:.3g} samples/s"
            + (f"; not computed: {', '.join(metrics['not_computed'])}" if metrics.get("not_computed") else ""))


def write_run(cfg: DictConfig, trainer: Trainer, out_dir: Path, phases: dict[str, float | None] | None = None) -> None:
    """Evaluate the trained field into ``out_dir`` (staged: all of it or nothing). A part of the
    evaluation whose input is bad (:class:`ObjnerfError`: an unreadable true mesh, say) is named
    in ``metrics.json``'s ``not_computed`` and the rest is still written."""
    setup = trainer.setup
    not_computed: dict[str, str] = {}

    def part(name: str, evaluate) -> dict:
        try:
            return evaluate()
        except ObjnerfError as error:
            not_computed[name] = str(error)
            print(f"warning: {out_dir.name}: {name} not computed: {error}", file=sys.stderr)
            return {}

    phases = dict(phases or {})
    with io.StagedDir(out_dir, marker="metrics.json") as staging:
        clock = time.perf_counter()
        metrics = part("image_metrics", lambda: evaluate_run(cfg, trainer, staging.path))
        phases["image_metrics"], clock = time.perf_counter() - clock, time.perf_counter()
        metrics.update(part("surface_metrics", lambda: evaluate_surface(cfg, trainer, staging.path)))
        phases["surface_metrics"] = time.perf_counter() - clock
        metrics = {
            "object": setup.target.name, **metrics, "n_eval_views": len(setup.eval_frames), "eval_split": cfg.eval.split,
            "train_seconds": trainer.train_seconds, "steps": trainer.step_index,
            "samples_per_second": trainer.samples_seen / max(trainer.train_seconds, 1e-9),
            "mean_samples_per_step": trainer.samples_seen / max(trainer.step_index, 1),
            "mean_rays_per_step": trainer.rays_seen / max(trainer.step_index, 1),
            "device": str(trainer.device), "compute": trainer.compute, "git_commit": provenance.git_commit(),
            "method": method_of(cfg.train), "ray_counts": setup.pool.counts, "not_computed": not_computed,
            "config": flatten(plain(cfg)), "phase_seconds": phases,
        }
        io.write_json(staging.path / "metrics.json", metrics)
        (staging.path / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))


@stage_main("train")
def main(cfg: DictConfig) -> None:
    print(summary(train_and_evaluate(cfg)))
