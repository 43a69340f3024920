"""What each of the first steps costs, and why (docs/performance.md, twelfth round).

``python tools/early_steps.py DATASET OBJECT STEPS [train overrides ...]``: trains OBJECT on
DATASET with the bench's config (the default, on a 2000-step schedule) for STEPS steps and
prints a line a step: its milliseconds (optimisation and grid refresh), the samples through the
field, and after it the share of the occupancy grid's cells marked occupied and the mean of their
density estimates (the grid marks a cell above the smaller of that mean and its threshold).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

from objnerf import bench
from objnerf.train.trainer import Trainer, prepare


def main(data: str, obj: str, steps: int, overrides: list[str]) -> None:
    cfg = bench.train_config(Path(data), 2000, *overrides, obj=obj)
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    grid = trainer.grid
    print(f"grid threshold: density {grid.threshold:.3g}")
    for _ in range(steps):
        start = time.perf_counter()
        _, samples = trainer.train_step()
        ms = 1000 * (time.perf_counter() - start)
        print(f"step {trainer.step_index}: {ms:.0f} ms, {samples} samples, "
              f"{100 * float(grid.occupied.float().mean()):.1f} % of cells occupied, mean estimate {float(grid.density.mean()):.3g}",
              flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:])
