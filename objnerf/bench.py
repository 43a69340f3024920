"""``python -m objnerf.bench out=FILE.json``: how fast training is, the default (fused) path
against the plain PyTorch reference measured in the same run on the same inputs.

It renders the bench's cup once (``results/bench-data``: hemisphere radius 0.6, 100 training
views at ``ttq_width`` x ``ttq_height``, 10 test views), then:

1. **The paper's schedule** (``paper_schedule_s``): the default config, the paper's 2000 steps of
   4096 rays, timed step by step (optimisation and occupancy-grid refreshes; not the
   evaluations below). On the way, **time to quality** (``time_to_quality_s``): the training
   seconds until the test views first reach depth MAE <= 1 cm and IoU >= 0.95, evaluated every
   ``check_every_s`` seconds of training (null if not within ``budget_s``). ``peak_rss_mb``: the
   process's largest resident memory by the end of this run (a default training run and its
   evaluations; the bench measures it before anything else can raise it).
2. **Steady state** (``train_samples_per_s``, ``train_rays_per_s``): on that trained field, after
   the occupancy grid has long settled, steps alternate between the default path and the plain
   float32 reference, so that the machine's drift cancels; medians of samples through the field
   (forward and backward) per second of whole steps.
   ``grid_update_s``: one occupancy-grid refresh with each path.
3. **Evaluation** of the trained field at the default ``eval.mesh`` settings: marching cubes
   (``mesh_extraction_s``) and the surface metrics with the fused distances and the numpy
   reference's (``surface_metrics_s``, one run each; ``surface_chamfer_cm`` from each).
4. **Encoding** (``encoding_points_per_s``): the hash encoding's forward and backward on 262144
   random points, median of 5 repeats.

5. **Ceilings** (``ceilings``), measured at the start and again at the end: the float32
   vector-FMA peak (``csrc/probes.h``: 12 chains in registers, thread CPU time, one thread and
   every thread at once, the clock it implies at two vector FMAs a cycle) and the copy bandwidth
   of a 256 MB buffer. **The MLPs** (``mlp``): the field's two float32 MLPs forward and backward at
   the steady state's samples a step, in multiply-adds a second and as a share of the peak
   measured in the same run.

``quick=true`` (a smoke check): a 160 x 120 cup with 20 views, a 40-step schedule, 3 steps of
each path, no time to quality, a 64-cell mesh scored on 2000 points.
"""

from __future__ import annotations

import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import DictConfig

from objnerf import io, provenance
from objnerf.cli import compose, stage_main
from objnerf.config import plain
from objnerf.train.field.encoding import HashGridConfig
from objnerf.train.field.nerf import make_encoding

ENCODING_POINTS = 262144
TTQ_MAE_CM, TTQ_IOU = 1.0, 0.95


def machine() -> str:
    cpu = provenance.cpu_identity()
    gpu = f", CUDA {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU"
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}{gpu}, {platform.system()} {platform.machine()}"


def peak_rss_mb() -> float:
    """This process's largest resident memory so far (Linux reports kilobytes)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def render_cup(out: Path, n_train: int, n_test: int, width: int, height: int) -> Path:
    """A cup dataset (hemisphere radius 0.6), rendered once and reused by later bench runs. In a
    child process, so that Blender's memory stays out of ``peak_rss_mb``."""
    if (out / "transforms.json").exists():
        return out
    command = [sys.executable, "-m", "objnerf.render", f"out_dir={out}", "scene=single", "scene.object=cup",
               "cameras.radius=0.6", f"cameras.n_train={n_train}", f"cameras.n_test={n_test}",
               f"render.width={width}", f"render.height={height}", "render.samples=8"]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"bench: rendering its cup failed: {result.stderr.strip().splitlines()[-1:]}")
    return out


def train_config(data: Path, steps: int, *overrides: str, obj: str = "cup") -> DictConfig:
    return compose("train", [f"data={data}", f"object={obj}", "out_dir=/nonexistent", f"train.steps={steps}",
                             "eval.previews=0", *overrides])


def evaluate_now(cfg: DictConfig, trainer) -> dict:
    from objnerf.evaluation.run import evaluate_run

    with tempfile.TemporaryDirectory() as scratch:
        metrics = evaluate_run(cfg, trainer, Path(scratch))
    return {"iou": metrics["iou"],  # NaN (nothing rendered yet) is not JSON
            "depth_mae_cm": None if math.isnan(metrics["depth_mae_cm"]) else metrics["depth_mae_cm"]}


def paper_schedule(data: Path, steps: int, budget_s: float | None, check_every_s: float):
    """Trains the default config for ``steps`` steps, timing each (optimisation and grid
    refresh); with ``budget_s``, evaluates every ``check_every_s`` training seconds until the
    quality targets are met or the budget is spent. Returns the trainer, the training seconds,
    the time to quality (None if not reached or not checked) and the checks made."""
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = train_config(data, steps)
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    trained, next_check, reached, checks = 0.0, check_every_s, None, []
    for _ in range(steps):
        start = time.perf_counter()
        _, samples = trainer.train_step()
        trained += time.perf_counter() - start
        trainer.samples_seen += samples
        if budget_s is not None and reached is None and trained <= budget_s and trained >= next_check:
            next_check = trained + check_every_s
            check = {"train_seconds": trained, "step": trainer.step_index, **evaluate_now(cfg, trainer)}
            checks.append(check)
            print(f"  {trained:6.1f} s trained (step {trainer.step_index}): depth MAE {check['depth_mae_cm']} cm, "
                  f"IoU {check['iou']:.4f}", flush=True)
            if check["depth_mae_cm"] is not None and check["depth_mae_cm"] <= TTQ_MAE_CM and check["iou"] >= TTQ_IOU:
                reached = trained
    return trainer, trained, reached, checks


PATHS = ("default", "reference")


def use_path(trainer, path: str) -> None:
    field = trainer.field
    field.use_kernels(path == "default")


def steady_state(trainer, steps_each: int, grid_repeats: int) -> dict:
    """Samples/s and rays/s of whole steps (sampling, encoding, MLPs, compositing, backward,
    optimiser) on a settled field, the paths alternating step by step (:data:`PATHS`), and the
    seconds of one occupancy-grid refresh with each. The field is left on the default path."""
    samples_per_s = {path: [] for path in PATHS}
    counts = []
    rays_per_s = {path: [] for path in PATHS}
    for _ in range(steps_each):
        for path in PATHS:
            use_path(trainer, path)
            rays = trainer.rays_per_step
            start = time.perf_counter()
            _, samples = trainer.optimise()
            seconds = time.perf_counter() - start
            trainer.step_index += 1  # no grid refresh inside the timed steps: they are timed apart
            samples_per_s[path].append(samples / seconds)
            counts.append(samples)
            rays_per_s[path].append(rays / seconds)
    grid_s = {}
    for path in PATHS:
        use_path(trainer, path)
        times = []
        for _ in range(grid_repeats):
            start = time.perf_counter()
            trainer.grid.update(trainer.field, trainer.generator)
            times.append(time.perf_counter() - start)
        grid_s[path] = statistics.median(times)
    use_path(trainer, "default")
    median = {path: statistics.median(v) for path, v in samples_per_s.items() if v}
    return {"samples": median, "samples_per_step": statistics.median(counts), "rays": {path: statistics.median(v) for path, v in rays_per_s.items() if v},
            "grid": grid_s}


def surface_metrics_seconds(cfg: DictConfig, trainer) -> dict:
    """What evaluation spends on the trained field's mesh, at the default ``eval.mesh`` settings:
    marching cubes on the density grid (``mesh_extraction_s``), then the surface metrics
    (``surface_metrics_s``) with the fused kernel's distances and with the numpy reference's,
    and the chamfer distance each gives (they must agree)."""
    from objnerf.evaluation import surface
    from objnerf.evaluation.extract import extract_mesh_as_configured
    from objnerf.evaluation.run import FSCORE_THRESHOLDS_M, seen_by_training_views
    from objnerf.mesh import read_mesh

    settings, setup = cfg.eval.mesh, trainer.setup
    start = time.perf_counter()
    mesh = extract_mesh_as_configured(trainer.field, trainer.grid, settings, setup.step)
    result = {"mesh_extraction_s": time.perf_counter() - start, "mesh_faces": len(mesh.faces),
              "surface_metrics_s": {}, "surface_chamfer_cm": {}}
    truth, seen = read_mesh(setup.target.mesh_path), seen_by_training_views(setup, settings.visibility_tolerance_m)
    for label, distance in (("default", surface.distance_to_mesh), ("reference", surface.distance_to_mesh_by_centroids)):
        start = time.perf_counter()
        metrics = surface.surface_metrics(mesh, truth, seen, settings.samples, cfg.seed, FSCORE_THRESHOLDS_M, distance)
        result["surface_metrics_s"][label] = time.perf_counter() - start
        result["surface_chamfer_cm"][label] = metrics["chamfer_cm"]
    return result


def encoding_throughput(implementation: str, repeats: int) -> float:
    """Points/s of the hash encoding's forward + backward, built from the composed default
    config (``objnerf/conf/train/default.yaml``: the paper's Table I)."""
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


def adam_step_seconds(trainer, repeats: int) -> dict:
    """Seconds of one field optimiser step on the trained field's own tables (a fixed cost of
    every step, whatever its batch): ``default`` steps the rows points can reach (the encoding's
    live blocks), ``every_entry`` all of them; alternating, on copies, with one random
    gradient. Training no longer takes this step apart: the fused backward steps each level's
    table while its gradient is in cache (``encoding.TableStepInBackward``), so this is what that
    saves a pass over memory against, not a part of the step."""
    from objnerf.train.engine.optim import Adam

    encoding, cfg = trainer.field.encoding, trainer.cfg.train
    gradient = torch.randn(encoding.tables.shape, generator=torch.Generator().manual_seed(3)) * 1e-3
    times: dict[str, list[float]] = {"default": [], "every_entry": []}
    optimisers = {}
    for label in times:
        param = torch.nn.Parameter(encoding.tables.detach().clone())
        blocks = {param: encoding.live_blocks()} if label == "default" else None
        optimisers[label] = (param, Adam([param], lr=cfg.lr, betas=tuple(cfg.adam_betas), eps=cfg.adam_eps, fused=True,
                                         live_blocks=blocks))
    for _ in range(repeats + 1):  # the first allocates the moments
        for label, (param, optimiser) in optimisers.items():
            param.grad = gradient
            start = time.perf_counter()
            optimiser.step()
            times[label].append(time.perf_counter() - start)
    return {label: statistics.median(values[1:]) for label, values in times.items()}


def ceilings(threads: int, quick: bool) -> dict:
    """This machine's float32 FMA peak and copy bandwidth (``csrc/probes.h``), for ratios."""
    from objnerf import kernels

    ext = kernels.extension()
    lanes, one, every = ext.fma_peak(threads, 20_000_000 if quick else 200_000_000)
    copy = ext.copy_bandwidth(256 << 20 if not quick else 32 << 20, threads, 5)
    return {"vector_bits": int(32 * lanes), "threads": threads,
            "fma_gmacs_one_thread": lanes * one / 1e9, "fma_gmacs_all_threads": lanes * every / 1e9,
            "implied_clock_ghz": one / 2e9,  # at two vector FMAs a cycle (two FMA pipes a core)
            "copy_gb_per_s": copy / 1e9}


def mlp_throughput(rows: int, repeats: int) -> dict:
    """Multiply-adds a second of the field's two MLPs (density 32-64-16, colour 31-64-64-3, the
    fused float32 kernel the field uses) forward and backward on ``rows`` random rows: three
    products a layer (forward, input gradient, weight gradient), nominal widths."""
    from objnerf.train.field.cpu import best_float32_kernel
    from objnerf.train.field.mlp import BiasFreeMLP

    kernel = best_float32_kernel()
    nets = [BiasFreeMLP([32, 64, 16], float32_kernel=kernel), BiasFreeMLP([31, 64, 64, 3], float32_kernel=kernel)]
    generator = torch.Generator().manual_seed(4)
    inputs = [torch.randn(rows, 32, generator=generator, requires_grad=True), torch.randn(rows, 31, generator=generator)]
    macs = 3 * rows * sum(w.numel() for net in nets for w in net.weights())
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        for net, x in zip(nets, inputs):
            net(x).square().sum().backward()
        times.append(time.perf_counter() - start)
    seconds = statistics.median(times[1:])
    return {"kernel": kernel, "rows": rows, "seconds": seconds, "gmacs": macs / seconds / 1e9}


def run(cfg: DictConfig) -> dict:
    quick = cfg.quick
    data_root = Path(os.environ.get("OBJNERF_BENCH_DATA", "results/bench-data"))
    width, height, views, tests = (160, 120, 20, 2) if quick else (cfg.ttq_width, cfg.ttq_height, 100, 10)
    data = render_cup(data_root / f"cup-{width}x{height}-{views}", views, tests, width, height)
    default = compose("train", ["data=unused", "object=unused", "out_dir=unused"]).train
    threads = provenance.set_threads(default.threads)
    print("ceilings: FMA peak and copy bandwidth", flush=True)
    before = ceilings(threads, quick)
    steps = 40 if quick else default.steps
    print(f"paper schedule: {steps} steps of {default.rays_per_step} rays", flush=True)
    trainer, schedule_s, ttq, checks = paper_schedule(data, steps, None if quick else cfg.budget_s, cfg.check_every_s)
    result = {"machine": machine(), "dataset": f"cup, radius 0.6, {views} training views, {width}x{height}, {tests} test views",
              "paper_schedule_s": schedule_s, "peak_rss_mb": peak_rss_mb(),
              "paper_schedule": {"steps": steps, "rays_per_step": default.rays_per_step,
                                 "mean_samples_per_step": trainer.samples_seen / max(trainer.step_index, 1)},
              "time_to_quality_s": ttq, "time_to_quality_checks": checks}
    # the default batch is the paper's unless train.samples_per_step is set; then its schedule too
    if default.samples_per_step is None:
        result["default_batch_schedule_s"] = schedule_s
    else:
        raise SystemExit("bench: time the default batch's schedule too (train.samples_per_step is set)")
    result["final_metrics"] = evaluate_now(train_config(data, steps), trainer)
    print("evaluation: mesh and surface metrics", flush=True)
    small_mesh = ["eval.mesh.resolution=64", "eval.mesh.samples=2000"] if quick else []
    result.update(surface_metrics_seconds(train_config(data, steps, *small_mesh), trainer))
    print("steady state: the paths alternating", flush=True)
    steady = steady_state(trainer, 3 if quick else 10, 2 if quick else 5)
    result["steady_state_from_step"] = steps
    result["steady_state_samples_per_step"] = steady["samples_per_step"]
    result["train_samples_per_s"] = {k: steady["samples"][k] for k in ("default", "reference")}
    result["train_rays_per_s"] = {k: steady["rays"][k] for k in ("default", "reference")}
    result["grid_update_s"] = steady["grid"]
    result["adam_step_s"] = adam_step_seconds(trainer, 3 if quick else 15)
    result["encoding_points_per_s"] = {label: encoding_throughput(implementation, 3 if quick else 5)
                                       for implementation, label in (("auto", "default"), ("reference", "reference"))}
    result["ratios"] = {k: result[k]["default"] / result[k]["reference"]
                        for k in ("encoding_points_per_s", "train_samples_per_s")}
    result["ratios"]["surface_metrics_s"] = result["surface_metrics_s"]["reference"] / result["surface_metrics_s"]["default"]
    result["mlp"] = mlp_throughput(int(steady["samples_per_step"]), 3 if quick else 10)
    after = ceilings(threads, quick)
    result["ceilings"] = {"start": before, "end": after}
    peak = max(before["fma_gmacs_all_threads"], after["fma_gmacs_all_threads"])
    result["ratios"]["mlp_share_of_fma_peak"] = result["mlp"]["gmacs"] / peak
    return result


def table(result: dict) -> str:
    rows = ["| measure | default | reference | ratio |", "|---|---|---|---|"]
    for key in ("encoding_points_per_s", "train_samples_per_s", "train_rays_per_s"):
        d, r = result[key]["default"], result[key]["reference"]
        rows.append(f"| {key} | {d:,.0f} | {r:,.0f} | {d / r:.1f}x |")
    d, r = result["grid_update_s"]["default"], result["grid_update_s"]["reference"]
    rows.append(f"| grid_update_s (not in the step) | {d:.3f} | {r:.3f} | {r / d:.1f}x |")
    d, r = result["surface_metrics_s"]["default"], result["surface_metrics_s"]["reference"]
    rows.append(f"| surface_metrics_s ({result['mesh_faces']:,} faces) | {d:.2f} | {r:.2f} | {r / d:.1f}x |")
    rows.append(f"| mesh_extraction_s | {result['mesh_extraction_s']:.2f} | | |")
    d, r = result["adam_step_s"]["default"], result["adam_step_s"]["every_entry"]
    rows.append(f"| adam_step_s (reachable rows; every entry) | {d:.4f} | {r:.4f} | {r / d:.1f}x |")
    ttq = result["time_to_quality_s"]
    rows.append(f"| time_to_quality_s | {'not reached' if ttq is None else f'{ttq:.1f}'} | | |")
    rows.append(f"| paper_schedule_s ({result['paper_schedule']['steps']} steps) | {result['paper_schedule_s']:.1f} | | |")
    rows.append(f"| peak_rss_mb | {result['peak_rss_mb']:.0f} | | |")
    mlp = result["mlp"]
    rows.append(f"| mlp_gmacs ({mlp['kernel']}, {mlp['rows']:,} rows) | {mlp['gmacs']:.1f} | | "
                f"{result['ratios']['mlp_share_of_fma_peak']:.0%} of the FMA peak |")
    for when, c in result["ceilings"].items():
        rows.append(f"| ceilings at the {when}: FMA peak G multiply-adds/s ({c['vector_bits']}-bit; one thread; "
                    f"{c['threads']} threads) | {c['fma_gmacs_one_thread']:.1f}; {c['fma_gmacs_all_threads']:.1f} | | "
                    f"clock {c['implied_clock_ghz']:.2f} GHz, copy {c['copy_gb_per_s']:.1f} GB/s |")
    return "\n".join(rows) + f"\n\ndataset: {result['dataset']}\nmachine: {result['machine']}"


@stage_main("bench")
def main(cfg: DictConfig) -> None:
    result = run(cfg)
    io.write_json(Path(cfg.out), result)
    print(table(result))


if __name__ == "__main__":
    main()
