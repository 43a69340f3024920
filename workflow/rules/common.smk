# Loads and validates the workflow config: which profile (conf/profile/NAME.yaml) to run, and
# from it (objnerf.workflow) every dataset and training run. No axis is written here.
import sys
from pathlib import Path

from snakemake.utils import validate

from objnerf import workflow as study

PYTHON = sys.executable
validate(config, "../schemas/config.schema.yaml")  # unknown keys fail here, with defaults filled in
PROFILE, EXPERIMENTS = study.load_profile(config["profile"])
RESULTS = Path(config["results"])
RUNS = study.all_runs(EXPERIMENTS)
study.check_stage_configs(PROFILE, EXPERIMENTS)  # each stage's config composed now: a typo fails before any job


def run_dirs(experiment=None):
    return sorted({str(RESULTS / run.run_dir) for run in RUNS if experiment in (None, run.experiment)})


def quoted(args):
    return " ".join(f"'{arg}'" for arg in args)


wildcard_constraints:
    scene=r"[A-Za-z0-9.\-]+",
    poses=r"[A-Za-z0-9.\-]+",
    masks=r"[A-Za-z0-9.\-]+",
    split=r"train|test",
