"""How many samples early termination in rounds would evaluate (docs/performance.md).

``python tools/termination_rounds.py DATASET OBJECT [STATE]``: trains OBJECT on DATASET with the
default config (from the trainer state STATE, a file ``tools/profile_step.py`` saves, when
given) for 8 more steps, and records each step's no-grad early-termination pass: how many
samples were marched and how many kept, and the pass's time (encoding and density MLP over every
marched sample, the transmittance, the kept rows' copies). It then prints, for rounds of K samples a ray (8, 16,
32, 64), how many a marcher in rounds would evaluate: a ray evaluates K samples a round until a
round holds its first dropped sample, or it runs out of samples. The pass today evaluates every
marched sample; this says what rounds could save before anyone builds them.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch

from objnerf.cli import compose
from objnerf.train import render
from objnerf.train.trainer import Trainer, prepare


def main(data: str, obj: str, state: Path | None) -> None:
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    if state is not None:
        trainer.load(torch.load(state, weights_only=False))
    one_pass = render.terminate_early
    passes: list[tuple[torch.Tensor, torch.Tensor]] = []  # (marched, kept) samples a ray
    seconds: list[float] = []

    def recording(field, samples, origins, directions, min_transmittance):
        start = time.perf_counter()
        kept, density_pass = one_pass(field, samples, origins, directions, min_transmittance)
        seconds.append(time.perf_counter() - start)
        passes.append((torch.bincount(samples.ray_indices, minlength=samples.n_rays),
                       torch.bincount(kept.ray_indices, minlength=samples.n_rays)))
        return kept, density_pass

    render.terminate_early = recording
    for _ in range(8):
        trainer.train_step()
    render.terminate_early = one_pass
    print(f"after {trainer.step_index} steps, {len(passes)} passes, median {1000 * statistics.median(seconds):.1f} ms a pass:")
    for k in (8, 16, 32, 64):
        marched = kept = evaluated = 0
        rounds = 0
        for counts, kept_counts in passes:
            needed = torch.where(kept_counts < counts, kept_counts + 1, counts)  # up to the first dropped sample
            per_ray = torch.minimum(counts, (needed + k - 1) // k * k)
            marched += int(counts.sum())
            kept += int(kept_counts.sum())
            evaluated += int(per_ray.sum())
            rounds = max(rounds, int(((per_ray + k - 1) // k).max()))
        n = len(passes)
        print(f"  rounds of {k}: marched {marched / n:.0f} a step, kept {kept / n:.0f}, "
              f"evaluated {evaluated / n:.0f} ({evaluated / marched:.0%} of marched), up to {rounds} rounds")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], Path(sys.argv[3]) if len(sys.argv) == 4 else None)
