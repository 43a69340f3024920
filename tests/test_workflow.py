"""The workflow through the real Snakemake: a tiny DAG end to end, kill and rerun, lint, and the
SLURM profile's dry run."""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from objnerf import workflow as study
from objnerf.job_resources import job_resources, runs_in_benchmark
from tests.conftest import REPO

pytestmark = pytest.mark.slow  # every test here runs Snakemake, most of them the whole tiny DAG

SNAKEMAKE = [sys.executable, "-m", "snakemake"]
# the workflow's own default (workflow/schemas/config.schema.yaml): runs a training job trains
DEFAULT_TRAIN_BATCH = yaml.safe_load((REPO / "workflow" / "schemas" / "config.schema.yaml").read_text())["properties"]["train_batch"]["default"]


def snakemake(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([*SNAKEMAKE, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_experiments_expand_from_conf_only():
    profile, experiments = study.load_profile("paper")
    runs = study.all_runs(experiments)
    assert set(experiments) == {"baseline", "instance_noise", "pose_noise", "constrained"}  # the paper's; mask_robust is ours
    assert {r.method for r in runs} == {"paper"} and all(r.run_dir.endswith("_paper") for r in runs)
    baseline = [r for r in runs if r.experiment == "baseline"]
    assert len(baseline) == 4 * 5 * 2 * 2  # objects x views x depth x radius (objnerf/conf/experiment/baseline.yaml)
    pose = [r for r in runs if r.experiment == "pose_noise"]
    assert len(pose) == 4 * (6 + 5) * 2 * 2 * 2  # translation and rotation swept separately, zero shared; x radius
    assert {r.scene.rsplit("-r", 1)[1] for r in runs if r.experiment in ("pose_noise", "instance_noise")} == {"0.6", "1.1"}
    assert len({r.run_dir for r in runs}) < len(runs), "instance-noise IoU 1.0 reuses the baseline's runs"
    assert not any(r.robust for r in runs), "the mask-robust mode is ours, never the paper's method"

    _, both = study.load_profile("study")
    runs = study.all_runs(both)
    for name in ("baseline", "instance_noise", "constrained"):  # Table II, Figs. 7 and 8 under both methods
        assert {r.method for r in runs if r.experiment == name} == {"paper", "ours"}, name
    robust = [r for r in runs if r.experiment == "mask_robust"]
    assert len(robust) == 4 * 3 * 2 * 2 and sum(r.robust for r in robust) == 24  # objects x IoU x depth x mode
    assert {r.run_dir for r in robust if not r.robust and r.masks != "ideal"} <= {r.run_dir for r in runs if r.experiment == "instance_noise"}
    assert all(("_robust_" in r.run_dir) == r.robust and r.run_dir.endswith(f"_{r.method}") for r in runs)
    assert sum(r.robust for r in runs if r.experiment == "constrained") == 4 * 2 * 2 * 2  # Table II's rows again, mask-robust
    assert not any(r.robust and r.method == "paper" for r in runs)
    _, smoke = study.load_profile("smoke")
    assert {r.experiment for r in study.all_runs(smoke)} == {"baseline", "instance_noise", "pose_noise", "constrained", "mask_robust"}
    with pytest.raises(ValueError, match="unknown"):
        study.load_profile("nope")


def test_the_paper_profile_trains_the_papers_method_only():
    """A dry run of profile=paper: every training job is method=paper, and each kind of job's
    composed train config has zero weight on every term the paper lacks."""
    from objnerf.cli import compose

    result = snakemake("-n", "-p", "reproduce_all", "--config", "profile=paper")
    assert result.returncode == 0, result.stderr[-3000:]
    batches = [shlex.split(line.split("Shell command:", 1)[-1]) for line in (result.stdout + result.stderr).splitlines()
               if " -m objnerf.train.batch " in line]
    runs = [shlex.split(run) for words in batches for run in words[words.index("objnerf.train.batch") + 1:words.index("2>")]]
    profile, experiments = study.load_profile("paper")
    assert len(runs) == len({run.run_dir for run in study.all_runs(experiments)})
    kinds = set()
    for args in runs:
        assert "train=paper" in args and next(a for a in args if a.startswith("out_dir=")).endswith("_paper"), args
        kinds.add(tuple(a for a in args if not a.startswith(("data=", "out_dir=", "object=", "seed=", "train.n_views="))))
    assert 1 < len(kinds) < 20, len(kinds)
    for args in kinds:
        train = compose("train", ["data=x", "out_dir=y", "object=cup", *args]).train
        assert train.surface_colour_weight == 0 and train.positive_opacity_weight == 0, args
        assert train.robust_masks is False and train.positive_fraction is None, args
        assert train.rgb_loss == "huber" and train.density_unit == "box", args  # Instant-NGP's
        assert train.steps == 2000 and train.field.levels == 16 and train.field.log2_table_size == 19, args


def test_a_tiny_dag_end_to_end(tiny_dag_killed_and_rerun):
    """Every output of the whole tiny DAG, as the kill-and-rerun fixture below leaves it (a run
    that was killed three times must end where an uninterrupted one does)."""
    results = tiny_dag_killed_and_rerun.results
    with open(results / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {row["experiment"] for row in rows} == {"baseline", "instance_noise", "pose_noise", "constrained", "mask_robust"}
    assert all(row["steps"] == "30" for row in rows)
    robust_row = next(row for row in rows if row["experiment"] == "mask_robust")
    assert robust_row["robust"] == "True" and robust_row["run_dir"].endswith("_robust_ours")
    assert {row["method"] for row in rows if row["experiment"] == "baseline"} == {"paper", "ours"}
    assert all(row["run_dir"].endswith("_" + row["method"]) for row in rows)
    assert {json.loads((results / row["run_dir"] / "metrics.json").read_text())["method"] for row in rows
            if row["method"] == "paper"} == {"paper"}  # train=paper trained exactly the paper's method
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert {row["git_commit"].removesuffix("-dirty") for row in rows} == {head}
    assert {row["compute_device"] for row in rows} == {"cpu"} and all(row["compute_cpu"] for row in rows)
    assert all(float(row["chamfer_cm"]) >= 0 for row in rows)  # every run has its mesh scored
    pose_row = next(row for row in rows if row["experiment"] == "pose_noise")
    assert pose_row["eval_split"] == "train" and float(pose_row["pose_trans_err_cm_init"]) > 0.5
    for name in ("table2.md", "table2.tex", "baseline.png", "instance_noise.png", "pose_noise.png", "mask_robust.png",
                 "surface.md", "qualitative.png", "findings.md"):
        assert (results / "report" / name).stat().st_size > 0, name
        if name.endswith(".png"):  # every figure also as a vector graphic
            assert (results / "report" / name).with_suffix(".svg").read_text().lstrip().startswith("<?xml"), name
    table = (results / "report" / "table2.md").read_text()
    assert "0.5 ± 0.3" in table and "Segmenter" in table  # the paper's values beside ours
    assert "| paper |" in table and "| ours |" in table and f"at commit {head}" in table  # both methods, one commit
    assert all(int(row["eval_masked_pixels"]) >= 0 for row in rows)
    assert ("No pixel was left out" in table) == all(int(row["eval_masked_pixels"]) == 0 for row in rows)
    findings = (results / "report" / "findings.md").read_text()
    assert findings.index("# Method: the paper's") < findings.index("# Method: ours") and f"at commit {head}" in findings
    # every job's time and memory (benchmark:), one file per job of every rule; the training jobs'
    # files name the runs they timed, each run once
    for stage, count in (("render", 2), ("poses", 1), ("masks", 1)):
        timings = list((results / "benchmarks" / stage).rglob("*.tsv"))
        assert len(timings) >= count, stage
        assert all(float(t.read_text().splitlines()[1].split("\t")[0]) > 0 for t in timings), stage
    batches = study.train_batches(study.all_runs(study.load_profile("tiny")[1]), DEFAULT_TRAIN_BATCH)
    timings = sorted((results / "benchmarks" / "train").rglob("*.tsv"))
    assert sorted(str(results / "benchmarks" / "train" / f"{batch.name}.tsv") for batch in batches) == [str(t) for t in timings]
    assert sum(runs_in_benchmark(t) for t in timings) == len({row["run_dir"] for row in rows}) > len(timings)
    assert (results / "benchmarks" / "report.tsv").exists() and (results / "benchmarks" / "aggregate.tsv").exists()
    for batch in (DEFAULT_TRAIN_BATCH, 1):  # a job a run runs the batches' command: nothing to train again
        again = snakemake("--cores", "2", "reproduce_all", "--config", "profile=tiny", f"results={results}",
                          f"train_batch={batch}", "-n")
        assert "Nothing to be done" in again.stdout + again.stderr, (batch, again.stdout[-3000:])


def _staging_folders(root: Path, pattern: str) -> list[Path]:
    return [p for p in root.glob(pattern) if p.is_dir()] if root.exists() else []


# Moments to kill the workflow at, each seen from the files it leaves: a render half written, a
# training run half way (its checkpoint), a finished training run writing its renders.
KILL_MOMENTS = {
    "rendering": lambda results: bool(_staging_folders(results / "datasets", "*/.render.partial")),
    "training": lambda results: (results / "runs").exists() and any((results / "runs").rglob(".*.checkpoint.pt")),
    "writing renders": lambda results: bool(_staging_folders(results / "runs", "*/*/*/.*.partial")),
}


@dataclass
class KilledAndRerun:
    results: Path
    killed_at: list
    stamps: dict


@pytest.fixture(scope="module")
def tiny_dag_killed_and_rerun(tmp_path_factory) -> KilledAndRerun:
    """The tiny DAG killed (SIGKILL to its process group) at each moment of KILL_MOMENTS in turn,
    rerun in between, and rerun to the end."""
    results = tmp_path_factory.mktemp("killed") / "results"
    args = [*SNAKEMAKE, "--cores", "2", "reproduce_all", "--config", "profile=tiny", f"results={results}",
            "--rerun-incomplete"]
    killed_at, stamps = [], {}
    for attempt in range(len(KILL_MOMENTS) + 1):
        process = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                   start_new_session=True)
        deadline, moment = time.time() + 600, None
        while moment is None and process.poll() is None and time.time() < deadline:
            moment = next((name for name, seen in KILL_MOMENTS.items() if name not in killed_at and seen(results)), None)
            time.sleep(0.01)
        if moment is None:  # it finished (or hung): no moment left to kill at
            _, stderr = process.communicate(timeout=600)
            assert process.returncode == 0, stderr[-4000:]
            break
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        killed_at.append(moment)
        for path in results.glob("datasets/*/render/transforms.json"):
            stamps.setdefault(path, path.stat().st_mtime_ns)
        assert snakemake("--unlock", "--config", "profile=tiny", f"results={results}").returncode == 0
    return KilledAndRerun(results, killed_at, stamps)


def test_kill_at_several_moments_and_rerun_finishes(tiny_dag_killed_and_rerun):
    """The last rerun finishes with every output whole, nothing partial left anywhere, and no
    finished render made again."""
    results, killed_at, stamps = (tiny_dag_killed_and_rerun.results, tiny_dag_killed_and_rerun.killed_at,
                                  tiny_dag_killed_and_rerun.stamps)
    assert sorted(killed_at) == sorted(KILL_MOMENTS), f"killed at {killed_at} only"
    assert (results / "report" / "table2.md").exists() and (results / "metrics.csv").exists()
    for path, stamp in stamps.items():
        assert path.stat().st_mtime_ns == stamp, f"{path} was rendered again"
    assert len(list(results.glob("runs/*/*/*/*/metrics.json"))) == len({r.run_dir for r in study.all_runs(study.load_profile("tiny")[1])})
    assert not list((results / "runs").rglob(".*.checkpoint.pt")), "finished runs leave no checkpoint"
    leftovers = [p for p in results.rglob(".*") if p.name.endswith((".partial", ".old"))]
    assert not leftovers, f"half-written files or folders left: {leftovers}"


def test_a_stage_killed_in_structure_from_motion_reruns_cleanly(diorama_sequence: Path, tmp_path: Path):
    """The poses stage killed while pycolmap works (as soon as its database appears, and a
    second later), then run again: its output is whole and nothing of the killed attempts is
    left beside it."""
    out = tmp_path / "poses_sfm"
    database = tmp_path / ".poses_sfm.sfm.partial" / "database.db"
    # left in the killed attempt's folder: the next attempt's database counts only once the
    # stage has cleared that folder (else the wait below could see the old one and kill the
    # stage while it clears)
    stale = database.parent / "stale"
    command = [sys.executable, "-m", "objnerf.poses", f"in_dir={diorama_sequence}", f"out_dir={out}", "poses=sfm",
               "poses.threads=1"]
    for delay in (0.0, 1.0):
        process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   start_new_session=True)
        deadline = time.time() + 300
        while (stale.exists() or not database.exists()) and process.poll() is None and time.time() < deadline:
            time.sleep(0.01)
        time.sleep(delay)
        assert process.poll() is None, "structure from motion ended before the kill"
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        assert not out.exists() and database.exists()  # killed mid-way, its work folder left behind
        stale.touch()
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (out / "transforms.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses_sfm"]


def test_lint_is_clean():
    result = snakemake("--lint", "--config", "profile=smoke")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Congratulations, your workflow is in a good condition!" in result.stdout + result.stderr


def train_jobs(jobs: dict[str, int]) -> int:
    """The training jobs in a job table: the rule train's (train_batch=1) or the batches' (train_000, ...)."""
    return sum(count for name, count in jobs.items() if re.fullmatch(r"train(_\d+)?", name))


def job_table(output: str) -> dict[str, int]:
    """Snakemake's "Job stats" table (``job count`` rows up to ``total``) as a dict."""
    lines = output[output.index("Job stats:"):].splitlines()[3:]
    table = {}
    for line in lines:
        name, count = line.split()
        table[name] = int(count)
        if name == "total":
            return table
    raise AssertionError("no total row in the job table")


def test_slurm_profile_dry_run():
    result = snakemake("-n", "--profile", "workflow/profiles/slurm", "reproduce_all", "--config", "profile=paper")
    assert result.returncode == 0, result.stderr[-3000:]
    jobs = job_table(result.stdout)
    _, experiments = study.load_profile("paper")
    runs = study.all_runs(experiments)
    batches = study.train_batches(runs, DEFAULT_TRAIN_BATCH)
    assert train_jobs(jobs) == len(batches) and all(jobs[f"train_{i:03d}"] == 1 for i in range(len(batches)))
    assert jobs["render"] == len({run.scene for run in runs})
    assert jobs["total"] == sum(count for name, count in jobs.items() if name != "total")
    one_a_run = snakemake("-n", "--profile", "workflow/profiles/slurm", "reproduce_all", "--config", "profile=paper", "train_batch=1")
    assert one_a_run.returncode == 0, one_a_run.stderr[-3000:]
    assert job_table(one_a_run.stdout)["train"] == len({run.run_dir for run in runs})  # the whole paper study, each run once


def test_a_batch_is_runs_of_one_dataset_and_split_each_run_in_one():
    """Every run of the study profile is in exactly one batch, of at most train_batch runs of one
    dataset and split, each dataset's split as evenly as its count allows."""
    _, experiments = study.load_profile("study")
    runs = study.all_runs(experiments)
    for size in (1, 3, DEFAULT_TRAIN_BATCH):
        batches = study.train_batches(runs, size)
        assert sorted(run.run_dir for batch in batches for run in batch.runs) == sorted({run.run_dir for run in runs})
        assert all(len({(run.dataset, run.split) for run in batch.runs}) == 1 for batch in batches)
        sizes = {}
        for batch in batches:
            sizes.setdefault((batch.dataset, batch.runs[0].split), []).append(len(batch.runs))
        assert all(len(group) == -(-sum(group) // size) and max(group) - min(group) <= 1 for group in sizes.values()), size
        assert len({batch.name for batch in batches}) == len(batches)
    with pytest.raises(ValueError, match="at least 1"):
        study.train_batches(runs, 0)


def test_each_job_asks_for_its_measured_resources_and_a_retry_for_more_memory():
    """The rules' mem_mb, runtime, cpus_per_task and threads are objnerf/conf/resources.yaml's
    for the profile that runs; a second attempt asks for twice the memory."""
    measured = job_resources("tiny", "train")
    first = study.train_batches(study.all_runs(study.load_profile("tiny")[1]), DEFAULT_TRAIN_BATCH)[0]
    for attempt, batch in ((1, DEFAULT_TRAIN_BATCH), (2, DEFAULT_TRAIN_BATCH), (1, 1)):
        result = snakemake("-n", "-p", "--attempt", str(attempt), "--profile", "workflow/profiles/slurm", "reproduce_all",
                           "--config", "profile=tiny", "results=/nonexistent/results", f"train_batch={batch}")
        assert result.returncode == 0, result.stderr[-3000:]
        train = result.stdout[result.stdout.index("rule train_000:" if batch > 1 else "rule train:"):]
        runs = len(first.runs) if batch > 1 else 1  # a batch asks for its runs' time
        resources = dict(item.split("=", 1) for item in train[train.index("resources: ") + 11:].splitlines()[0].split(", "))
        assert int(resources["mem_mb"]) == measured.mem_mb * attempt
        assert int(resources["runtime"]) == measured.runtime * runs and int(resources["cpus_per_task"]) == measured.cpus_per_task
        assert train.split("rule ", 2)[1].count(f"train.threads={measured.cpus_per_task}") == runs


def test_a_profiles_null_reaches_training_as_null():
    """The measure profile's stage configs compose as the DAG composes them, and its null (no
    coarse start) reaches training as null, not as the string None."""
    from objnerf.cli import compose

    profile, experiments = study.load_profile("measure")
    study.check_stage_configs(profile, experiments)
    run = study.all_runs(experiments)[0]
    args = study.train_args(run.split, Path(run.run_dir).name, profile)
    assert "train.coarse_samples_per_diagonal=null" in args
    train = compose("train", ["data=x", "out_dir=y", *args]).train
    assert train.coarse_samples_per_diagonal is None and train.medium_samples_per_diagonal is None


def test_config_typos_fail_before_any_job(tmp_path: Path):
    """A mistyped workflow key, and a mistyped stage key in a profile, each stop the dry run with
    the key named, before anything is written."""
    typo = snakemake("-n", "reproduce_all", "--config", "profle=paper", f"results={tmp_path / 'a'}")
    assert typo.returncode != 0 and "'profle' was unexpected" in typo.stdout + typo.stderr
    profile = tmp_path / "mine.yaml"
    tiny = (REPO / "objnerf" / "conf" / "profile" / "tiny.yaml").read_text()
    profile.write_text(tiny.replace("  steps: 30", "  stpes: 30"))
    stage_typo = snakemake("-n", "reproduce_all", "--config", f"profile={profile}", f"results={tmp_path / 'b'}")
    assert stage_typo.returncode != 0 and "train.stpes" in stage_typo.stdout + stage_typo.stderr
    profile.write_text(tiny)  # the same profile without the typo is a valid study of one's own
    fine = snakemake("-n", "reproduce_all", "--config", f"profile={profile}", f"results={tmp_path / 'c'}")
    assert fine.returncode == 0, fine.stderr[-3000:]
    assert train_jobs(job_table(fine.stdout)) == len(study.train_batches(study.all_runs(study.load_profile("tiny")[1]),
                                                                          DEFAULT_TRAIN_BATCH))
    assert not any((tmp_path / name).exists() for name in "abc")


def test_hydra_sweeps_can_go_to_slurm():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from objnerf import config
    from objnerf.cli import CONF_DIR

    config.register()
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        cfg = compose("train", ["data=d", "object=cup", "out_dir=r", "hydra/launcher=objnerf_slurm"], return_hydra_config=True)
    assert cfg.hydra.launcher._target_.endswith("SlurmLauncher") and cfg.hydra.launcher.gpus_per_node == 1


def test_a_stage_sweeps_with_multirun(tiny_dataset: Path, tmp_path: Path):
    result = subprocess.run([sys.executable, "-m", "objnerf.poses", "-m", f"in_dir={tiny_dataset}",
                             f"out_dir={tmp_path}/noise_" + "${poses.sigma_t}", "poses=noise", "poses.sigma_t=0.01,0.02",
                             f"hydra.sweep.dir={tmp_path}/sweep"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "noise_0.01" / "transforms.json").exists() and (tmp_path / "noise_0.02" / "transforms.json").exists()


def test_a_users_capture_end_to_end(cup_close: Path, tmp_path: Path):
    """`snakemake user_scene` on a COLMAP capture: ingest, one run per object, the small report."""
    capture = tmp_path / "my-capture"
    export = subprocess.run([sys.executable, "-m", "objnerf.export", "format=colmap", f"in_dir={cup_close}",
                             f"out_dir={capture}"], cwd=REPO, capture_output=True, text=True)
    assert export.returncode == 0, export.stderr[-2000:]
    results = tmp_path / "results"
    result = snakemake("--cores", "2", "user_scene", "--config", f"scene={capture}", "format=colmap",
                       f"instances={capture / 'instances'}", f"depths={capture / 'depth'}", "depth_scale=0.001",
                       f"objects={capture / 'objects.json'}", f"results={results}",
                       "train_overrides=train.steps=40 eval.mesh.resolution=32 train.rays_per_step=1024")
    assert result.returncode == 0, result.stderr[-4000:]
    scene = results / "user" / "my-capture"
    with open(scene / "report" / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [row["object"] for row in rows] == ["cup"] and rows[0]["steps"] == "40"
    assert int(rows[0]["n_eval_views"]) == len(study_test_frames(scene)) > 0
    index = (scene / "report" / "index.md").read_text()
    assert "world units: metres" in index and "| cup " in index
    assert (scene / "report" / "panel.png").stat().st_size > 0 and (scene / "runs" / "cup" / "mesh.ply").exists()
    missing = snakemake("-n", "user_scene", "--config", f"results={results}")
    assert missing.returncode != 0 and "user_scene needs --config scene=... format=... instances=..." in missing.stdout + missing.stderr


def study_test_frames(scene: Path) -> list:
    from objnerf.dataset import load_dataset

    return load_dataset(scene / "data").split("test")
