"""How the opacity of an object's parts evolves early in training (docs/design.md, "The
positive-opacity term").

``python benchmarks/opacity_probe.py DATASET OBJECT SPLIT_Z STEPS [train overrides ...]``: trains OBJECT
on DATASET and, after each step of 1, 2, 4, ... up to STEPS, renders up to 2000 of its positive
training rays whose true surface point lies above ``SPLIT_Z`` metres (for the bluebell, 0.12:
its flowers) and 2000 whose point lies below ``SPLIT_Z - 0.04`` (its pot), printing their mean
opacity and the share of the upper points in occupied cells of the occupancy grid. The schedule
(the learning rate's decay) is that of ``train.steps``, which an override sets. Needs a dataset
with depth maps (the true surface points come from them).
"""

from __future__ import annotations

import sys

import torch

from objnerf.cli import compose
from objnerf.train.engine.rays import camera_directions, intersect_aabb, world_rays
from objnerf.train.engine.trainer import Trainer, prepare
from objnerf.train.renderer import render_rays


def main(argv: list[str]) -> None:
    if len(argv) < 4:
        raise SystemExit(__doc__)
    data, obj, split_z, steps, *overrides = argv
    split_z, steps = float(split_z), int(steps)
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=unused", *overrides])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    pool = setup.pool
    dirs = camera_directions(pool.u, pool.v, trainer.intrinsics.fl_x, trainer.intrinsics.fl_y,
                             trainer.intrinsics.cx, trainer.intrinsics.cy)
    origins, directions, cos_theta = world_rays(trainer.poses()[pool.camera].detach(), dirs)
    points = origins + directions * (pool.depth_z / cos_theta)[:, None]
    known = pool.positive & (pool.depth_z > 0)
    upper = (known & (points[:, 2] > split_z)).nonzero()[:, 0][:2000]
    lower = (known & (points[:, 2] < split_z - 0.04)).nonzero()[:, 0][:2000]
    if len(upper) == 0 or len(lower) == 0:
        raise SystemExit(f"no positive ray with a known depth above {split_z} m or below {split_z - 0.04} m")

    def mean_opacity(rays: torch.Tensor) -> float:
        t_near, t_far = intersect_aabb(origins[rays], directions[rays], trainer.field.aabb)
        with torch.no_grad():
            out = render_rays(trainer.field, origins[rays], directions[rays], t_near, t_far, trainer.grid, setup.step,
                              setup.max_samples, torch.zeros(len(rays), 3), torch.full((len(rays),), 0.5),
                              early_stop_transmittance=cfg.train.early_stop_transmittance)
        return float(out.opacity.mean())

    print(f"{len(upper)} upper and {len(lower)} lower rays of {int(pool.positive.sum())} positive ones")
    print("step  upper opacity  lower opacity  upper points in occupied cells")
    report_at = {2**k for k in range(steps.bit_length())} | {steps}
    for step in range(1, steps + 1):
        trainer.train_step()
        if step in report_at:
            occupied = float(trainer.grid.is_occupied(points[upper]).float().mean())
            print(f"{step:4d}  {mean_opacity(upper):13.3g}  {mean_opacity(lower):13.3g}  {100 * occupied:5.1f} %", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
