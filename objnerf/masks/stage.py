"""``python -m objnerf.masks``: the instance masks training sees.

    python -m objnerf.masks in_dir=D out_dir=E masks=ideal|noise|segmenter|files \\
        masks.target_iou=0.8 masks.dir=PATH seed=0

Writes a derived dataset (docs/interface.md) that reuses ``in_dir``'s images, depth and poses. Only
training frames change: their ``instance_path`` points at the new masks, ``gt_instance_path``
keeps the truth. ``report.json`` has, per object, the mean / min / max IoU of the training masks
against the truth (over the frames where the object is visible).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from objnerf import io
from objnerf.cli import stage_main
from objnerf.config import plain
from objnerf.dataset import TRANSFORMS, Dataset, DatasetWriter, Frame, derive, load_dataset
from objnerf.errors import ConfigError, ObjnerfError
from objnerf.evaluation.image import mask_iou as iou
from objnerf.io import check_output_dir
from objnerf.masks.noise import corrupt_instances
from objnerf.masks.segmenter import segment_frame

KINDS = ("ideal", "noise", "segmenter", "files")


def frame_seed(seed: int, index: int) -> np.random.Generator:
    """One generator per frame, so a frame's noise does not depend on which frames came before."""
    return np.random.default_rng([seed, index])


def make_masks(cfg, source: Dataset, frame: Frame, index: int) -> np.ndarray:
    """The new instance map of one training frame."""
    kind = cfg.masks.kind
    truth = io.read_instances(frame.gt_instance_path)
    if kind == "noise":
        return corrupt_instances(truth, [o.id for o in source.objects], cfg.masks.target_iou,
                                 cfg.masks.tolerance, cfg.masks.min_pixels, frame_seed(cfg.seed, index))
    if kind == "segmenter":
        depth = io.read_depth(frame.depth_path) if frame.depth_path is not None else None
        return segment_frame(io.read_rgb(frame.image_path), depth, frame, source.objects, source.intrinsics,
                             cfg.masks.iterations, cfg.masks.use_depth, cfg.seed)
    path = Path(cfg.masks.dir) / f"{frame.name}.png"
    if not path.is_file():
        raise ObjnerfError(path, f"mask file missing (masks.dir must hold one uint16 PNG per training frame, named like {frame.name}.png)")
    ids = io.read_instances(path)
    if ids.shape != (source.intrinsics.h, source.intrinsics.w):
        raise ObjnerfError(path, f"mask is {ids.shape[1]}x{ids.shape[0]}, the dataset's images are "
                           f"{source.intrinsics.w}x{source.intrinsics.h}")
    undeclared = np.setdiff1d(np.unique(ids), [0, *(o.id for o in source.objects)])
    if undeclared.size:
        raise ObjnerfError(path, f"instance ids {undeclared.tolist()} are not objects of the dataset")
    return ids


def check_config(cfg) -> None:
    kind = cfg.masks.kind
    if kind not in KINDS:
        raise ConfigError("masks", f"unknown kind {kind!r}; allowed: {', '.join(KINDS)}")
    if kind == "noise":
        if not 0 < cfg.masks.target_iou <= 1:
            raise ConfigError("masks.target_iou", f"must be in (0, 1], got {cfg.masks.target_iou}")
        if not 0 < cfg.masks.tolerance < 0.5:
            raise ConfigError("masks.tolerance", f"must be in (0, 0.5), got {cfg.masks.tolerance}")
    if kind == "segmenter" and cfg.masks.method != "grabcut":
        raise ConfigError("masks.method", f"unknown segmenter {cfg.masks.method!r}; allowed: grabcut")
    if kind == "files" and not Path(cfg.masks.dir).is_dir():
        raise ConfigError("masks.dir", f"{cfg.masks.dir} is not a folder")


def iou_report(source: Dataset, frames: list[Frame]) -> dict:
    per_object: dict[str, list[float]] = {o.name: [] for o in source.objects}
    for frame in frames:
        if frame.split != "train":
            continue
        used, truth = io.read_instances(frame.instance_path), io.read_instances(frame.gt_instance_path)
        for obj in source.objects:
            if np.any(truth == obj.id):
                per_object[obj.name].append(iou(used == obj.id, truth == obj.id))
    return {name: {"mean_iou": float(np.mean(v)), "min_iou": float(np.min(v)), "max_iou": float(np.max(v)),
                   "n_frames": len(v)} if v else {"n_frames": 0} for name, v in per_object.items()}


def derive_masks(cfg: DictConfig) -> Path:
    check_config(cfg)
    if Path(cfg.in_dir).absolute() == Path(cfg.out_dir).absolute():
        raise ConfigError("out_dir", "must differ from in_dir (the source dataset is never changed)")
    check_output_dir(Path(cfg.out_dir), TRANSFORMS)
    source = load_dataset(cfg.in_dir)
    start = time.perf_counter()
    with DatasetWriter(cfg.out_dir) as writer:
        frames = []
        train_frames = [(i, f) for i, f in enumerate(source.frames) if f.split == "train"]
        new_paths: dict[int, Path] = {}
        if cfg.masks.kind != "ideal":
            for index, frame in tqdm(train_frames, desc=f"masks ({cfg.masks.kind})", unit="frame", dynamic_ncols=True):
                ids = make_masks(cfg, source, frame, index)
                io.write_instances(writer.staged(f"instances/{frame.name}.png"), ids)
                new_paths[index] = writer.final(f"instances/{frame.name}.png")
        for index, frame in enumerate(source.frames):
            if index in new_paths:
                frame = dataclasses.replace(frame, instance_path=new_paths[index])
            elif frame.split == "train":
                frame = dataclasses.replace(frame, instance_path=frame.gt_instance_path)
            frames.append(frame)
        dataset = derive(source, writer.out_dir, frames=frames,
                         stage={"stage": "masks", "config": plain(cfg), "seed": cfg.seed})
        # the IoU report reads the staged files, which is where the new masks are until commit
        staged_frames = [dataclasses.replace(f, instance_path=writer.path / "instances" / f"{f.name}.png")
                         if i in new_paths else f for i, f in enumerate(frames)]
        report = {"stage": "masks", "kind": cfg.masks.kind, "per_object": iou_report(source, staged_frames),
                  "runtime_s": time.perf_counter() - start}
        writer.commit(dataset, report)
    return writer.out_dir


@stage_main("masks")
def main(cfg: DictConfig) -> None:
    out = derive_masks(cfg)
    report = io.read_json(out / "report.json")
    summary = ", ".join(f"{name} {r['mean_iou']:.3f}" for name, r in report["per_object"].items() if r["n_frames"])
    print(f"wrote {out}: mean training-mask IoU {summary}")

