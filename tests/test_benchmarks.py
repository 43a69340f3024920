"""Each script in ``benchmarks/`` at tiny size, so that none drifts from the code it measures
(``benchmarks/README.md`` says which default each one backs)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, SMALL_TRAIN

BENCHMARKS = REPO / "benchmarks"
TINY_TRAIN = [*SMALL_TRAIN, "train.threads=1", "eval.previews=0", "eval.mesh.resolution=32", "eval.mesh.samples=2000"]


def run_script(name: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    result = subprocess.run([sys.executable, str(BENCHMARKS / name), *map(str, args)], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_every_benchmark_is_in_the_readme():
    readme = (BENCHMARKS / "README.md").read_text()
    scripts = sorted(p.name for p in BENCHMARKS.iterdir() if p.suffix in (".py", ".cpp"))
    assert scripts and all(f"`{name}" in readme for name in scripts), scripts


@pytest.mark.slow
def test_step_budget(cup_close: Path, tmp_path: Path):
    out = tmp_path / "budget.json"
    result = run_script("step_budget.py", cup_close, "cup", out, "10,30", *TINY_TRAIN)
    runs = json.loads(out.read_text())["runs"]
    assert [r["steps"] for r in runs] == [10, 30] and all(r["train_seconds"] > 0 and 0 <= r["iou"] <= 1 for r in runs)
    assert result.stdout.count(" steps: ") == 2


@pytest.mark.slow
def test_mesh_level_sweep(cup_close: Path, tmp_path: Path):
    out = tmp_path / "sweep.json"
    run_script("mesh_level_sweep.py", "cup", cup_close, out, "24,32", "train.steps=40", *TINY_TRAIN)
    rows = json.loads(out.read_text())
    assert {(r["resolution"], r["level_opacity"], r["outer_only"], r["max_faces"] is None) for r in rows} == {
        (r, l, o, m) for r in (24, 32) for l in (0.05, 0.2, 0.5, 0.8, 0.95) for o in (False, True) for m in (False, True)}
    assert all(r["faces"] >= 0 and "chamfer_cm" in r for r in rows)


@pytest.mark.slow
def test_opacity_probe(cup_close: Path):
    result = run_script("opacity_probe.py", cup_close, "cup", "0.06", "4", "train.steps=4", *TINY_TRAIN)
    rows = [line.split() for line in result.stdout.splitlines() if re.match(r"\s*\d+\s+\S+\s+\S+\s+[\d.]+ %$", line)]
    assert [int(r[0]) for r in rows] == [1, 2, 4]
    assert all(0 <= float(r[1]) <= 1 and 0 <= float(r[2]) <= 1 for r in rows)


@pytest.mark.slow
def test_study_pace(cup_close: Path):
    """One tiny-profile training job, as the workflow would run it on this dataset."""
    result = run_script("study_pace.py", cup_close, "tiny", "cup_v4_d1_x0_s0_paper", "1", "1")
    assert re.search(r"job 0: [\d.]+ s wall, [\d.]+ s training", result.stdout), result.stdout
    assert "1 jobs of 1 thread(s) side by side" in result.stdout


@pytest.mark.slow
def test_step_cost(cup_close: Path):
    """Two batch sizes after a few steps: a median line for each and the fit."""
    result = run_script("step_cost.py", cup_close, "1", "5", "64,128")
    sizes = [int(m) for m in re.findall(r"^rays\s+(\d+): +\d+ samples, +[\d.]+ ms a step \(median of 12\)$", result.stdout, re.MULTILINE)]
    assert sizes == [64, 128], result.stdout
    assert re.search(r"1 thread\(s\) after 5 steps: -?[\d.]+ ms a step \+ -?[\d.]+ us a sample \(least squares over 24 steps\)",
                     result.stdout), result.stdout


def test_fma_peak_builds_and_runs(tmp_path: Path):
    compiler = shutil.which("g++")
    if compiler is None:
        pytest.skip("no g++ on this machine to build benchmarks/fma_peak.cpp")
    binary = tmp_path / "fma_peak"
    subprocess.run([compiler, "-O3", "-march=native", "-fopenmp", str(BENCHMARKS / "fma_peak.cpp"), "-o", str(binary)],
                   check=True, capture_output=True, timeout=120)
    out = subprocess.run([str(binary)], capture_output=True, text=True, timeout=120, env=dict(os.environ, OMP_NUM_THREADS="2"))
    assert out.returncode == 0, out.stderr
    rates = [float(x) for x in re.findall(r"([\d.]+) G vector FMA/s", out.stdout)]
    assert len(rates) == 2 and all(rate > 0 for rate in rates), out.stdout
    clock = float(re.search(r"([\d.]+) GHz at 2 FMAs a cycle", out.stdout).group(1))
    assert 0.5 < clock < 6.0 and float(re.search(r"([\d.]+) GB/s", out.stdout).group(1)) > 0, out.stdout
