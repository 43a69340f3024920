"""Where a training step's time goes (docs/performance.md).

``python tools/profile_step.py DATASET OBJECT STEPS``: trains OBJECT on DATASET with the default
config for STEPS steps, times the next 30 steps (median) and prints torch's profile of 16 more,
operators by their own time.
"""

from __future__ import annotations

import statistics
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile

from objnerf.cli import compose
from objnerf.train.trainer import Trainer, prepare


def main(data: str, obj: str, steps: int) -> None:
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    for _ in range(steps):
        trainer.train_step()
    seconds, samples = [], []
    for _ in range(30):
        start = time.perf_counter()
        _, count = trainer.train_step()
        seconds.append(time.perf_counter() - start)
        samples.append(count)
    print(f"after {steps} steps: median step {1000 * statistics.median(seconds):.1f} ms, "
          f"{statistics.median(samples):.0f} samples through the field")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(16):
            trainer.train_step()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
