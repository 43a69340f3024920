"""The fused hash encoding's AVX-512 paths against its scalar loops (docs/performance.md).

``python tools/encoding_paths.py kernels``: forward, backward, and backward with the points'
gradient on 40,000 points along random rays through the middle of the box (as training samples
lie), with the default 2^19 tables and with 2^12 ones that fit in cache (what is left then is
the arithmetic), each path timed in turn, three rounds, medians of 15 calls.

``python tools/encoding_paths.py train DATASET OBJECT STEPS [OVERRIDE ...]``: two trainers of the
default config (plus overrides; the learning-rate schedule stays ``train.steps``'), one on each
path, STEPS steps, a step each in turn from step 0, so that the machine's drift falls on both;
cumulative training seconds at a few steps, and whether the two tables came out bit for bit the
same (they should: the paths round alike).
"""

from __future__ import annotations

import statistics
import sys
import time

import torch

from objnerf.train import fused
from objnerf.train.allocator import reuse_freed_memory
from objnerf.train.encoding import HashGridConfig


class _Path:
    """The extension with its ``vectorised`` flag fixed, for the trainer's calls."""

    def __init__(self, extension, vectorised: bool):
        self.extension, self.vectorised = extension, vectorised

    def forward(self, *args):
        return self.extension.forward(*args, vectorised=self.vectorised)

    def backward(self, *args):
        return self.extension.backward(*args, vectorised=self.vectorised)

    def __getattr__(self, name):
        return getattr(self.extension, name)


def points_along_rays(n: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    origins = torch.rand(n // 64 + 1, 3, generator=generator) * 0.5 + 0.25
    directions = torch.nn.functional.normalize(torch.randn(len(origins), 3, generator=generator), dim=1)
    steps = torch.arange(64) / 512
    return (origins[:, None] + steps[None, :, None] * directions[:, None]).reshape(-1, 3).clamp(0, 1)[:n].contiguous()


def median_ms(call, repeats: int = 15) -> float:
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        seconds.append(time.perf_counter() - start)
    return 1000 * statistics.median(seconds)


def kernels() -> None:
    reuse_freed_memory()  # as training does: the 67 MB gradient is not page-faulted in each call
    extension = fused.extension()
    points = points_along_rays(40_000)
    upstream = torch.randn(len(points), 32, generator=torch.Generator().manual_seed(1))
    for log2_size in (19, 12):
        config = HashGridConfig(levels=16, log2_table_size=log2_size, features_per_level=2, base_resolution=16,
                                finest_resolution=2048)
        resolutions = config.resolutions()
        dense = [config.level_is_dense(r) for r in resolutions]
        tables = torch.rand(16, 2**log2_size, 2, generator=torch.Generator().manual_seed(2)) * 2e-4 - 1e-4
        for round_ in range(3):
            for vectorised in (True, False):
                times = [median_ms(lambda: extension.forward(points, tables, resolutions, dense, vectorised=vectorised)),
                         median_ms(lambda: extension.backward(upstream, points, tables, resolutions, dense, False,
                                                              vectorised=vectorised)),
                         median_ms(lambda: extension.backward(upstream, points, tables, resolutions, dense, True,
                                                              vectorised=vectorised))]
                print(f"2^{log2_size} tables, round {round_ + 1}, {'vectorised' if vectorised else 'scalar    '}: "
                      f"forward {times[0]:.2f} ms, backward {times[1]:.2f} ms, with the points' gradient {times[2]:.2f} ms "
                      f"({len(points)} points)", flush=True)


def train(data: str, obj: str, steps: int, overrides: list[str]) -> None:
    from objnerf.cli import compose
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent", *overrides])
    setup = prepare(cfg)
    original = fused.extension
    extension = original()
    runs = {name: [Trainer(cfg, setup, torch.device("cpu")), _Path(extension, vectorised), 0.0]
            for name, vectorised in (("vectorised", True), ("scalar", False))}
    marks = {1, 16, 50, 100, 150, 500, 1000, steps}
    for step in range(1, steps + 1):
        for run in runs.values():
            fused.extension = lambda path=run[1]: path  # what the autograd function and the marcher call
            start = time.perf_counter()
            run[0].train_step()
            run[2] += time.perf_counter() - start
        if step in marks:
            print(f"step {step}: " + ", ".join(f"{name} {run[2]:.1f} s" for name, run in runs.items()), flush=True)
    fused.extension = original
    first, second = (run[0].field.encoding.tables for run in runs.values())
    print("tables bit for bit the same:", torch.equal(first, second))


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "kernels":
        kernels()
    elif len(sys.argv) >= 5 and sys.argv[1] == "train":
        train(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5:])
    else:
        sys.exit(__doc__)
