"""The tables' Adam step inside the encoding's backward against the optimiser's step
(docs/performance.md, seventeenth round), timed in one process so that both see the same hour.

``python tools/table_step_ab.py late DATASET STATE THREADS BLOCKS``: loads the trainer state
STATE of the cup (``tools/profile_step.py DATASET cup 2000 STATE`` saves one), takes 10 steps,
then BLOCKS blocks of 20 steps alternating the two (the order flipped every other block) and
prints each one's median milliseconds a step and its blocks.

``python tools/table_step_ab.py schedule DATASET``: two trainers of the cup with the default
config, one of each, through the whole schedule in alternating 50-step blocks; prints each
one's seconds (and by quarters) and whether their fields end bit for bit the same.
"""

from __future__ import annotations

import statistics
import sys
import time

import torch

from objnerf import provenance
from objnerf.cli import compose
from objnerf.train.trainer import Trainer, prepare

LABELS = ("in the backward", "by the optimiser")


def trainer_of(data: str) -> Trainer:
    cfg = compose("train", [f"data={data}", "object=cup", "out_dir=/nonexistent"])
    return Trainer(cfg, prepare(cfg), torch.device("cpu"))


def in_turn(block: int) -> tuple[str, ...]:
    return LABELS if block % 2 == 0 else LABELS[::-1]


def late(data: str, state: str, threads: int, blocks: int) -> None:
    provenance.set_threads(threads)
    run = trainer_of(data)
    run.load(torch.load(state, weights_only=False))
    table_step = run.field.encoding.table_step
    for _ in range(10):
        run.train_step()
    milliseconds: dict[str, list[float]] = {label: [] for label in LABELS}
    for block in range(blocks):
        for label in in_turn(block):
            run.field.encoding.table_step = table_step if label == LABELS[0] else None
            start = time.perf_counter()
            for _ in range(20):
                run.train_step()
            milliseconds[label].append(1000 * (time.perf_counter() - start) / 20)
    for label, values in milliseconds.items():
        print(f"{label}: {statistics.median(values):.1f} ms a step (blocks: {' '.join(f'{v:.1f}' for v in values)})")


def schedule(data: str) -> None:
    runs = {label: trainer_of(data) for label in LABELS}
    runs[LABELS[1]].field.encoding.table_step = None
    steps = runs[LABELS[0]].cfg.train.steps
    blocks = steps // 50
    quarters = {label: [0.0] * 4 for label in LABELS}
    for block in range(blocks):
        for label in in_turn(block):
            start = time.perf_counter()
            for _ in range(50):
                runs[label].train_step()
            quarters[label][4 * block // blocks] += time.perf_counter() - start
    for label, seconds in quarters.items():
        print(f"{label}: {sum(seconds):.1f} s for {50 * blocks} steps (by quarters {' '.join(f'{s:.1f}' for s in seconds)})")
    a, b = (run.field.state_dict() for run in runs.values())
    print("fields bit for bit the same:", all(torch.equal(a[k], b[k]) for k in a))


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "late":
        late(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))
    elif len(sys.argv) == 3 and sys.argv[1] == "schedule":
        schedule(sys.argv[2])
    else:
        sys.exit(__doc__)
