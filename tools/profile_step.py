"""Where a training step's time goes (docs/performance.md).

``python tools/profile_step.py DATASET OBJECT STEPS [STATE]``: trains OBJECT on DATASET with the
default config for STEPS steps, times the next 30 steps (median) and prints torch's profile of 16
more, operators by their own time. With STATE (a file), the trainer's state after STEPS steps is
saved there, and loaded instead of training when the file exists (the 2000 steps take minutes;
delete the file after changing what training computes).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from objnerf.cli import compose
from objnerf.train.trainer import Trainer, prepare


def main(data: str, obj: str, steps: int, state: Path | None = None) -> None:
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    if state is not None and state.exists():
        trainer.load(torch.load(state, weights_only=False))
        if trainer.step_index != steps:
            sys.exit(f"{state} holds the state after {trainer.step_index} steps, not {steps}")
    else:
        for _ in range(steps):
            trainer.train_step()
        if state is not None:
            torch.save(trainer.state(), state)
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
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), Path(sys.argv[4]) if len(sys.argv) == 5 else None)
