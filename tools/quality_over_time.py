"""Quality against training time for config overrides (docs/performance.md).

``python tools/quality_over_time.py DATASET OBJECT STEPS EVAL_STEPS... -- OVERRIDES... [-- OVERRIDES...]``

Trains OBJECT on DATASET with the default config and each group of OVERRIDES (Hydra, say
``train.occupancy_resolution=64``; an empty group is the default) for STEPS steps, and at each of
EVAL_STEPS prints a JSON line per group: the group, the step, the training seconds so far (steps
only, not the evaluations), the mean samples a step through the field so far, and the test
views' IoU and depth MAE. STEPS is the run's ``train.steps``, so the learning rate decays over
STEPS: a 150-step run is not the first 150 steps of a 2000-step one.

With several groups the trainers live in one process and take their steps in turn, one step
each, so that the machine's drift in speed (tens of percent over half an hour here) falls on
every group alike; compare their seconds with each other, not with another run's.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from objnerf.bench import evaluate_now, train_config
from objnerf.train.trainer import Trainer, prepare


def main(data: str, obj: str, steps: int, eval_steps: set[int], groups: list[list[str]]) -> None:
    configs = [train_config(Path(data), steps, *overrides, obj=obj) for overrides in groups]
    trainers = [Trainer(cfg, prepare(cfg), torch.device("cpu")) for cfg in configs]
    trained = [0.0] * len(trainers)
    samples = [0] * len(trainers)
    for step in range(1, steps + 1):
        for i, trainer in enumerate(trainers):
            start = time.perf_counter()
            _, count = trainer.train_step()
            trained[i] += time.perf_counter() - start
            samples[i] += count
        if step in eval_steps:
            for i, (cfg, trainer) in enumerate(zip(configs, trainers)):
                print(json.dumps({"overrides": " ".join(groups[i]), "step": step, "train_s": round(trained[i], 1),
                                  "mean_samples": samples[i] // step, **evaluate_now(cfg, trainer)}), flush=True)


def split_groups(args: list[str]) -> list[list[str]]:
    """The override groups after the first ``--``, one per ``--``."""
    groups: list[list[str]] = []
    for arg in args:
        if arg == "--":
            groups.append([])
        else:
            groups[-1].append(arg)
    return groups


if __name__ == "__main__":
    args = sys.argv[1:]
    if "--" not in args or args.index("--") < 3:
        sys.exit(__doc__)
    first = args.index("--")
    main(args[0], args[1], int(args[2]), {int(a) for a in args[3:first]}, split_groups(args[first:]))
