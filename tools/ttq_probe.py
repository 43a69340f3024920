"""``python tools/ttq_probe.py OVERRIDES [OVERRIDES ...]``: the step at which the bench's cup
first reaches the bench's quality (test views at depth MAE <= 1 cm and IoU >= 95 %, checked every
2 s of training, as ``objnerf/bench.py`` checks it), once per argument; an argument holds one or
more training overrides separated by spaces, e.g.::

    python tools/ttq_probe.py train.positive_opacity_weight=0 "train.lr_start_factor=4 train.lr_start_steps=200"

Run the bench once first: it renders the cup into ``results/bench-data``. Gives up after 400 steps.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

from objnerf import bench
from objnerf.train.trainer import Trainer, prepare

DATA = Path("results/bench-data/cup-320x240-100")


def steps_to_quality(overrides: str, most_steps: int = 400, check_every_s: float = 2.0) -> tuple[int | None, float]:
    cfg = bench.train_config(DATA, 2000, *overrides.split())  # the schedule's length sets the learning-rate decay
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    trained, next_check = 0.0, check_every_s
    while trainer.step_index < most_steps:
        start = time.perf_counter()
        trainer.train_step()
        trained += time.perf_counter() - start
        if trained >= next_check:
            next_check = trained + check_every_s
            metrics = bench.evaluate_now(cfg, trainer)
            if metrics["depth_mae_cm"] is not None and metrics["depth_mae_cm"] <= bench.TTQ_MAE_CM and metrics["iou"] >= bench.TTQ_IOU:
                return trainer.step_index, trained
    return None, trained


if __name__ == "__main__":
    if len(sys.argv) < 2 or not (DATA / "transforms.json").exists():
        sys.exit(__doc__)
    for override in sys.argv[1:]:
        step, seconds = steps_to_quality(override)
        print(f"{override}: " + (f"quality at step {step}, {seconds:.1f} s of training" if step else f"not within 400 steps ({seconds:.1f} s)"),
              flush=True)
