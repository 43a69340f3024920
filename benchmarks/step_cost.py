"""The part of a training step that does not shrink with its batch (docs/performance.md, "Where a
step's time goes").

``python benchmarks/step_cost.py DATASET [THREADS [WARMUP [RAYS,RAYS,...]]]``: trains the cup of
DATASET with the bench's config (``objnerf.bench.train_config``, 2000 steps) for WARMUP steps
(default 1500: a settled field), then times single steps at each batch size of RAYS (default
512,1024,2048,4096,8192 rays), the sizes interleaved, 12 steps each, and fits the step's seconds
by least squares as ``t = fixed + per_sample * samples``. The steps are timed apart from the
occupancy grid's refreshes. For example, on the bench's dataset with its two threads::

    python benchmarks/step_cost.py results/bench-data/cup-320x240-100 2
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from objnerf import provenance
from objnerf.bench import train_config
from objnerf.train.engine.trainer import Trainer, prepare

REPEATS = 12


def main(dataset: Path, threads: int, warmup: int, batches: list[int]) -> None:
    if not (dataset / "transforms.json").exists():
        sys.exit(f"{dataset} is not a dataset (no transforms.json)")
    cfg = train_config(dataset, 2000)
    provenance.set_threads(threads)
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    for _ in range(warmup):
        trainer.train_step()
    steps = []  # (rays, samples, seconds)
    for _ in range(REPEATS):
        for rays in batches:
            trainer.rays_per_step = rays
            start = time.perf_counter()
            _, samples = trainer.optimise()
            steps.append((rays, samples, time.perf_counter() - start))
            trainer.step_index += 1  # no refresh inside the timed steps
    table = np.array(steps, dtype=float)
    design = np.stack([np.ones(len(table)), table[:, 1]], axis=1)
    (fixed, per_sample), *_ = np.linalg.lstsq(design, table[:, 2], rcond=None)
    for rays in batches:
        rows = [s for s in steps if s[0] == rays]
        print(f"rays {rays:5d}: {statistics.median(s[1] for s in rows):8.0f} samples, "
              f"{1e3 * statistics.median(s[2] for s in rows):7.2f} ms a step (median of {len(rows)})")
    print(f"{threads} thread(s) after {warmup} steps: {1e3 * fixed:.2f} ms a step + {1e6 * per_sample:.3f} us a sample "
          f"(least squares over {len(steps)} steps)")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 2, int(sys.argv[3]) if len(sys.argv) > 3 else 1500,
         [int(r) for r in sys.argv[4].split(",")] if len(sys.argv) > 4 else [512, 1024, 2048, 4096, 8192])
