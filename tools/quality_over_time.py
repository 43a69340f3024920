"""Quality against training time for config overrides (docs/performance.md).

``python tools/quality_over_time.py DATASET OBJECT STEPS EVAL_STEPS... -- OVERRIDES...``: trains
OBJECT on DATASET with the default config and OVERRIDES (Hydra, say
``train.occupancy_resolution=64``) for STEPS steps, and at each of EVAL_STEPS prints a JSON line:
the step, the training seconds so far (steps only, not the evaluations), the mean samples a step
through the field so far, and the test views' IoU and depth MAE.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from objnerf.bench import evaluate_now, train_config
from objnerf.train.trainer import Trainer, prepare


def main(data: str, obj: str, steps: int, eval_steps: set[int], overrides: list[str]) -> None:
    cfg = train_config(Path(data), steps, *overrides, obj=obj)
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    trained, samples = 0.0, 0
    for step in range(1, steps + 1):
        start = time.perf_counter()
        _, count = trainer.train_step()
        trained += time.perf_counter() - start
        samples += count
        if step in eval_steps:
            print(json.dumps({"step": step, "train_s": round(trained, 1), "mean_samples": samples // step,
                              **evaluate_now(cfg, trainer)}), flush=True)


if __name__ == "__main__":
    args = sys.argv[1:]
    if "--" not in args or args.index("--") < 3:
        sys.exit(__doc__)
    split = args.index("--")
    main(args[0], args[1], int(args[2]), {int(a) for a in args[3:split]}, args[split + 1:])
