"""Where a late training step's time goes, phase by phase (docs/performance.md).

``python tools/step_phases.py DATASET OBJECT STATE [STEPS]``: loads the trainer state STATE
(``tools/profile_step.py DATASET OBJECT 2000 STATE`` saves one), takes 10 steps to settle, then
times STEPS more (default 60) with a clock around each phase of a step: marching, the no-grad
early-termination pass (its C++ rounds alone beside it), the field's forward pass,
compositing (its forward; its backward is in the backward pass's), the loss, the backward pass,
the optimiser step (the MLPs' weights: the hash tables are stepped inside the backward pass,
``fused.TableStepInBackward``) and the occupancy grid's refreshes; "other" is the rest of the step (drawing
and casting the rays, gathering their pixels, bookkeeping).
Milliseconds a step, and the median samples a step marched, evaluated by the rounds and kept.
The default config, on every core (``train.threads: 0``).

The torch profiler (``tools/profile_step.py``) does not see into the C++ calls and splits the
backward pass by operator; this splits the step as the trainer takes it.
"""

from __future__ import annotations

import collections
import statistics
import sys
import time
from collections.abc import Callable

import torch

from objnerf.cli import compose
from objnerf.train import fused, losses, optim, render, trainer
from objnerf.train.field import ObjectField

seconds: dict[str, float] = collections.defaultdict(float)
counts: dict[str, list[int]] = collections.defaultdict(list)


def timed(owner, name: str, label: str, count: Callable | None = None) -> None:
    """Replace ``owner.name`` by a wrapper adding its wall time to ``seconds[label]``."""
    original = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        result = original(*args, **kwargs)
        seconds[label] += time.perf_counter() - start
        if count is not None:
            counts[label].append(count(args, result))
        return result

    setattr(owner, name, wrapper)


class TimedExtension:
    """The fused extension, with its rounds of early termination timed and counted."""

    def __init__(self, extension):
        self.extension = extension

    def __getattr__(self, name):
        return getattr(self.extension, name)

    def density_in_rounds(self, *args):
        start = time.perf_counter()
        result = self.extension.density_in_rounds(*args)
        seconds["  its C++ rounds"] += time.perf_counter() - start
        counts["evaluated"].append(int(result[3].sum()))
        return result


def main(data: str, obj: str, state: str, steps: int) -> None:
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent"])
    run = trainer.Trainer(cfg, trainer.prepare(cfg), torch.device("cpu"))
    run.load(torch.load(state, weights_only=False))
    extension = TimedExtension(fused.extension())
    fused.extension = lambda: extension
    timed(render, "march_rays", "march", lambda args, out: len(out.ray_indices))
    timed(render, "terminate_early", "early termination")
    timed(ObjectField, "__call__", "field forward")
    timed(render, "composite", "compositing")
    timed(losses, "total_loss", "loss")
    timed(torch.Tensor, "backward", "backward")
    timed(optim.Adam, "step", "optimiser step")
    timed(render.OccupancyGrid, "update", "grid refresh")
    for _ in range(10):
        run.train_step()
    seconds.clear()
    counts.clear()
    kept = []
    start = time.perf_counter()
    for _ in range(steps):
        kept.append(run.train_step()[1])
    total = time.perf_counter() - start
    print(f"{steps} steps after step {run.step_index - steps}: {1000 * total / steps:.1f} ms a step; samples a step "
          f"(medians): {statistics.median(counts['march']):.0f} marched, "
          f"{statistics.median(counts['evaluated']) if counts['evaluated'] else 0:.0f} evaluated in rounds, "
          f"{statistics.median(kept):.0f} kept")
    for label in ("march", "early termination", "  its C++ rounds", "field forward", "compositing", "loss", "backward",
                  "optimiser step", "grid refresh"):
        print(f"  {label:20s} {1000 * seconds[label] / steps:6.2f} ms")
    phases = sum(v for k, v in seconds.items() if not k.startswith(" "))
    print(f"  {'other':20s} {1000 * (total - phases) / steps:6.2f} ms")


if __name__ == "__main__":
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]) if len(sys.argv) == 5 else 60)
