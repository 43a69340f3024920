"""How many samples early termination in rounds would evaluate (docs/performance.md).

``python tools/termination_rounds.py DATASET OBJECT [STATE]``: trains OBJECT on DATASET with the
default config (from the trainer state STATE, a file ``tools/profile_step.py`` saves, when
given) for 8 more steps, and records each step's no-grad early-termination pass: how many
samples were marched and how many kept, and the pass's time (encoding and density MLP over every
marched sample, the transmittance, the kept rows' copies). It then prints, for rounds of K samples a ray (8, 16,
32, 64), how many a marcher in rounds would evaluate: a ray evaluates K samples a round until a
round holds its first dropped sample, or it runs out of samples (the one pass evaluates every
marched sample).

``python tools/termination_rounds.py train DATASET OBJECT STEPS``: two trainers of the default
config, one free to evaluate in rounds (``render.terminate_early_in_rounds``, once a step keeps
under ``render.ROUNDS_BELOW_KEPT_SHARE`` of its marched samples), one held to the one pass, a
step each in turn; cumulative training seconds at a few steps, then both trainers' test metrics
(they should agree to the last digit: the two keep the same samples).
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

    def recording(field, samples, origins, directions, min_transmittance, in_rounds=False):
        start = time.perf_counter()  # always the one pass: it is what is timed and counted here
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


def train(data: str, obj: str, steps: int) -> None:
    from objnerf.bench import evaluate_now, train_config

    cfg = train_config(Path(data), steps, obj=obj)
    setup = prepare(cfg)
    runs = {"rounds": [Trainer(cfg, setup, torch.device("cpu")), 0.0],
            "one pass": [Trainer(cfg, setup, torch.device("cpu")), 0.0]}
    if not runs["rounds"][0].field.rounds_here(torch.zeros(1)):
        sys.exit("no rounds here (they need the fused kernels and the AMX MLP): nothing to compare")
    runs["one pass"][0].field.rounds_here = lambda x: False
    marks = {16, 150, 500, 1000, 1500, steps}
    for step in range(1, steps + 1):
        for run in runs.values():
            start = time.perf_counter()
            run[0].train_step()
            run[1] += time.perf_counter() - start
        if step in marks:
            print(f"step {step}: " + ", ".join(f"{name} {run[1]:.1f} s" for name, run in runs.items()), flush=True)
    for name, (trainer, _) in runs.items():
        print(name, evaluate_now(cfg, trainer), flush=True)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "train":
        train(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    elif len(sys.argv) in (3, 4) and sys.argv[1] != "train":
        main(sys.argv[1], sys.argv[2], Path(sys.argv[3]) if len(sys.argv) == 4 else None)
    else:
        sys.exit(__doc__)
