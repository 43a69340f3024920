"""``python -m objnerf.bench_gpu [OUT.json]`` (``make bench-gpu``): the plain PyTorch path on a CUDA
GPU, in one prepared command of a few minutes, for a machine lent for a short while.

1. The bench's quick cup (160 x 120, 20 views; rendered with Blender on the CPU, as ``make bench``
   does) trained twice with the default config and the paper's batch: on CUDA and, for a
   reference from the same machine, on the CPU, ``STEPS`` steps each.
2. Their final IoU and depth MAE side by side: the CUDA run must land within ``TOLERANCE`` of
   the CPU run (the CPU's own seed-to-seed spread on this cup is about that size).
3. On CUDA: seconds a step, samples a second, the paper schedule (2000 steps) extrapolated from
   the steady state, and the top kernels of 10 steps by CUDA time (``torch.profiler``), to tell a
   launch-bound path (many short kernels) from a compute-bound one.

Without a GPU it prints one line and exits 0.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

STEPS = 600
TOLERANCE = {"iou": 0.02, "depth_mae_cm": 0.3}
PAPER_STEPS = 2000


def train(data: Path, device: str) -> tuple[dict, list[float], object]:
    from objnerf.bench import evaluate_now, train_config
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = train_config(data, STEPS, f"train.device={device}")
    trainer = Trainer(cfg, prepare(cfg), torch.device(device))
    seconds = []
    for _ in range(STEPS):
        start = time.perf_counter()
        _, samples = trainer.train_step()
        if device == "cuda":
            torch.cuda.synchronize()
        seconds.append(time.perf_counter() - start)
        trainer.samples_seen += samples
    return evaluate_now(cfg, trainer), seconds, trainer


def top_kernels(trainer, steps: int = 10, rows: int = 12) -> str:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(steps):
            trainer.train_step()
        torch.cuda.synchronize()
    return prof.key_averages().table(sort_by="cuda_time_total", row_limit=rows)


def main(argv: list[str]) -> int:
    if not torch.cuda.is_available():
        print("bench-gpu: no CUDA device here (torch.cuda.is_available() is False); nothing measured")
        return 0
    from objnerf.bench import render_cup

    out = Path(argv[0]) if argv else Path("results/bench-gpu.json")
    data = render_cup(Path("results/bench-data/cup-160x120-20"), 20, 2, 160, 120)
    cuda_metrics, cuda_seconds, trainer = train(data, "cuda")
    cpu_metrics, cpu_seconds, _ = train(data, "cpu")
    late = sorted(cuda_seconds[STEPS // 2:])[len(cuda_seconds[STEPS // 2:]) // 2]
    samples_per_step = trainer.samples_seen / STEPS
    result = {"device": torch.cuda.get_device_name(0), "steps": STEPS, "cuda": cuda_metrics, "cpu": cpu_metrics,
              "cuda_step_s_median_late": late, "cuda_samples_per_s": samples_per_step / late,
              "cuda_paper_schedule_s_extrapolated": late * PAPER_STEPS, "cpu_train_s": sum(cpu_seconds),
              "cuda_train_s": sum(cuda_seconds)}
    agree = all(cuda_metrics[k] is not None and cpu_metrics[k] is not None
                and abs(cuda_metrics[k] - cpu_metrics[k]) <= tolerance for k, tolerance in TOLERANCE.items())
    result["agrees_with_cpu"] = agree
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(top_kernels(trainer))
    if not agree:
        print(f"bench-gpu: CUDA and CPU disagree beyond {TOLERANCE}: {cuda_metrics} against {cpu_metrics}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
