"""``python -m objnerf.bench out=FILE.json``: speed of the default (fused) path against the plain
PyTorch reference, measured in one run on the same inputs.

- ``encoding_points_per_s``: hash encoding forward + backward at the paper's configuration,
  262144 random points, median of 5 repeats;
- ``train_samples_per_s`` / ``train_rays_per_s``: full training steps (sampling, encoding, MLPs,
  compositing, backward, optimiser) at the paper's configuration with 4096 rays a step, median
  over steps after a warm-up, on a small rendered cup dataset; ``grid_update_s``: one refresh of
  the occupancy grid, timed apart (after every one of the first 64 steps, then every 16th);
- ``mlp_bfloat16_speedup``: the default step with bfloat16 MLPs over the same with float32
  MLPs, alternating step by step on one trainer (null without AMX);
- ``time_to_quality_s``: training wall seconds until the cup (hemisphere radius 0.6, 100
  training views, depth on) first reaches depth MAE <= 1 cm and IoU >= 0.95 on its test views,
  checked every ``check_every_s`` seconds of training up to ``budget_s``; null if never.

``quick=true`` skips time-to-quality and uses fewer steps (for a smoke check).
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import DictConfig

from objnerf import io, provenance
from objnerf.cli import compose, plain, stage_main
from objnerf.train.encoding import HashGridConfig
from objnerf.train.field import make_encoding

ENCODING_POINTS = 262144
TTQ_MAE_CM, TTQ_IOU = 1.0, 0.95


def machine() -> str:
    cpu = provenance.cpu_model()
    gpu = f", CUDA {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU"
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}{gpu}, {platform.system()} {platform.machine()}"


def encoding_throughput(implementation: str, repeats: int) -> float:
    """Points/s of the hash encoding's forward + backward, built from the composed default
    config (``conf/train/default.yaml``: the paper's Table I)."""
    torch.manual_seed(0)
    field_config = compose("train", ["data=unused", "object=unused", "out_dir=unused"]).train.field
    encoding = make_encoding(HashGridConfig(**plain(field_config)), implementation)
    points = torch.rand(ENCODING_POINTS, 3, generator=torch.Generator().manual_seed(1))
    upstream = torch.randn(ENCODING_POINTS, encoding.output_dim, generator=torch.Generator().manual_seed(2))
    times = []
    for _ in range(repeats + 1):
        encoding.tables.grad = None
        start = time.perf_counter()
        (encoding(points) * upstream).sum().backward()
        times.append(time.perf_counter() - start)
    return ENCODING_POINTS / statistics.median(times[1:])


def render_cup(out: Path, n_train: int, n_test: int, width: int, height: int) -> Path:
    """A cup dataset (hemisphere radius 0.6), rendered once and reused by later bench runs."""
    if (out / "transforms.json").exists():
        return out
    from objnerf.render.__main__ import render_dataset

    cfg = compose("render", [f"out_dir={out}", "scene=single", "scene.object=cup", "cameras.radius=0.6",
                             f"cameras.n_train={n_train}", f"cameras.n_test={n_test}", f"render.width={width}",
                             f"render.height={height}", "render.samples=8"])
    return render_dataset(cfg)


def timed_step(trainer) -> tuple[int, float, float | None]:
    """One training step: its samples, the seconds of its optimisation (sampling, encoding, MLPs,
    compositing, backward, optimiser), and those of the occupancy-grid refresh after it (None
    when none was due)."""
    start = time.perf_counter()
    _, samples = trainer.optimise()
    seconds = time.perf_counter() - start
    start = time.perf_counter()
    refreshed = trainer.finish_step()
    return samples, seconds, (time.perf_counter() - start) if refreshed else None


def train_step_throughput(data: Path, implementation: str, steps: int, warmup: int) -> tuple[float, float, float]:
    """Median samples/s and rays/s of the optimisation step (sampling, encoding, MLPs,
    compositing, backward, optimiser), and the median seconds of an occupancy-grid refresh,
    timed apart: early in training it runs after every step, later after every 16th."""
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={data}", "object=cup", "out_dir=/nonexistent", f"train.kernels={implementation}",
                            f"train.steps={warmup + steps}"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    samples_per_s, rays_per_s, grid_seconds = [], [], []
    for step in range(warmup + steps):
        samples, seconds, grid = timed_step(trainer)
        if grid is not None:
            grid_seconds.append(grid)
        if step >= warmup:
            samples_per_s.append(samples / seconds)
            rays_per_s.append(cfg.train.rays_per_step / seconds)
    return statistics.median(samples_per_s), statistics.median(rays_per_s), statistics.median(grid_seconds)


def mlp_bfloat16_speedup(data: Path, steps: int, warmup: int) -> float | None:
    """Training-step samples/s with bfloat16 MLPs over float32 MLPs, measured on one trainer
    alternating the two step by step, so the machine's drift cancels; None where the MLPs run
    in float32 anyway (no AMX)."""
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={data}", "object=cup", "out_dir=/nonexistent", f"train.steps={warmup + 2 * steps}"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    networks = (trainer.field.density_net, trainer.field.colour_net)
    fast_dtype = networks[0].compute_dtype
    if fast_dtype == torch.float32:
        return None
    rates: dict[torch.dtype, list[float]] = {torch.float32: [], fast_dtype: []}
    for step in range(warmup + 2 * steps):
        dtype = (torch.float32, fast_dtype)[step % 2]
        for network in networks:
            network.compute_dtype = dtype
        samples, seconds, _ = timed_step(trainer)
        if step >= warmup:
            rates[dtype].append(samples / seconds)
    return statistics.median(rates[fast_dtype]) / statistics.median(rates[torch.float32])


def time_to_quality(data: Path, budget_s: float, check_every_s: float) -> tuple[float | None, list[dict]]:
    """Training seconds until the test-view metrics first meet the targets (None if not within
    ``budget_s``), and every check made on the way."""
    from objnerf.train.evaluate import evaluate_run
    from objnerf.train.trainer import Trainer, prepare

    cfg = compose("train", [f"data={data}", "object=cup", "out_dir=/nonexistent", "train.depth=true",
                            "eval.previews=0"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    trained, next_check, checks = 0.0, check_every_s, []
    while trained < budget_s and trainer.step_index < cfg.train.steps:
        start = time.perf_counter()
        trainer.train_step()
        trained += time.perf_counter() - start
        if trained >= next_check:
            next_check += check_every_s
            with tempfile.TemporaryDirectory() as scratch:
                metrics = evaluate_run(cfg, trainer, Path(scratch))
            checks.append({"train_seconds": trained, "step": trainer.step_index, "iou": metrics["iou"],
                           # NaN (nothing rendered yet) is not JSON
                           "depth_mae_cm": None if math.isnan(metrics["depth_mae_cm"]) else metrics["depth_mae_cm"]})
            print(f"  {trained:6.1f} s trained (step {trainer.step_index}): depth MAE {metrics['depth_mae_cm']:.3f} cm, "
                  f"IoU {metrics['iou']:.4f}")
            if metrics["depth_mae_cm"] <= TTQ_MAE_CM and metrics["iou"] >= TTQ_IOU:
                return trained, checks
    return None, checks


def run(cfg: DictConfig) -> dict:
    quick = cfg.quick
    data_root = Path(os.environ.get("OBJNERF_BENCH_DATA", "results/bench-data"))
    result = {"machine": machine(), "encoding_points_per_s": {}, "train_samples_per_s": {}, "train_rays_per_s": {},
              "grid_update_s": {}}
    for implementation, label in (("auto", "default"), ("reference", "reference")):
        result["encoding_points_per_s"][label] = encoding_throughput(implementation, repeats=3 if quick else 5)
    small = render_cup(data_root / "cup-160x120", 20, 2, 160, 120)
    steps, warmup = (5, 3) if quick else (15, 5)
    for implementation, label in (("auto", "default"), ("reference", "reference")):
        samples, rays, grid = train_step_throughput(small, implementation, steps, warmup)
        result["train_samples_per_s"][label] = samples
        result["train_rays_per_s"][label] = rays
        result["grid_update_s"][label] = grid
    result["mlp_bfloat16_speedup"] = mlp_bfloat16_speedup(small, steps, warmup)
    result["time_to_quality_s"] = None
    if not quick:
        width, height = cfg.ttq_width, cfg.ttq_height
        full = render_cup(data_root / f"cup-{width}x{height}", 100, 10, width, height)
        result["time_to_quality_s"], result["time_to_quality_checks"] = time_to_quality(full, cfg.budget_s, cfg.check_every_s)
        result["time_to_quality_dataset"] = f"cup, radius 0.6, 100 training views, {width}x{height}, 10 test views"
    result["ratios"] = {k: result[k]["default"] / result[k]["reference"]
                        for k in ("encoding_points_per_s", "train_samples_per_s")}
    return result


def table(result: dict) -> str:
    rows = ["| measure | default | reference | ratio |", "|---|---|---|---|"]
    for key in ("encoding_points_per_s", "train_samples_per_s", "train_rays_per_s"):
        d, r = result[key]["default"], result[key]["reference"]
        rows.append(f"| {key} | {d:,.0f} | {r:,.0f} | {d / r:.1f}x |")
    d, r = result["grid_update_s"]["default"], result["grid_update_s"]["reference"]
    rows.append(f"| grid_update_s (not in the step) | {d:.3f} | {r:.3f} | {r / d:.1f}x |")
    speedup = result["mlp_bfloat16_speedup"]
    rows.append(f"| mlp_bfloat16_speedup (same trainer, alternating) | {'n/a' if speedup is None else f'{speedup:.2f}x'} | | |")
    ttq = result["time_to_quality_s"]
    rows.append(f"| time_to_quality_s | {'not reached' if ttq is None else f'{ttq:.0f}'} | | |")
    return "\n".join(rows) + f"\n\nmachine: {result['machine']}"


@stage_main("bench")
def main(cfg: DictConfig) -> None:
    result = run(cfg)
    io.write_json(Path(cfg.out), result)
    print(table(result))


if __name__ == "__main__":
    main()
