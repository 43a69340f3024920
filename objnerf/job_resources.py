"""What each job asks a cluster for, per profile and rule: measured, not guessed.

``objnerf/conf/resources.yaml`` holds, for each profile (``objnerf/conf/profile``) and each rule
of the workflow, the memory, runtime and CPUs that the rule's jobs are given (Snakemake's
``mem_mb``, ``runtime`` in minutes, ``cpus_per_task``; the rules read them through
:func:`job_resources`), and beside them the numbers they came from: the ``benchmark:`` files of a
finished run of that profile (``results/benchmarks/``, one TSV per job, Snakemake's ``max_rss``
in MB, ``s`` and ``cpu_time`` in seconds)::

    mem_mb        = ceil_100(max over jobs of max_rss * margins.mem + margins.wrapper_mb)  (at least margins.min_mem_mb)
    runtime       = ceil(max over jobs of s * margins.runtime / 60)            (at least margins.min_runtime)
    cpus_per_task = ceil(max over jobs of cpu_time / s - 0.25)                 (at least 1)

``wrapper_mb`` is the Snakemake process that runs each job inside its SLURM allocation, which the
benchmark does not see (about 190 MB beside a tiny training job on the local cluster). For
example, three jobs with ``max_rss`` 610, 702, 655 MB and ``s`` 31, 40, 35 give, with the margins
1.5, 250 MB and 3, ``mem_mb = 1400`` (702 * 1.5 + 250 = 1303) and ``runtime = 2``, raised to the
floor of 5.
A job that still runs out of memory is retried with ``attempt`` times its ``mem_mb``.
The training rule's figures are a run's: a job that trained its first run and K more
(``FIRST_RUN+K.tsv``, :mod:`objnerf.train.batch`) counts as K + 1 runs of its mean time, and the
workflow asks a job of K + 1 runs for K + 1 times a run's runtime. The margin covers the spread
of a batch's runs about their mean (each run's own time is its ``metrics.json``'s ``phase_seconds``).

A profile not measured names the measured one whose jobs bound its own (``bounded_by``: the
same rules at equal or larger images and schedules). Regenerate a profile's entry with::

    python -m objnerf.job_resources results=RESULTS profile=NAME
"""

from __future__ import annotations

import csv
import datetime
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import yaml

from objnerf.cli import CONF_DIR

RESOURCES_FILE = CONF_DIR / "resources.yaml"
RULES = ("render", "poses", "masks", "train", "aggregate", "report")
# a user's capture has sizes no profile knows: its rules are sized as the paper profile's (see the file)
USER_RULES = {"ingest_user_scene": "masks", "train_user_object": "train", "report_user_scene": "report"}
HEADER = """\
# What each job of each profile asks a cluster for (Snakemake's mem_mb, runtime in minutes,
# cpus_per_task), with the measurements they came from: the benchmark: files of a finished run of
# the profile. Made by `python -m objnerf.job_resources results=RESULTS profile=NAME`, which
# rewrites that profile's entry only (objnerf/job_resources.py has the formulas). A job that runs
# out of memory is retried with `attempt` times its mem_mb. A profile without measurements names
# the measured profile whose jobs bound its own (bounded_by). A user's capture (target user_scene)
# is sized as the paper profile: ingest as masks, train_user_object as train, report as report.
"""


@dataclass(frozen=True)
class JobResources:
    mem_mb: int
    runtime: int  # minutes
    cpus_per_task: int


def load(path: Path = RESOURCES_FILE) -> dict:
    return yaml.safe_load(path.read_text())


def job_resources(profile: str, rule: str, table: dict | None = None) -> JobResources:
    """The resources of ``rule``'s jobs in ``profile``: its measured entry, or that of the profile
    it is bounded by; a profile the file does not name (a user's profile YAML) is sized as ``paper``."""
    table = load() if table is None else table
    profiles = table["profiles"]
    if rule in USER_RULES:
        profile, rule = "paper", USER_RULES[rule]
    name = profile if profile in profiles else "paper"
    for _ in range(len(profiles)):
        entry = profiles[name]
        if "bounded_by" not in entry:
            break
        name = entry["bounded_by"]
    else:
        raise ValueError(f"{RESOURCES_FILE}: the bounded_by entries of {profile!r} form a cycle")
    if rule not in entry["rules"]:
        raise ValueError(f"{RESOURCES_FILE}: profile {name!r} has no measured resources for rule {rule!r}")
    measured = entry["rules"][rule]
    return JobResources(int(measured["mem_mb"]), int(measured["runtime"]), int(measured["cpus_per_task"]))


def rule_of(benchmark: Path, benchmarks: Path) -> str:
    """The rule whose job wrote ``benchmark``: the first folder under ``benchmarks/`` (render, poses,
    masks, train), or the file's name for the one-job rules (aggregate.tsv, report.tsv)."""
    parts = benchmark.relative_to(benchmarks).parts
    return parts[0] if len(parts) > 1 else benchmark.stem


def runs_in_benchmark(path: Path) -> int:
    """How many runs a training job's benchmark file timed (its name: :attr:`objnerf.workflow.TrainBatch.name`).

    >>> runs_in_benchmark(Path("cup_v10_d0_x0_s0_ours+3.tsv")), runs_in_benchmark(Path("cup_v10_d0_x0_s0_ours.tsv"))
    (4, 1)
    """
    match = re.search(r"_(?:paper|ours)\+(\d+)$", path.stem)
    return 1 + int(match[1]) if match else 1


def read_benchmark(path: Path) -> dict[str, float]:
    """The last row of a Snakemake benchmark TSV (a job repeated with ``repeat()`` has several)."""
    with path.open() as handle:
        rows = list(csv.DictReader(handle, delimiter="\t"))
    if not rows:
        raise ValueError(f"{path}: an empty benchmark file")
    row = rows[-1]
    try:
        return {"s": float(row["s"]), "max_rss": float(row["max_rss"]), "cpu_time": float(row["cpu_time"])}
    except (KeyError, ValueError) as err:
        raise ValueError(f"{path}: not a Snakemake benchmark file ({err})") from None


def measure(benchmarks: Path, margins: dict) -> dict[str, dict]:
    """Each rule's resources from the benchmark files under ``benchmarks`` (the formulas above)."""
    jobs: dict[str, list[dict[str, float]]] = {}
    for path in sorted(benchmarks.rglob("*.tsv")):
        if path.relative_to(benchmarks).parts[0] == "user":
            continue  # a user's capture: its sizes say nothing about a profile's
        rule, job = rule_of(path, benchmarks), read_benchmark(path)
        runs = runs_in_benchmark(path) if rule == "train" else 1  # a job of several runs: a run's share of its time
        jobs.setdefault(rule, []).append({**job, "s": job["s"] / runs, "cpu_time": job["cpu_time"] / runs})
    if not jobs:
        raise ValueError(f"{benchmarks}: no benchmark files (run the profile first: snakemake --config profile=NAME results=...)")
    rules = {}
    for rule, runs in sorted(jobs.items()):
        max_rss = max(run["max_rss"] for run in runs)
        seconds = max(run["s"] for run in runs)
        cpus = max(run["cpu_time"] / run["s"] for run in runs if run["s"] > 0)
        rules[rule] = {
            "mem_mb": max(int(margins["min_mem_mb"]), 100 * math.ceil((max_rss * margins["mem"] + margins["wrapper_mb"]) / 100)),
            "runtime": max(int(margins["min_runtime"]), math.ceil(seconds * margins["runtime"] / 60)),
            "cpus_per_task": max(1, math.ceil(cpus - 0.25)),
            "measured": {"jobs": len(runs), "max_rss_mb": round(max_rss, 1), "max_s": round(seconds, 1),
                         "median_s": round(sorted(run["s"] for run in runs)[len(runs) // 2], 1),
                         "max_cpus_busy": round(cpus, 2)},
        }
    return rules


def regenerate(results: Path, profile: str, path: Path = RESOURCES_FILE, missing_from: str | None = None) -> dict:
    """Rewrite ``profile``'s entry of the resources file from ``results/benchmarks``; the other
    profiles' entries are kept as they are. Rules with no jobs there (a partial run: the report of
    a profile too big to run whole) are copied from ``missing_from``'s entry, marked ``taken_from``."""
    from objnerf.provenance import cpu_model  # imports torch: only here, not in every Snakefile parse

    table = load(path)
    rules = measure(results / "benchmarks", table["margins"])
    missing = [rule for rule in RULES if rule not in rules]
    if missing and missing_from is None:
        raise ValueError(f"{results}/benchmarks has no jobs of {', '.join(missing)}: run the whole profile (reproduce_all), "
                         "or name a measured profile to take them from (missing_from=NAME)")
    for rule in missing:
        source = table["profiles"].get(missing_from, {}).get("rules", {})
        if rule not in source:
            raise ValueError(f"profile {missing_from!r} has no measured resources for rule {rule!r} to take")
        rules[rule] = {**source[rule], "taken_from": missing_from}
    table["profiles"][profile] = {
        "measured_on": cpu_model(), "date": datetime.date.today().isoformat(), "rules": rules,
    }
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(HEADER + yaml.safe_dump(table, sort_keys=False, width=110))
    tmp.replace(path)
    return table["profiles"][profile]


def main(argv: list[str] | None = None) -> int:
    args = dict(arg.split("=", 1) for arg in (sys.argv[1:] if argv is None else argv) if "=" in arg)
    unknown = set(args) - {"results", "profile", "out", "missing_from"}
    if unknown or "profile" not in args:
        print("usage: python -m objnerf.job_resources results=RESULTS profile=NAME [missing_from=PROFILE] "
              "[out=objnerf/conf/resources.yaml]", file=sys.stderr)
        return 2
    try:
        entry = regenerate(Path(args.get("results", "results")), args["profile"], Path(args.get("out", RESOURCES_FILE)),
                           args.get("missing_from"))
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{args['profile']}: measured on {entry['measured_on']}, {entry['date']}")
    for rule, row in entry["rules"].items():
        seen = row["measured"]
        source = f", taken from {row['taken_from']}" if "taken_from" in row else ""
        print(f"  {rule:9s} mem_mb {row['mem_mb']:6d}  runtime {row['runtime']:4d} min  cpus {row['cpus_per_task']}"
              f"   (from {seen['jobs']} jobs: max_rss {seen['max_rss_mb']} MB, max {seen['max_s']} s, {seen['max_cpus_busy']} CPUs busy{source})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
