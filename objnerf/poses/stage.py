"""``python -m objnerf.poses``: the poses training starts from.

    python -m objnerf.poses in_dir=D out_dir=E poses=ideal|noise|sfm poses.sigma_t=0.02 \\
        poses.sigma_r_deg=3.0 seed=0

Writes a derived dataset (docs/interface.md) that reuses ``in_dir``'s images, depth and masks. A
frame's ``transform_matrix`` becomes the corrupted or estimated pose, and ``gt_transform_matrix``
keeps the truth. ``poses=noise`` corrupts training frames only. ``poses=sfm`` estimates every
frame's pose, as a SLAM system would: training frames are mapped, test frames are registered in
the same model without being mapped from. Frames of either split that do not register are left
out of the dataset and counted in ``report.json``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from objnerf import io
from objnerf.cli import stage_main
from objnerf.config import plain
from objnerf.dataset import TRANSFORMS, DatasetWriter, derive, load_dataset
from objnerf.errors import ConfigError
from objnerf.evaluation.poses import pose_error_summary
from objnerf.io import check_output_dir
from objnerf.poses.noise import perturb_poses


def derive_poses(cfg: DictConfig) -> Path:
    if Path(cfg.in_dir).absolute() == Path(cfg.out_dir).absolute():
        raise ConfigError("out_dir", "must differ from in_dir (the source dataset is never changed)")
    check_output_dir(Path(cfg.out_dir), TRANSFORMS)  # fail now, not after minutes of SfM
    source = load_dataset(cfg.in_dir)
    kind = cfg.poses.kind
    train, test = source.split("train"), source.split("test")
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
        result = estimate_poses(source, train, cfg.poses, workdir=out_dir.with_name(f".{out_dir.name}.sfm.partial"),
                                seed=cfg.seed, test_frames=test)
        new_pose = {**result.poses, **result.test_poses}
        report.update(_sfm_report(result, train, test))
    else:
        raise ConfigError("poses", f"unknown kind {kind!r}; allowed: ideal, noise, sfm")

    # a test frame keeps its true pose unless the pose source estimates it (sfm); a training
    # frame without a pose (sfm, unregistered) and an estimated test frame without one are left out
    frames = []
    for frame in source.frames:
        if frame.name in new_pose:
            frames.append(dataclasses.replace(frame, transform_matrix=new_pose[frame.name]))
        elif frame.split == "test" and kind != "sfm":
            frames.append(frame)
    report.update(_errors([f for f in frames if f.split == "train"]))
    if kind == "sfm":
        test_errors = _errors([f for f in frames if f.split == "test"])
        report.update({f"test_{key}": value for key, value in test_errors.items()})
    report["runtime_s"] = time.perf_counter() - start
    with DatasetWriter(cfg.out_dir) as writer:
        stage = {"stage": "poses", "config": plain(cfg), "seed": cfg.seed}
        writer.commit(derive(source, writer.out_dir, frames=frames, stage=stage), report)
    return writer.out_dir


def _errors(frames: list) -> dict[str, float]:
    """Pose errors of ``frames`` against the truth (NaN where there are none)."""
    if not frames:
        return pose_error_summary(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))
    return pose_error_summary(np.stack([f.transform_matrix for f in frames]),
                              np.stack([f.gt_transform_matrix for f in frames]))


def _sfm_report(result, train: list, test: list) -> dict:
    return {"n_registered": len(result.poses), "registered_fraction": len(result.poses) / len(train),
            "unregistered_frames": sorted(f.name for f in train if f.name not in result.poses),
            "n_test_frames": len(test), "n_test_registered": len(result.test_poses),
            "unregistered_test_frames": sorted(f.name for f in test if f.name not in result.test_poses),
            "test_inliers": result.test_inliers,
            "alignment_inliers": result.alignment_inliers,
            "mean_keypoints_per_image": result.keypoints_per_image,
            # the kept model's figures, and every attempt (rejected ones with their failures)
            "quality": result.quality.as_dict(),
            "mapping_attempts": len(result.attempts),
            "rejected_models": sum(1 for a in result.attempts if a["failures"]),
            "attempts": result.attempts,
            "sfm_seconds": result.seconds}


@stage_main("poses")
def main(cfg: DictConfig) -> None:
    out = derive_poses(cfg)
    print(f"wrote {out}")

