"""A real (tiny) training run: overfitting, batching, schedules, resuming, bad input, the paper's
depth, the fused kernels against plain PyTorch, and the mask-robust mode."""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from objnerf.cli import compose
from objnerf.errors import ObjnerfError
from tests.conftest import REPO, SMALL_TRAIN, CountingRounds, run_stage


def test_overfit_a_tiny_object(cup_close: Path, tmp_path: Path):
    out = tmp_path / "run"
    result = run_stage("objnerf.train", f"data={cup_close}", "object=cup", f"out_dir={out}", "train.steps=150",
                       "eval.split=train", "train.threads=1", *SMALL_TRAIN)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iou"] > 0.9, metrics
    assert metrics["depth_mae_cm"] < 3.0, metrics  # sane; the cup's cavity needs far more steps than this
    assert metrics["steps"] == 150 and metrics["eval_split"] == "train" and metrics["n_eval_views"] == 8
    assert metrics["config"]["train.depth"] is True and metrics["object"] == "cup"
    assert metrics["method"] == "ours"  # the default training has our terms
    from objnerf.train.field.nerf import fused_kernels_here

    fused = fused_kernels_here("auto")
    assert metrics["compute"] == {"device": "cpu", "kernels": "fused" if fused else "reference",
                                  "mlp_dtype": "float32",  # bfloat16 (AMX) is opt-in only
                                  "threads": 1, "torch": torch.__version__, "cpu": metrics["compute"]["cpu"]}
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert metrics["git_commit"].removesuffix("-dirty") == head
    for frame in range(8):
        depth = np.load(out / "renders" / f"{frame:04d}_depth.npy")
        opacity = np.load(out / "renders" / f"{frame:04d}_opacity.npy")
        assert depth.shape == opacity.shape == (48, 64) and depth.dtype == opacity.dtype == np.float32
        assert 0 <= opacity.min() and opacity.max() <= 1
    assert (out / "renders" / "0000_silhouette.png").exists() and (out / "config.yaml").exists()
    assert not (tmp_path / ".run.checkpoint.pt").exists()
    # the surface, in the world frame and in metres: its box is the cup's (below the table top,
    # which no view sees, the field may leave a little), its metrics sane
    from objnerf.dataset import load_dataset
    from objnerf.mesh import read_mesh

    mesh = read_mesh(out / "mesh.ply")
    tight = load_dataset(cup_close).object_named("cup").aabb_tight
    assert len(mesh.faces) == metrics["mesh_faces"] > 0
    assert np.abs(mesh.bounds() - tight)[:, :2].max() < 0.003 and np.abs(mesh.bounds() - tight).max() < 0.02, (mesh.bounds(), tight)
    assert metrics["chamfer_cm"] < 1.0 and 0 < metrics["fscore_1cm"] <= 1 and 0.5 < metrics["observed_fraction"] <= 1


def test_the_adaptive_batch_meets_its_sample_budget(cup_close: Path, tmp_path: Path):
    """``train.samples_per_step``: after the first steps, each step carries about the target
    number of samples, in a multiple of 256 rays (Instant-NGP's rule)."""
    from objnerf.train.engine.schedules import BATCH_GRANULARITY
    from objnerf.train.engine.trainer import Trainer, prepare

    target = 20_000
    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}",
                            f"train.samples_per_step={target}", *SMALL_TRAIN])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    counts = []
    for _ in range(60):
        counts.append(trainer.train_step()[1])
        assert trainer.rays_per_step % BATCH_GRANULARITY == 0
    assert trainer.rays_per_step != cfg.train.rays_per_step  # it adapted
    late = np.array(counts[30:])
    assert abs(late.mean() / target - 1) < 0.2, late
    assert trainer.rays_seen > 0 and trainer.state()["rays_per_step"] == trainer.rays_per_step


def test_a_stratified_draw_keeps_the_papers_loss_in_expectation(cup_close: Path, tmp_path: Path):
    """``train.positive_fraction``: a batch holds that fraction of positive rays, and the
    importance weights give each region the share it has in the pool, exactly: sum over the
    batch of weight x [region] / batch size = the region's share of the pool."""
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}",
                            "train.positive_fraction=0.5", *SMALL_TRAIN])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    pick, weights = trainer.draw_rays(1000)
    positive = trainer.pool.positive[pick]
    share = trainer.pool.positive.double().mean().item()
    assert positive.sum().item() == 500 and 0 < share < 0.5
    assert math.isclose((weights * positive).sum().item() / 1000, share, rel_tol=1e-5)
    assert math.isclose((weights * ~positive).sum().item() / 1000, 1 - share, rel_tol=1e-5)
    uniform = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    assert Trainer(uniform, prepare(uniform), torch.device("cpu")).draw_rays(1000)[1] is None


def test_the_papers_unnormalised_depth_is_the_normalised_one_times_opacity(cup_close: Path, tmp_path: Path):
    from objnerf.evaluation.run import render_view
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(20):
        trainer.train_step()
    view = render_view(trainer.field, trainer.grid, torch.from_numpy(setup.train_frames[0].transform_matrix).float(),
                       setup.dataset.intrinsics, setup.step, setup.max_samples, cfg.train.early_stop_transmittance)
    seen = view.opacity > 0.05
    assert seen.sum() > 50
    np.testing.assert_allclose(view.depth_z_unnormalised[seen], (view.depth_z * view.opacity)[seen], rtol=1e-4, atol=1e-6)


def test_a_view_renders_the_same_with_early_termination_in_rounds(cup_close: Path, tmp_path: Path):
    """Evaluation's renders in rounds (``render_view(in_rounds=True)``, what a trained field's
    evaluation uses), chunk by chunk as training decides (None), and in one pass: the same
    pixels, bit for bit, with the rounds evaluating fewer samples than were marched."""
    from objnerf import kernels
    from objnerf.evaluation.run import render_view
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(60):
        trainer.train_step()
    assert trainer.field.rounds_here(torch.zeros(1)), "the fused kernels build here, with a fused density MLP"
    counting = CountingRounds(kernels.extension())

    def render(in_rounds: bool | None):
        return render_view(trainer.field, trainer.grid, torch.from_numpy(setup.train_frames[0].transform_matrix).float(),
                           setup.dataset.intrinsics, setup.step, setup.max_samples, cfg.train.early_stop_transmittance,
                           chunk=512, in_rounds=in_rounds)

    one_pass = render(False)
    saved, kernels.extension = kernels.extension, lambda: counting
    try:
        views = [render(True), render(None)]
    finally:
        kernels.extension = saved
    assert any(evaluated < marched for marched, evaluated in counting.calls), counting.calls
    for view in views:
        for name in ("colour", "opacity", "depth_z", "depth_z_unnormalised"):
            np.testing.assert_array_equal(getattr(view, name), getattr(one_pass, name), err_msg=name)


def test_a_view_renders_the_same_in_its_box_window_as_over_the_whole_image(cup_close: Path, tmp_path: Path):
    """Evaluation casts rays only in the pixels that can meet the field's box
    (``data.box_window``); every pixel of the view is what casting every pixel's ray gives, bit for
    bit, with the box in view, cut by the image's edges, around the camera and behind it."""
    from objnerf.evaluation.run import render_view
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", f"out_dir={tmp_path / 'run'}", *SMALL_TRAIN])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(20):
        trainer.train_step()
    base = setup.train_frames[0].transform_matrix
    centre = trainer.field.aabb.mean(dim=0).double().numpy()
    half = (trainer.field.aabb[1] - trainer.field.aabb[0]).double().numpy() / 2

    def moved(sideways: float, up: float) -> np.ndarray:  # along the camera's own x and y axes
        c2w = base.copy()
        c2w[:3, 3] += sideways * base[:3, 0] + up * base[:3, 1]
        return c2w

    inside = base.copy()
    inside[:3, 3] = centre + 0.5 * half
    behind = base.copy()  # the camera looks along its -z axis: the box behind it
    behind[:3, 3] = centre - 4 * np.abs(half).max() * base[:3, 2]
    poses = {"in view": base, "cut by an edge": moved(0.12, 0.0), "cut by a corner": moved(-0.1, 0.08),
             "inside the box": inside, "behind the camera": behind}
    rendered_any = 0
    for name, c2w in poses.items():
        views = [render_view(trainer.field, trainer.grid, torch.from_numpy(c2w).float(), setup.dataset.intrinsics,
                             setup.step, setup.max_samples, cfg.train.early_stop_transmittance, chunk=512,
                             whole_image=whole) for whole in (True, False)]
        for field in ("colour", "opacity", "depth_z", "depth_z_unnormalised"):
            np.testing.assert_array_equal(getattr(views[1], field), getattr(views[0], field), err_msg=f"{name}: {field}")
        rendered_any += int((views[0].opacity > 0.01).any())
    assert rendered_any >= 3, "most of these views see the field"


def test_an_interrupted_run_resumes(cup_close: Path, tmp_path: Path):
    """Killed at step 60 (a checkpoint on disk), the rerun resumes and ends where an
    uninterrupted run ends: the same renders to float tolerance."""
    from objnerf.train.engine.trainer import Trainer, fingerprint, prepare, save_checkpoint

    common = [f"data={cup_close}", "object=cup", "train.steps=100", "eval.max_views=1", *SMALL_TRAIN]
    # checkpoints on the way change nothing, and go into an output folder's parent not made yet
    straight = run_stage("objnerf.train", *common, "train.checkpoint_every=50", f"out_dir={tmp_path / 'new' / 'straight'}")
    assert straight.returncode == 0, straight.stderr[-3000:]
    out = tmp_path / "run"
    cfg = compose("train", [*common, f"out_dir={out}"])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    for _ in range(60):
        trainer.train_step()
    save_checkpoint(tmp_path / ".run.checkpoint.pt", trainer, fingerprint(cfg, trainer.compute))  # as if killed at step 60
    result = run_stage("objnerf.train", *common, f"out_dir={out}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resuming from step 60" in result.stderr
    resumed, uninterrupted = (json.loads((d / "metrics.json").read_text()) for d in (out, tmp_path / "new" / "straight"))
    assert resumed["steps"] == uninterrupted["steps"] == 100
    assert not (tmp_path / ".run.checkpoint.pt").exists()
    for name in ("0008_opacity.npy", "0008_depth.npy"):  # the first test view
        a, b = np.load(out / "renders" / name), np.load(tmp_path / "new" / "straight" / "renders" / name)
        assert np.abs(a - b).max() < 1e-3, name
    assert resumed["iou"] > 0.5 and abs(resumed["iou"] - uninterrupted["iou"]) < 1e-3



TIMINGS = ("train_seconds", "samples_per_second", "phase_seconds")


def run_files(run: Path) -> dict[str, bytes]:
    """A run folder's files, with what says when and where it ran taken out: its timings (metrics.json)
    and its own folder's path (metrics.json, config.yaml)."""
    files = {}
    for path in sorted(p for p in run.rglob("*") if p.is_file()):
        data = path.read_bytes().replace(str(run).encode(), b"RUN")
        if path.name == "metrics.json":
            metrics = json.loads(data)
            data = json.dumps({key: value for key, value in metrics.items() if key not in TIMINGS}, sort_keys=True).encode()
        files[str(path.relative_to(run))] = data
    return files


def test_a_batch_trains_each_run_as_a_process_of_its_own_would(cup_close: Path, tmp_path: Path):
    """Two runs trained one after the other in one process (objnerf.train.batch; the second with
    depth, another seed and a smaller table, so that anything the first left behind would show)
    write what two processes write: the same metrics, renders and mesh, bit for bit; no
    checkpoint is left."""
    common = [f"data={cup_close}", "object=cup", "train.steps=60", "eval.max_views=1", "train.threads=1", *SMALL_TRAIN]
    runs = [[*common, "seed=0", "train.depth=false"], [*common, "seed=1", "train.depth=true", "train.field.log2_table_size=12"]]
    batch = run_stage("objnerf.train.batch", *(shlex.join([*run, f"out_dir={tmp_path / 'batch' / str(i)}"])
                                               for i, run in enumerate(runs)))
    assert batch.returncode == 0, batch.stderr[-3000:]
    assert "run 2 of 2" in batch.stderr and batch.stdout.count("wrote ") == 2
    for i, run in enumerate(runs):
        alone = run_stage("objnerf.train", *run, f"out_dir={tmp_path / 'alone' / str(i)}")
        assert alone.returncode == 0, alone.stderr[-3000:]
        batched, single = run_files(tmp_path / "batch" / str(i)), run_files(tmp_path / "alone" / str(i))
        assert sorted(batched) == sorted(single) and "mesh.ply" in single and "renders/0008_depth.npy" in single
        assert [name for name in single if batched[name] != single[name]] == [], f"run {i}"
    first, second = (json.loads((tmp_path / "batch" / i / "metrics.json").read_text())["phase_seconds"] for i in "01")
    assert second["startup"] < first["startup"] / 2  # the second's start is its config's composition: no imports
    assert not list(tmp_path.rglob("*.checkpoint.pt"))


def test_a_batch_stopped_part_way_trains_only_what_was_left(tiny_dataset: Path, tmp_path: Path):
    """A bad second run stops the batch with one line naming it; the first run's checkpoint stays,
    so the batch run again evaluates it from there, writing the same files, without training it
    again; once every run is written no checkpoint is left."""
    common = [f"data={tiny_dataset}", "object=cup", "train.steps=20", "train.rays_per_step=64", "eval.previews=0",
              "eval.mesh.resolution=16", "train.threads=1"]
    first = shlex.join([*common, f"out_dir={tmp_path / 'first'}"])
    stopped = run_stage("objnerf.train.batch", first, shlex.join([*common, "train.n_views=99", f"out_dir={tmp_path / 'second'}"]))
    assert stopped.returncode == 2, stopped.stderr[-3000:]
    last = stopped.stderr.strip().splitlines()[-1]
    assert last.startswith("error: train.n_views:") and f"run 2 of 2: out_dir={tmp_path / 'second'}" in last, last
    assert (tmp_path / ".first.checkpoint.pt").exists() and not (tmp_path / "second").exists()
    written = run_files(tmp_path / "first")
    shutil.rmtree(tmp_path / "first")  # as Snakemake removes a failed job's outputs
    again = run_stage("objnerf.train.batch", first, shlex.join([*common, f"out_dir={tmp_path / 'second'}"]))
    assert again.returncode == 0, again.stderr[-3000:]
    assert "first: resuming from step 20" in again.stderr
    assert run_files(tmp_path / "first") == written
    assert (tmp_path / "second" / "metrics.json").exists() and not list(tmp_path.glob(".*.checkpoint.pt"))


@pytest.mark.parametrize("second, key", [("out_dir=SECOND train.stpes=3", "overrides"), ("out_dir=SECOND train.steps=0", "train.steps"),
                                         ("", "out_dir")])
def test_a_batchs_bad_config_stops_it_before_any_training(tiny_dataset: Path, tmp_path: Path, second: str, key: str):
    """A mistyped key, a bad value or a missing key in the second run: exit 2 and one line naming
    the key and the run, before the first run trains."""
    common, out = f"data={tiny_dataset} object=cup train.steps=5", tmp_path / "runs"
    result = run_stage("objnerf.train.batch", f"{common} out_dir={out / 'first'}", f"{common} {second.replace('SECOND', str(out / 'second'))}")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {key}:") and "run 2 of 2" in last, last
    assert not out.exists(), "nothing trained, nothing written"

def test_the_field_learning_rate_starts_boosted_and_joins_the_schedule(tiny_dataset: Path):
    """Each step's rate against the closed form lr * f^(k / K) * b^(1 - k / S) for k < S, where
    the field's Adam reads it (and the schedule alone from step S on)."""
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = compose("train", [f"data={tiny_dataset}", "object=cup", "out_dir=/nonexistent", "train.steps=20",
                            "train.rays_per_step=64", "train.lr=0.01", "train.lr_end_fraction=0.1",
                            "train.lr_start_factor=4", "train.lr_start_steps=8", *SMALL_TRAIN[1:]])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    rates = []
    for _ in range(12):
        trainer.train_step()
        rates.append(trainer.field_optimizer.lr)
    expected = [0.01 * 0.1 ** (k / 20) * 4.0 ** max(0.0, 1 - k / 8) for k in range(12)]
    np.testing.assert_allclose(rates, expected, rtol=1e-12)
    assert rates[0] == pytest.approx(0.04) and rates[8] == pytest.approx(0.01 * 0.1 ** 0.4)


def test_the_first_steps_march_coarser(tiny_dataset: Path):
    """With train.coarse_samples_per_diagonal=32 and train.medium_samples_per_diagonal=64 of 128,
    the first two steps march 4 times the step (a quarter of the samples on the cold grid, against
    the same seed marching every step fine), the next two twice, then the fine one; counts at or
    above samples_per_diagonal change nothing."""
    from objnerf.train.engine.trainer import Trainer, prepare

    def trainer(coarse: str, medium: str) -> Trainer:
        cfg = compose("train", [f"data={tiny_dataset}", "object=cup", "out_dir=/nonexistent", "train.steps=20",
                                "train.rays_per_step=256", *SMALL_TRAIN[1:], "train.coarse_march_steps=2",
                                "train.medium_march_steps=4", f"train.coarse_samples_per_diagonal={coarse}",
                                f"train.medium_samples_per_diagonal={medium}"])
        return Trainer(cfg, prepare(cfg), torch.device("cpu"))

    coarse, fine = trainer("32", "64"), trainer("null", "null")
    diagonal = float(np.linalg.norm(coarse.setup.target.aabb[1] - coarse.setup.target.aabb[0]))
    assert coarse.march_step() == pytest.approx(diagonal / 32) and fine.march_step() == pytest.approx(diagonal / 128)
    (_, coarse_samples), (_, fine_samples) = coarse.train_step(), fine.train_step()
    assert 0.2 < coarse_samples / fine_samples < 0.3, (coarse_samples, fine_samples)
    steps = []
    for _ in range(4):
        coarse.train_step()
        steps.append(coarse.march_step() * 128 / diagonal)  # in fine steps, from step 2 on
    assert steps == pytest.approx([2, 2, 1, 1])
    assert trainer("null", "64").march_step() == pytest.approx(diagonal / 64)  # a null phase is skipped

    same, off = trainer("128", "256"), trainer("null", "null")
    assert [same.train_step() for _ in range(3)] == [off.train_step() for _ in range(3)]


BAD_TRAINING_INPUT = [("object=teapot", "object"), ("train.steps=0", "train.steps"),
                      ("train.n_views=99", "train.n_views"), ("eval.split=val", "eval.split"),
                      ("train.adam_betas=[0.9]", "train.adam_betas"),
                      ("train.occupancy_threshold=1", "train.occupancy_threshold"),
                      ("train.surface_colour_weight=-1", "train.surface_colour_weight"),
                      ("train.positive_opacity_weight=-1", "train.positive_opacity_weight"),
                      ("train.samples_per_step=0", "train.samples_per_step"),
                      ("train.density_unit=furlong", "train.density_unit"),
                      ("train.positive_fraction=1.5", "train.positive_fraction"),
                      ("train.rays_per_step=300000", "train.rays_per_step"),
                      ("train.lr_start_factor=0.5", "train.lr_start_factor"),
                      ("train.lr_start_steps=-1", "train.lr_start_steps"),
                      ("train.coarse_samples_per_diagonal=0", "train.coarse_samples_per_diagonal"),
                      ("train.coarse_march_steps=-1", "train.coarse_march_steps"),
                      ("train.medium_samples_per_diagonal=0", "train.medium_samples_per_diagonal"),
                      ("train.medium_march_steps=-1", "train.medium_march_steps"),
                      ("eval.test_poses=noisy", "eval.test_poses")]


@pytest.mark.parametrize("override, key", BAD_TRAINING_INPUT)
def test_bad_training_input(tiny_dataset: Path, tmp_path: Path, override: str, key: str):
    """Each check in the stage's own function (a subprocess each would spend 5 s importing)."""
    from objnerf.train.stage import train_and_evaluate

    cfg = compose("train", [f"data={tiny_dataset}", "object=cup", f"out_dir={tmp_path / 'run'}", override])
    with pytest.raises(ObjnerfError) as raised:
        train_and_evaluate(cfg)
    assert raised.value.where == key, str(raised.value)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("override, key", [BAD_TRAINING_INPUT[0], BAD_TRAINING_INPUT[2], BAD_TRAINING_INPUT[-1]])
def test_bad_training_input_from_the_command_line(tiny_dataset: Path, tmp_path: Path, override: str, key: str):
    """As a user meets it: exit 2, one last line naming the key, no run folder."""
    result = run_stage("objnerf.train", f"data={tiny_dataset}", "object=cup", f"out_dir={tmp_path / 'run'}", override)
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1].startswith(f"error: {key}:"), result.stderr[-2000:]
    assert not (tmp_path / "run").exists()


def test_fused_and_reference_kernels_train_to_the_same_metrics(cup_close: Path, tmp_path: Path):
    """The same seeded run on the fused kernels and on plain PyTorch: the encodings agree to
    float rounding and the marchers exactly, so the metrics agree closely (not bit for bit:
    rounding differences grow over the steps)."""
    from objnerf.evaluation.run import evaluate_run
    from objnerf.train.engine.trainer import Trainer, prepare

    metrics = {}
    for kernels in ("fused", "reference"):
        cfg = compose("train", [f"data={cup_close}", "object=cup", "out_dir=/nonexistent", "train.steps=120",
                                "eval.split=train", "eval.previews=0", f"train.kernels={kernels}", *SMALL_TRAIN])
        trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
        assert trainer.field.fused == (kernels == "fused")
        for _ in range(cfg.train.steps):
            trainer.train_step()
        metrics[kernels] = evaluate_run(cfg, trainer, tmp_path / kernels)
    fused_run, reference_run = metrics["fused"], metrics["reference"]
    assert fused_run["iou"] > 0.8, fused_run
    assert abs(fused_run["iou"] - reference_run["iou"]) < 0.005, metrics
    assert abs(fused_run["depth_mae_cm"] - reference_run["depth_mae_cm"]) < 0.05, metrics


def test_the_tables_stepped_in_the_backward_train_the_field_the_optimiser_would(cup_close: Path):
    """The trainer hands the tables' Adam step to the fused backward (``encoding.TableStepInBackward``,
    ``optim.Adam.hand_over``): 30 steps from one seed with it and with the optimiser stepping the
    tables end with the same field, bit for bit where torch runs its AVX2 Adam kernel (which
    ``csrc/adam.h`` rounds as) and to float rounding elsewhere, and the same step counts."""
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", "out_dir=/nonexistent", "train.steps=30", *SMALL_TRAIN])
    fields, counts = [], []
    for hand_over in (True, False):
        trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
        assert trainer.field.fused and trainer.field.encoding.table_step is not None, "the trainer hands the step over"
        if not hand_over:
            trainer.field.encoding.table_step = None
        for _ in range(30):
            trainer.train_step()
        assert (trainer.field.encoding.tables.grad is None) == hand_over
        fields.append(trainer.field.state_dict())
        counts.append([float(s["step"]) for s in trainer.field_optimizer.state.values()])
    assert counts[0] == counts[1] == [30.0] * len(counts[0])
    same_bits = torch.backends.cpu.get_cpu_capability() == "AVX2"
    for name, value in fields[0].items():
        if same_bits:
            assert torch.equal(value, fields[1][name]), name
        assert float((value - fields[1][name]).norm()) <= 1e-4 * float(fields[1][name].norm()), name


def test_required_fused_kernels_that_cannot_build_are_a_one_line_error(tiny_dataset: Path, tmp_path: Path):
    env = dict(os.environ, CXX=str(tmp_path / "no-such-compiler"), OBJNERF_BUILD_DIR=str(tmp_path / "builds"))
    result = subprocess.run([sys.executable, "-m", "objnerf.train", f"data={tiny_dataset}", "object=cup",
                             f"out_dir={tmp_path / 'run'}", "train.kernels=fused"], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 2, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith("error: train.kernels: fused was asked for"), result.stderr[-3000:]
    assert "Traceback" not in result.stderr and not (tmp_path / "run").exists()


def test_the_mask_robust_mode_never_reads_the_true_masks(cup_close: Path, tmp_path: Path):
    """Two datasets that differ only in their true instance maps (one of them blank) train to
    bit-identical fields in the mask-robust mode, for either method: what it ignores comes from
    the field and the given masks alone."""
    from objnerf import io
    from objnerf.dataset import dataset_to_json, load_dataset
    from objnerf.train.engine.trainer import Trainer, prepare

    dataset = load_dataset(cup_close)
    blank = tmp_path / "blank_ids.png"
    io.write_instances(blank, np.zeros((dataset.intrinsics.h, dataset.intrinsics.w), np.uint16))
    for frame in dataset.frames:
        frame.gt_instance_path = blank
    altered = tmp_path / "altered"
    altered.mkdir()
    io.write_json(altered / "transforms.json", dataset_to_json(dataset, altered))
    for method in ("agreement", "trimmed"):
        fields = []
        for data in (cup_close, altered):
            cfg = compose("train", [f"data={data}", "object=cup", "out_dir=/nonexistent", "train.steps=30",
                                    "train.robust_masks=true", f"train.robust.method={method}",
                                    "train.robust.warmup_fraction=0.3", *SMALL_TRAIN])
            trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
            for _ in range(30):
                trainer.train_step()
            fields.append(trainer.field.state_dict())
        for name, value in fields[0].items():
            assert torch.equal(value, fields[1][name]), (method, name)


def test_the_mask_robust_mode_ignores_the_rays_the_field_disputes(cup_close: Path):
    """After the warm-up, the loss of a batch equals the loss over the rays the rule keeps:
    recomputed by hand from the same render (closed form: ignored rays weigh 0)."""
    from objnerf.train.engine import losses
    from objnerf.train.engine.trainer import Trainer, prepare

    cfg = compose("train", [f"data={cup_close}", "object=cup", "out_dir=/nonexistent", "train.steps=40",
                            "train.robust_masks=true", "train.robust.warmup_fraction=0.5", *SMALL_TRAIN])
    trainer = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    assert not trainer.robust_now()
    for _ in range(20):
        trainer.train_step()
    assert trainer.robust_now()
    seen = {}
    original = losses.total_loss

    def spy(out, positive, pixel, background, distance, weights, batch_size, ray_weights=None, robust=None):
        seen.update(out=out, positive=positive, pixel=pixel, background=background, distance=distance)
        return original(out, positive, pixel, background, distance, weights, batch_size, ray_weights, robust)

    losses.total_loss = spy
    try:
        loss, _ = trainer.optimise()
    finally:
        losses.total_loss = original
    out, positive = seen["out"], seen["positive"]
    plain = original(out, positive, seen["pixel"], seen["background"], seen["distance"], cfg.train, batch_size=1024)
    keep = ~torch.where(positive, out.opacity < cfg.train.robust.empty_opacity, out.opacity > cfg.train.robust.solid_opacity)
    assert 0 < int(keep.sum()) <= len(keep)
    target = torch.where(positive[:, None], seen["pixel"], seen["background"])
    per_ray = losses.photometric_error(out.colour, target) + cfg.train.surface_colour_weight * \
        losses.surface_colour_error(out.surface_colour, seen["pixel"], positive) + \
        cfg.train.positive_opacity_weight * losses.positive_opacity_error(out.opacity, positive)
    supervised = losses.depth_supervised(positive, seen["distance"], out.final_transmittance, cfg.train.depth_max_transmittance)
    per_ray = per_ray + cfg.train.depth_weight * losses.depth_error(out.depth, seen["distance"], supervised)
    assert loss == pytest.approx(float((per_ray * keep).sum().detach()) / 1024, rel=1e-5)
    assert float(plain.detach()) >= loss - 1e-9
