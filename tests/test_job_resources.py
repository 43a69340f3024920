"""The cluster resources of each profile's jobs (objnerf/conf/resources.yaml), made from benchmark
files by objnerf.job_resources: the formulas against a hand computation, the lookup, and the
committed file against the rules and profiles it must cover."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from objnerf import job_resources as jr
from objnerf import workflow as study

HEADER = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"
MARGINS = {"mem": 1.5, "wrapper_mb": 250, "runtime": 3, "min_mem_mb": 1000, "min_runtime": 5}


def write_benchmark(path: Path, seconds: float, max_rss: float, cpu_time: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(HEADER + f"{seconds}\t0:00:00\t{max_rss}\t0\t0\t0\t0\t0\t0\t{cpu_time}\n")


def test_the_worked_example_of_the_module(tmp_path: Path):
    # three training jobs: 610, 702, 655 MB and 31, 40, 35 s; one render at 1.7 CPUs busy
    for name, seconds, rss in (("a", 31, 610), ("b", 40, 702), ("c", 35, 655)):
        write_benchmark(tmp_path / "train" / "scene" / f"{name}.tsv", seconds, rss, seconds * 0.9)
    write_benchmark(tmp_path / "render" / "scene.tsv", 400.0, 900.0, 680.0)
    write_benchmark(tmp_path / "report.tsv", 10.0, 200.0, 9.0)
    write_benchmark(tmp_path / "user" / "mine" / "ingest.tsv", 5000.0, 90000.0, 10.0)  # never counted
    rules = jr.measure(tmp_path, MARGINS)
    assert set(rules) == {"train", "render", "report"}
    train = rules["train"]
    # 702 * 1.5 + 250 = 1303 -> 1400; 40 * 3 / 60 = 2 min -> the 5-minute floor; 0.9 CPUs -> 1
    assert (train["mem_mb"], train["runtime"], train["cpus_per_task"]) == (1400, 5, 1)
    assert train["measured"] == {"jobs": 3, "max_rss_mb": 702.0, "max_s": 40.0, "median_s": 35.0, "max_cpus_busy": 0.9}
    render = rules["render"]
    # 900 * 1.5 + 250 = 1600; 400 * 3 / 60 = 20 min; 680 / 400 = 1.7 CPUs -> 2
    assert (render["mem_mb"], render["runtime"], render["cpus_per_task"]) == (1600, 20, 2)
    assert rules["report"]["mem_mb"] == 1000  # the floor


def test_a_file_that_is_not_a_benchmark_is_refused(tmp_path: Path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "x.tsv").write_text("a\tb\n1\t2\n")
    with pytest.raises(ValueError, match="not a Snakemake benchmark file"):
        jr.measure(tmp_path, MARGINS)
    with pytest.raises(ValueError, match="no benchmark files"):
        jr.measure(tmp_path / "nothing", MARGINS)


def test_lookup_follows_bounded_by_and_sizes_unknown_profiles_and_user_rules_as_paper():
    entry = {"mem_mb": 1, "runtime": 2, "cpus_per_task": 3, "measured": {}}
    table = {"profiles": {"paper": {"rules": {"train": entry, "masks": dict(entry, mem_mb=7)}},
                          "small": {"rules": {"train": dict(entry, mem_mb=9)}},
                          "study": {"bounded_by": "paper"},
                          "loop": {"bounded_by": "other"}, "other": {"bounded_by": "loop"}}}
    assert jr.job_resources("study", "train", table) == jr.JobResources(1, 2, 3)
    assert jr.job_resources("small", "train", table).mem_mb == 9
    assert jr.job_resources("my/profile.yaml", "train", table).mem_mb == 1
    assert jr.job_resources("small", "ingest_user_scene", table).mem_mb == 7  # a user's capture: as paper's masks
    with pytest.raises(ValueError, match="cycle"):
        jr.job_resources("loop", "train", table)
    with pytest.raises(ValueError, match="no measured resources for rule 'render'"):
        jr.job_resources("small", "render", table)


def test_the_committed_file_covers_every_rule_of_every_profile_with_its_measurements():
    table = jr.load()
    for profile in study.profiles():
        for rule in (*jr.RULES, *jr.USER_RULES):
            resources = jr.job_resources(profile, rule, table)
            assert resources.mem_mb >= table["margins"]["min_mem_mb"] and resources.runtime >= 1 and resources.cpus_per_task >= 1
    for name, entry in table["profiles"].items():
        if "bounded_by" in entry:
            assert entry.get("why"), f"{name}: a bounded_by entry says why it bounds"
            continue
        for rule, row in entry["rules"].items():
            seen = row["measured"]
            assert row["mem_mb"] >= seen["max_rss_mb"] * table["margins"]["mem"] + table["margins"]["wrapper_mb"] - 1, (name, rule)
            assert row["runtime"] * 60 >= seen["max_s"] * table["margins"]["runtime"] - 60, (name, rule)


def test_regenerate_rewrites_one_profile_and_keeps_the_others(tmp_path: Path):
    results = tmp_path / "results"
    for rule in jr.RULES:
        path = results / "benchmarks" / (f"{rule}.tsv" if rule in ("aggregate", "report") else f"{rule}/scene.tsv")
        write_benchmark(path, 60.0, 2000.0, 50.0)
    out = tmp_path / "resources.yaml"
    out.write_text(yaml.safe_dump({"margins": MARGINS, "profiles": {"kept": {"bounded_by": "x", "why": "kept as it is"}}}))
    done = subprocess.run([sys.executable, "-m", "objnerf.job_resources", f"results={results}", "profile=mine", f"out={out}"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    table = yaml.safe_load(out.read_text())
    assert table["profiles"]["kept"] == {"bounded_by": "x", "why": "kept as it is"}
    assert table["profiles"]["mine"]["rules"]["train"]["mem_mb"] == 3300 and "measured_on" in table["profiles"]["mine"]
    (results / "benchmarks" / "report.tsv").unlink()
    partial = subprocess.run([sys.executable, "-m", "objnerf.job_resources", f"results={results}", "profile=mine", f"out={out}"],
                             capture_output=True, text=True)
    assert partial.returncode == 2 and "no jobs of report" in partial.stderr
    taken = subprocess.run([sys.executable, "-m", "objnerf.job_resources", f"results={results}", "profile=big", f"out={out}",
                            "missing_from=mine"], capture_output=True, text=True)
    assert taken.returncode == 0, taken.stderr
    report = yaml.safe_load(out.read_text())["profiles"]["big"]["rules"]["report"]
    assert report["taken_from"] == "mine" and report["mem_mb"] == 3300
