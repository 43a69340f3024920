"""``python -m objnerf.train.batch``: several training runs in one process, one after another.

    python -m objnerf.train.batch "data=E object=cup out_dir=R1 seed=0" \\
        "data=E object=cup out_dir=R2 train.depth=true"

Each argument is one run's overrides, exactly as ``python -m objnerf.train`` takes them, written as
one shell line (split with :func:`shlex.split`). The workflow trains the runs of a dataset and
split this way, ``train_batch`` at a time (``--config train_batch=N``): a process's start, the
imports that are most of a short job's time outside training, is paid once a batch instead of
once a run. Each run writes what ``python -m objnerf.train`` with the same overrides writes, bit
for bit; in its ``metrics.json`` ``phase_seconds.startup`` is the process's start for the first
run and the config's composition for the others.

Every run's config is composed and checked before the first run trains. Each run's final
checkpoint stays beside its folder until every run of the batch is written: a batch stopped part
way and run again (Snakemake removes all of a failed job's outputs) trains only what was left and
evaluates the rest again from its checkpoint. Bad input stops the batch with one line naming the
run and exit status 2, as the stage does.
"""

from __future__ import annotations

import gc
import shlex
import sys
import time
from pathlib import Path

import torch
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from objnerf import provenance
from objnerf.cli import collection_after_imports, compose, fail
from objnerf.errors import ObjnerfError
from objnerf.train.stage import check_config, checkpoint_path, summary, train_and_evaluate

USAGE = 'usage: python -m objnerf.train.batch "RUN OVERRIDES" ["RUN OVERRIDES" ...] (one shell line of train overrides a run)'


def naming_the_run(err: ObjnerfError, which: str) -> ObjnerfError:
    """The same error, its line ending with the run it came from."""
    return type(err)(err.where, f"{err.what} ({which})")


def compose_runs(runs: list[list[str]]) -> tuple[list[DictConfig], list[float]]:
    """Every run's config and the seconds its composition took, all checked before the first run
    trains: a typo in the last run stops the batch before any training."""
    configs, seconds = [], []
    for index, overrides in enumerate(runs):
        which = f"run {index + 1} of {len(runs)}"
        clock = time.perf_counter()
        try:
            cfg = compose("train", overrides)
            missing = sorted(OmegaConf.missing_keys(cfg))
        except (HydraException, OmegaConfBaseException) as err:  # an unknown key, a bad value
            raise ObjnerfError("overrides", f"{' '.join(str(err).split())} ({which}: {shlex.join(overrides)})") from None
        if missing:
            raise ObjnerfError(missing[0], f"must be given ({which}: {shlex.join(overrides)})")
        try:
            check_config(cfg)
        except ObjnerfError as err:
            raise naming_the_run(err, f"{which}: out_dir={cfg.out_dir}") from None
        configs.append(cfg)
        seconds.append(time.perf_counter() - clock)
    return configs, seconds


def run_batch(runs: list[list[str]]) -> list[Path]:
    """Train and evaluate each run's overrides in turn; its folder is written before the next
    starts. The checkpoints are removed once the last folder is written."""
    configs, composed = compose_runs(runs)
    # a run's phase_seconds.startup: its composition; the first's, the process's start up to its training
    age = provenance.process_age_seconds()
    startups = [None if age is None else age - sum(composed[1:]), *composed[1:]]
    threads = torch.get_num_threads()  # what train.threads=0 means for each run, whatever the last one set
    written = []
    for index, cfg in enumerate(configs):
        which = f"run {index + 1} of {len(runs)}"
        print(f"{which}: {cfg.out_dir}", file=sys.stderr)
        torch.set_num_threads(threads)
        try:
            # the last run's checkpoint would be removed at once: it is not kept
            out_dir = train_and_evaluate(cfg, startups[index], keep_checkpoint=index < len(runs) - 1)
        except ObjnerfError as err:
            raise naming_the_run(err, f"{which}: out_dir={cfg.out_dir}") from None
        written.append(out_dir)
        print(summary(out_dir))
        gc.collect()  # the last run's field and optimisers, before the next one's are made
    for out_dir in written:
        checkpoint_path(out_dir).unlink(missing_ok=True)
    return written


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if not args or any(arg in ("-h", "--help") for arg in args):
        print(USAGE, file=sys.stderr)
        sys.exit(0 if args else 2)
    try:
        runs = [shlex.split(arg) for arg in args]
    except ValueError as err:  # an unclosed quote
        fail(f"overrides: {err}")
    with collection_after_imports():
        try:
            run_batch(runs)
        except ObjnerfError as err:
            fail(str(err))

