"""The SLURM profile (``workflow/profiles/slurm``) run for real: a one-node cluster on this machine
(``make slurm``, ``workflow/slurm/local-cluster.sh``), Snakemake's SLURM executor plugin, the
project's profile with only the status command and the number of jobs overridden, and job
states from squeue (there is no accounting daemon). The run is interrupted twice on the way:
its training job is cancelled with ``scancel``, and on the rerun its first attempt is given
too little memory, so that SLURM kills it and the retry asks for more."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from objnerf import workflow as study
from objnerf.job_resources import load as load_resources, read_benchmark
from tests.test_workflow import DEFAULT_TRAIN_BATCH, REPO, SNAKEMAKE, job_table, snakemake

pytestmark = pytest.mark.slow
CLUSTER = REPO / "workflow" / "slurm" / "local-cluster.sh"
# the local node has 2 cores and no accounting; the sizes are the tiny profile's measured ones
# (objnerf/conf/resources.yaml), which fit it. Its jobs take seconds, so the plugin asks after
# them every second or so rather than the profile's 40 s (how often it asks, not what it runs).
LOCAL = ["--profile", "workflow/profiles/slurm", "--slurm-status-command", "squeue", "--jobs", "2", "--latency-wait", "5",
         "--slurm-init-seconds-before-status-checks", "1", "--default-resources", "slurm_account=none"]
# what may differ between two runs of the same job: when and where it ran
NOT_COMPARED = {"train_seconds", "samples_per_second", "phase_seconds", "git_commit", "compute", "device", "config"}


def responding() -> bool:
    if shutil.which("sinfo") is None:
        return False
    result = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=30)
    return result.returncode == 0 and any(state in result.stdout for state in ("idle", "mixed", "allocated"))


@pytest.fixture(scope="module")
def cluster():
    """The local cluster: the one already up, or one started here (and stopped after)."""
    started = False
    if not responding():
        if os.geteuid() != 0:
            pytest.skip("no SLURM cluster answers here, and starting one (make slurm) needs root")
        up = subprocess.run(["bash", str(CLUSTER), "up"], capture_output=True, text=True, timeout=900)
        if up.returncode != 0:
            pytest.skip(f"could not start a local SLURM cluster: {(up.stderr or up.stdout).strip().splitlines()[-1:]}")
        started = True
    yield
    if started:
        subprocess.run(["bash", str(CLUSTER), "down"], capture_output=True, timeout=60)


def one_run() -> tuple[str, str]:
    """The tiny profile's first baseline run of the paper's method (render, poses, masks, train),
    and the rule of its training job: the batch of runs it is trained in (train_batch's default)."""
    _, experiments = study.load_profile("tiny")
    run = next(run.run_dir for run in study.all_runs(experiments) if run.experiment == "baseline" and run.method == "paper")
    batches = study.train_batches(study.all_runs(experiments), DEFAULT_TRAIN_BATCH)
    return run, next(f"train_{i:03d}" for i, batch in enumerate(batches) if run in [r.run_dir for r in batch.runs])


def metrics_of(results: Path, run: str) -> dict:
    metrics = json.loads((results / run / "metrics.json").read_text())
    # NaN (no depth where the tiny field holds no surface) is never equal to itself: compare it by name
    return {key: "nan" if isinstance(value, float) and math.isnan(value) else value
            for key, value in metrics.items() if key not in NOT_COMPARED}


def running_train_job(timeout: float) -> str:
    """The SLURM id of the training job once it is running (the plugin puts the rule in the comment)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        queue = subprocess.run(["squeue", "-h", "-t", "R", "-o", "%i %k"], capture_output=True, text=True).stdout
        for line in queue.splitlines():
            job, _, comment = line.partition(" ")
            if comment.startswith("rule_train"):
                return job
        time.sleep(0.5)
    raise AssertionError(f"no training job ran within {timeout} s")


def files_under(folder: Path) -> dict[str, int]:
    return {str(path.relative_to(folder)): path.stat().st_mtime_ns for path in folder.rglob("*") if path.is_file()}


def test_a_run_of_the_tiny_profile_under_slurm_survives_scancel_and_oom_and_equals_the_local_one(cluster, tmp_path: Path):
    run, rule = one_run()
    local, slurm = tmp_path / "local", tmp_path / "slurm"
    by_hand = snakemake(str(local / run), "--cores", "2", "--config", "profile=tiny", f"results={local}")
    assert by_hand.returncode == 0, by_hand.stderr[-3000:]

    # 1. scancel the training job while it runs: with no retries left the workflow stops, and the
    #    job's output is gone rather than half-written
    first = subprocess.Popen([*SNAKEMAKE, str(slurm / run), *LOCAL, "--retries", "0", "--config", "profile=tiny",
                              f"results={slurm}"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        subprocess.run(["scancel", running_train_job(timeout=600)], check=True)
        cancelled, _ = first.communicate(timeout=300)
    finally:
        first.kill()
    assert first.returncode != 0, cancelled[-3000:]
    assert "has been submitted with SLURM jobid" in cancelled  # it did go through SLURM
    assert not (slurm / run).exists(), "a cancelled job left its output behind"
    datasets = files_under(slurm / "datasets")

    # 2. rerun, with a resources file that gives training 0.65 of the memory it needs (what it used
    #    in the local run, and the Snakemake wrapper around it): SLURM kills its first attempt for
    #    that, and the retry, which the rule gives twice the memory (Snakemake's attempt), finishes
    used_mb = read_benchmark(next((local / "benchmarks" / "train").rglob("*.tsv")))["max_rss"]
    resources = load_resources()
    resources["profiles"]["tiny"]["rules"]["train"]["mem_mb"] = int(0.65 * (used_mb + resources["margins"]["wrapper_mb"]))
    short = tmp_path / "resources.yaml"
    short.write_text(yaml.safe_dump(resources))
    rerun = snakemake(str(slurm / run), *LOCAL, "--retries", "1", "--config", "profile=tiny", f"results={slurm}", f"resources={short}")
    log = rerun.stdout + rerun.stderr
    assert rerun.returncode == 0, log[-4000:]
    assert job_table(rerun.stdout + rerun.stderr) == {rule: 1, "total": 1}, "the rerun redid more than the cancelled job"
    assert files_under(slurm / "datasets") == datasets, "the rerun touched the datasets the cancelled run had finished"
    slurm_logs = "".join(path.read_text(errors="replace") for path in (REPO / ".snakemake" / "slurm_logs" / f"rule_{rule}").rglob("*.log")
                         if path.stat().st_mtime > time.time() - 900)
    assert "Exceeded job memory limit" in slurm_logs, "SLURM's reason for killing the first attempt is not in its log"
    assert metrics_of(slurm, run) == metrics_of(local, run)
