"""How long the ray marcher takes on a trained field's batches (docs/performance.md).

``python tools/march_timing.py DATASET OBJECT STEPS``: trains OBJECT on DATASET with the default
config for STEPS steps, records the marcher's inputs of 6 more steps, and prints the median
seconds of one march with the fused marcher on every thread and on one, and with the plain
PyTorch reference, over 30 repeats of those inputs.
"""

from __future__ import annotations

import statistics
import sys
import time

import torch

from objnerf.cli import compose
from objnerf.train import render
from objnerf.train.trainer import Trainer, prepare


def median_seconds(march, calls: list, repeats: int = 30) -> float:
    times = []
    for _ in range(repeats):
        for args, kwargs in calls:
            start = time.perf_counter()
            march(*args, **kwargs)
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(data: str, obj: str, steps: int) -> None:
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    for _ in range(steps):
        trainer.train_step()
    calls, march = [], render.march_rays
    render.march_rays = lambda *args, **kwargs: calls.append((args, kwargs)) or march(*args, **kwargs)
    for _ in range(6):
        trainer.train_step()
    render.march_rays = march
    threads = torch.get_num_threads()
    print(f"after {steps} steps, {len(calls)} batches of {len(calls[0][0][0])} rays:")
    print(f"  fused, {threads} threads: {1000 * median_seconds(march, calls):.2f} ms")
    torch.set_num_threads(1)
    print(f"  fused, 1 thread: {1000 * median_seconds(march, calls):.2f} ms")
    torch.set_num_threads(threads)
    reference = [(args, {**kwargs, "use_fused": False}) for args, kwargs in calls]
    print(f"  reference, {threads} threads: {1000 * median_seconds(march, reference, 5):.2f} ms")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
