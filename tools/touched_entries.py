"""How much of the hash tables one training step touches (docs/performance.md, "fourth round").

``python tools/touched_entries.py DATASET OBJECT STEPS``: trains OBJECT on DATASET with the
default config for STEPS steps, then takes one more step and prints, level by level, the share of
table entries the step's samples reach (their 8 corners each) and the share of 64-byte cache
lines those entries lie in. An optimiser that visits only touched values (lazy or sparse Adam)
can save memory traffic only on the lines nobody touched.
"""

from __future__ import annotations

import sys

import torch

from objnerf.cli import compose
from objnerf.train import fused
from objnerf.train.encoding import cell_and_weights, corner_indices
from objnerf.train.trainer import Trainer, prepare

LINE_BYTES = 64


def main(data: str, obj: str, steps: int) -> None:
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    for _ in range(steps):
        trainer.train_step()
    encoding = trainer.field.encoding
    if not isinstance(encoding, fused.HashGridFused):
        sys.exit("touched_entries: needs the fused kernels (it reads the points their backward gets)")
    captured: list[torch.Tensor] = []
    backward = fused._HashGridFunction.backward

    def recording(ctx, grad_out):
        captured.append(ctx.saved_tensors[0].clone())  # the step's encoded points, in [0, 1]^3
        return backward(ctx, grad_out)

    fused._HashGridFunction.backward = staticmethod(recording)
    try:
        trainer.train_step()
    finally:
        fused._HashGridFunction.backward = staticmethod(backward)
    points = captured[-1]
    config = encoding.config
    entries_per_line = LINE_BYTES // (4 * config.features_per_level)
    print(f"after {steps} steps: {len(points)} samples through the field's backward")
    print("level | resolution | dense | entries touched | share of the table | share of its lines")
    entries = lines = 0
    for level, resolution in enumerate(encoding.resolutions):
        cell, _ = cell_and_weights(points, resolution)
        index = corner_indices(cell, resolution, config.table_size, config.level_is_dense(resolution)).flatten()
        touched, touched_lines = len(index.unique()), len((index // entries_per_line).unique())
        entries, lines = entries + touched, lines + touched_lines
        print(f"{level} | {resolution} | {config.level_is_dense(resolution)} | {touched} | "
              f"{touched / config.table_size:.3f} | {touched_lines * entries_per_line / config.table_size:.3f}")
    total = config.levels * config.table_size
    print(f"all levels: {entries / total:.3f} of the entries, {lines * entries_per_line / total:.3f} of the lines")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
