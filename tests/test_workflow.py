"""The workflow through the real Snakemake: a tiny DAG end to end, kill and rerun, lint, and the
SLURM profile's dry run."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from objnerf import workflow as study
from tests.conftest import REPO

SNAKEMAKE = [sys.executable, "-m", "snakemake"]


def snakemake(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([*SNAKEMAKE, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_experiments_expand_from_conf_only():
    profile, experiments = study.load_profile("paper")
    runs = study.all_runs(experiments)
    baseline = [r for r in runs if r.experiment == "baseline"]
    assert len(baseline) == 4 * 5 * 2 * 2  # objects x views x depth x radius (conf/experiment/baseline.yaml)
    pose = [r for r in runs if r.experiment == "pose_noise"]
    assert len(pose) == 4 * (6 + 5) * 2 * 2  # translation and rotation swept separately, zero shared
    assert len({r.run_dir for r in runs}) < len(runs), "instance-noise IoU 1.0 reuses the baseline's runs"
    _, smoke = study.load_profile("smoke")
    assert {r.experiment for r in study.all_runs(smoke)} == {"baseline", "instance_noise", "pose_noise", "constrained"}
    with pytest.raises(ValueError, match="unknown"):
        study.load_profile("nope")


def test_a_tiny_dag_end_to_end(tmp_path: Path):
    results = tmp_path / "results"
    result = snakemake("--cores", "2", "reproduce_all", "--config", "profile=tiny", f"results={results}")
    assert result.returncode == 0, result.stderr[-4000:]
    with open(results / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {row["experiment"] for row in rows} == {"baseline", "instance_noise", "pose_noise", "constrained"}
    assert all(row["steps"] == "30" for row in rows)
    pose_row = next(row for row in rows if row["experiment"] == "pose_noise")
    assert pose_row["eval_split"] == "train" and float(pose_row["pose_trans_err_cm_init"]) > 0.5
    for name in ("table2.md", "table2.tex", "baseline.png", "instance_noise.png", "pose_noise.png", "qualitative.png"):
        assert (results / "report" / name).stat().st_size > 0, name
    table = (results / "report" / "table2.md").read_text()
    assert "0.5 ± 0.3" in table and "Segmenter" in table  # the paper's values beside ours
    again = snakemake("--cores", "2", "reproduce_all", "--config", "profile=tiny", f"results={results}", "-n")
    assert "Nothing to be done" in again.stdout + again.stderr


def test_kill_and_rerun_finishes_without_redoing_work(tmp_path: Path):
    results = tmp_path / "results"
    args = [*SNAKEMAKE, "--cores", "1", "reproduce_all", "--config", "profile=tiny", f"results={results}"]
    process = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    checkpoint = None
    while time.time() < deadline and checkpoint is None:  # wait for a training run to be half way
        found = list((results / "runs").rglob(".*.checkpoint.pt")) if (results / "runs").exists() else []
        checkpoint = found[0] if found else None
        time.sleep(0.2)
    assert checkpoint is not None, "no training run started"
    renders = sorted((results / "datasets").glob("*/render/transforms.json"))
    stamps = {path: path.stat().st_mtime_ns for path in renders}
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert snakemake("--unlock", "--config", "profile=tiny", f"results={results}").returncode == 0
    result = snakemake("--cores", "2", "reproduce_all", "--config", "profile=tiny", f"results={results}", "--rerun-incomplete")
    assert result.returncode == 0, result.stderr[-4000:]
    assert (results / "report" / "table2.md").exists()
    for path, stamp in stamps.items():
        assert path.stat().st_mtime_ns == stamp, f"{path} was rendered again"
    assert not list((results / "runs").rglob(".*.checkpoint.pt")), "finished runs leave no checkpoint"
    assert not list(results.rglob("*.partial")), "no half-written folder or file is left"


def test_lint_is_clean():
    result = snakemake("--lint", "--config", "profile=smoke")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Congratulations, your workflow is in a good condition!" in result.stdout + result.stderr


def test_slurm_profile_dry_run():
    result = snakemake("-n", "--profile", "workflow/profiles/slurm", "reproduce_all", "--config", "profile=paper")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "train" in result.stdout and "578" in result.stdout  # the whole paper study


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
