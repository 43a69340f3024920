# Loads and validates the workflow config: which profile (objnerf/conf/profile/NAME.yaml) to run, and
# from it (objnerf.workflow) every dataset and training run. No axis is written here.
import shlex
import sys
from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.utils import validate

from objnerf import workflow as study
from objnerf.job_resources import job_resources, load as load_resources
from objnerf.dataset import load_dataset

PYTHON = sys.executable
validate(config, "../schemas/config.schema.yaml")  # unknown keys fail here, with defaults filled in
PROFILE, EXPERIMENTS = study.load_profile(config["profile"])
RESULTS = Path(config["results"])
RUNS = study.all_runs(EXPERIMENTS)
TRAIN_BATCH = config["train_batch"]  # runs a training job trains (objnerf.train.batch); 1: the rule train, a job a run
RESOURCES = load_resources(Path(workflow.basedir) / config["resources"])  # relative to the repository
if workflow.is_main_process:  # not again in each job's own Snakemake on a cluster node
    study.check_stage_configs(PROFILE, EXPERIMENTS)  # each stage's config composed now: a typo fails before any job


def measured(rule_name, runs=1):
    """The cluster resources of the rule's jobs in this profile, from its measured benchmark files
    (objnerf/conf/resources.yaml): mem_mb grows with each retry (attempt 2 asks twice as much); a
    training job of several runs asks for their runtimes' sum (memory and CPUs stay a run's: its
    runs train one after another)."""
    job = job_resources(config["profile"], rule_name, RESOURCES)
    return {"mem_mb": lambda wildcards, attempt: job.mem_mb * attempt, "runtime": job.runtime * runs,
            "cpus_per_task": job.cpus_per_task}


def measured_threads(rule_name):
    """The threads the rule's jobs were measured with (their cpus_per_task); capped to --cores locally."""
    return job_resources(config["profile"], rule_name, RESOURCES).cpus_per_task


def run_dirs(experiment=None):
    return sorted({str(RESULTS / run.run_dir) for run in RUNS if experiment in (None, run.experiment)})


def user_scene():
    """The user's capture (target user_scene), from --config scene=... format=... instances=..."""
    try:
        return study.user_scene(config)
    except ValueError as err:
        raise WorkflowError(str(err))


def ingested(name):
    """The user's scene once ingested (after the checkpoint): its objects and whether it has depth."""
    return load_dataset(checkpoints.ingest_user_scene.get(name=name).output[0], check_files=False)


def ingested_has_depth(name):
    return all(frame.depth_path is not None for frame in ingested(name).frames)


def user_object_runs(wildcards):
    return [RESULTS / "user" / wildcards.name / "runs" / obj.name for obj in ingested(wildcards.name).objects]


def quoted(args):
    return " ".join(f"'{arg}'" for arg in args)


def run_overrides(dataset, out_dir, split, run_name, threads):
    """One run's overrides for objnerf.train.batch, as one shell word."""
    return shlex.quote(shlex.join([f"data={dataset}", f"out_dir={out_dir}",
                                   *study.train_args(split, run_name, PROFILE, threads)]))


def batch_args(batch):
    """The arguments of objnerf.train.batch for a batch of runs (threads are known when the job
    starts: --cores caps them)."""
    def args(wildcards, threads):
        return " ".join(run_overrides(RESULTS / batch.dataset, RESULTS / run.run_dir, run.split, Path(run.run_dir).name, threads)
                        for run in batch.runs)
    return args


wildcard_constraints:
    scene=r"[A-Za-z0-9.\-]+",
    poses=r"[A-Za-z0-9.\-]+",
    masks=r"[A-Za-z0-9.\-]+",
    split=r"train|test",
