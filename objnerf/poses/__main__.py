"""``python -m objnerf.poses``: the poses training starts from.

    python -m objnerf.poses in_dir=D out_dir=E poses=ideal|noise|sfm poses.sigma_t=0.02 \\
        poses.sigma_r_deg=3.0 seed=0

Writes a derived dataset (CONTRACT.md) that reuses ``in_dir``'s images, depth and masks. Only
training frames change: their ``transform_matrix`` becomes the corrupted or estimated pose, and
``gt_transform_matrix`` keeps the truth. With ``poses=sfm``, training frames that do not register
are left out of the dataset and counted in ``report.json``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from objnerf import io
from objnerf.cli import plain, stage_main
from objnerf.dataset import TRANSFORMS, DatasetWriter, derive, load_dataset
from objnerf.io import check_output_dir
from objnerf.errors import ConfigError
from objnerf.poses.metrics import pose_error_summary
from objnerf.poses.noise import perturb_poses


def derive_poses(cfg: DictConfig) -> Path:
    if Path(cfg.in_dir).absolute() == Path(cfg.out_dir).absolute():
        raise ConfigError("out_dir", "must differ from in_dir (the source dataset is never changed)")
    check_output_dir(Path(cfg.out_dir), TRANSFORMS)  # fail now, not after minutes of SfM
    source = load_dataset(cfg.in_dir)
    kind = cfg.poses.kind
    train = source.split("train")
    start = time.perf_counter()
    report: dict = {"stage": "poses", "kind": kind, "n_train_frames": len(train)}
    new_pose: dict[str, np.ndarray] = {}
    if kind == "ideal":
        new_pose = {frame.name: frame.gt_transform_matrix for frame in train}
    elif kind == "noise":
        if cfg.poses.sigma_t < 0:
            raise ConfigError("poses.sigma_t", f"must be >= 0 metres, got {cfg.poses.sigma_t}")
        if cfg.poses.sigma_r_deg < 0:
            raise ConfigError("poses.sigma_r_deg", f"must be >= 0 degrees, got {cfg.poses.sigma_r_deg}")
        noisy = perturb_poses(np.stack([f.gt_transform_matrix for f in train]), cfg.poses.sigma_t,
                              cfg.poses.sigma_r_deg, cfg.seed)
        new_pose = {frame.name: pose for frame, pose in zip(train, noisy)}
    elif kind == "sfm":
        from objnerf.poses.sfm import estimate_poses

        out_dir = Path(cfg.out_dir).absolute()
        io.remove_stale_staging(out_dir)  # what a killed attempt left, its COLMAP folder too
        # beside the output, so that a killed run's folder is found and removed by the rerun
        result = estimate_poses(source, train, cfg.poses, workdir=out_dir.with_name(f".{out_dir.name}.sfm.partial"))
        new_pose = result.poses
        report.update({"n_registered": len(result.poses), "registered_fraction": len(result.poses) / len(train),
                       "unregistered_frames": sorted(f.name for f in train if f.name not in result.poses),
                       "alignment_inliers": result.alignment_inliers,
                       "mean_keypoints_per_image": result.keypoints_per_image})
    else:
        raise ConfigError("poses", f"unknown kind {kind!r}; allowed: ideal, noise, sfm")

    frames = []
    for frame in source.frames:
        if frame.split != "train":
            frames.append(frame)
        elif frame.name in new_pose:
            frames.append(dataclasses.replace(frame, transform_matrix=new_pose[frame.name]))
    kept = [f for f in frames if f.split == "train"]
    errors = pose_error_summary(np.stack([f.transform_matrix for f in kept]), np.stack([f.gt_transform_matrix for f in kept]))
    report.update(errors)
    report["runtime_s"] = time.perf_counter() - start
    with DatasetWriter(cfg.out_dir) as writer:
        stage = {"stage": "poses", "config": plain(cfg), "seed": cfg.seed}
        writer.commit(derive(source, writer.out_dir, frames=frames, stage=stage), report)
    return writer.out_dir


@stage_main("poses")
def main(cfg: DictConfig) -> None:
    out = derive_poses(cfg)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
