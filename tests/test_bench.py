"""``python -m objnerf.bench`` and what it says of the machine."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from objnerf import provenance
from tests.conftest import run_stage


@pytest.mark.slow
def test_the_bench_runs_and_writes_the_contract_json(tmp_path: Path, monkeypatch):
    """The bench as a user runs it (quick: no time-to-quality). What it measures is not checked
    here: speed belongs in the bench's output, not in a test."""
    monkeypatch.setenv("OBJNERF_BENCH_DATA", str(tmp_path / "data"))
    out = tmp_path / "bench.json"
    result = run_stage("objnerf.bench", f"out={out}", "quick=true")
    assert result.returncode == 0, result.stderr[-3000:]
    bench = json.loads(out.read_text())
    for key in ("encoding_points_per_s", "train_samples_per_s", "train_rays_per_s", "grid_update_s", "surface_metrics_s"):
        assert set(bench[key]) == {"default", "reference"} and all(v > 0 for v in bench[key].values()), key
    if bench["mesh_faces"]:  # the two distances score the 40-step field's mesh alike
        assert bench["surface_chamfer_cm"]["default"] == pytest.approx(bench["surface_chamfer_cm"]["reference"], rel=1e-6)
    assert set(bench["adam_step_s"]) == {"default", "every_entry"} and all(v > 0 for v in bench["adam_step_s"].values())
    assert bench["time_to_quality_s"] is None and "cores" in bench["machine"]
    assert provenance.cpu_identity() in bench["machine"]
    assert "| train_samples_per_s |" in result.stdout
    for when in ("start", "end"):  # the ceilings beside the figures, from the same run
        ceiling = bench["ceilings"][when]
        assert ceiling["vector_bits"] in (256, 512) and ceiling["fma_gmacs_all_threads"] >= ceiling["fma_gmacs_one_thread"] > 0
        assert ceiling["copy_gb_per_s"] > 0 and 0.5 < ceiling["implied_clock_ghz"] < 6.0
    assert bench["mlp"]["gmacs"] > 0 and 0 < bench["ratios"]["mlp_share_of_fma_peak"] < 1.5
    _check_the_spread_of_bench_runs(bench, tmp_path)


def test_the_fma_probe_agrees_with_a_closed_form():
    """The probe's rate against the closed form of a core: at two vector FMAs a cycle (two FMA
    pipes, as every AVX2 core of the last decade has) it implies a clock between 0.5 and 6 GHz.
    A probe that timed stores, or miscounted its chains, falls outside."""
    from objnerf import kernels

    lanes, one, every = kernels.extension().fma_peak(1, 20_000_000)
    assert lanes in (8.0, 16.0)
    assert 0.5e9 < one / 2 < 6e9 and 0.5e9 < every / 2 < 6e9


def test_the_gpu_bench_says_so_where_there_is_no_gpu():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU: make bench-gpu measures it instead of refusing")
    result = run_stage("objnerf.bench_gpu")
    assert result.returncode == 0 and result.stdout.strip().count("\n") == 0 and "no CUDA device" in result.stdout


SAPPHIRE_RAPIDS_CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8480+
stepping\t: 8
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw amx_bf16 amx_tile amx_int8

processor\t: 1
model name\t: another
"""


def test_the_bench_names_the_cpu_by_generation_and_the_kernels_vector_features():
    """"AMD EPYC" alone names Zen 2 and Zen 3 alike (both ran the bench), so the bench's
    ``machine`` gives family, model and stepping, and which vector paths the kernels can take."""
    assert provenance.describe_cpu(SAPPHIRE_RAPIDS_CPUINFO) == (
        "Intel(R) Xeon(R) Platinum 8480+ (family 6 model 143 stepping 8; avx2 fma avx512f amx_bf16)")
    zen2 = SAPPHIRE_RAPIDS_CPUINFO.replace("flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw amx_bf16 amx_tile amx_int8",
                                           "flags\t\t: fpu avx avx2 fma").replace("cpu family\t: 6", "cpu family\t: 23")
    assert provenance.describe_cpu(zen2).endswith("(family 23 model 143 stepping 8; avx2 fma, no avx512f amx_bf16)")
    assert provenance.describe_cpu("flags: sse2\n") == "(no avx2 fma avx512f amx_bf16)"
    assert provenance.describe_cpu("") == ""
    here = Path("/proc/cpuinfo").read_text()
    flags = set(next(line for line in here.splitlines() if line.startswith("flags")).split(":", 1)[1].split())
    assert ("no avx512f" in provenance.cpu_identity()) == ("avx512f" not in flags)
    assert "family" in provenance.cpu_identity()


def _check_the_spread_of_bench_runs(bench: dict, tmp_path: Path) -> None:
    """``python -m objnerf.bench_spread`` on this real result and two copies of it with other
    schedules: the medians, minima and maxima, the targets judged on full runs only, and runs
    from another machine refused."""
    from objnerf import bench_spread

    seconds = bench["paper_schedule_s"]
    runs = [bench, {**bench, "paper_schedule_s": 3 * seconds}, {**bench, "paper_schedule_s": 2 * seconds}]
    paths = [tmp_path / f"run{i}.json" for i in range(3)]
    for path, run in zip(paths, runs):
        path.write_text(json.dumps(run))
    result = run_stage("objnerf.bench_spread", *map(str, paths))
    assert result.returncode == 0, result.stderr
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in result.stdout.splitlines() if line.startswith("| ")}
    assert rows["paper_schedule_s"] == [f"{2 * seconds:.1f}", f"{seconds:.1f}", f"{3 * seconds:.1f}", "<= 120.0", ""]
    assert rows["peak_rss_mb"][:3] == [f"{bench['peak_rss_mb']:,.0f}"] * 3
    assert rows["time_to_quality_s"][0] == "null in 3 of 3 runs (not reached)"
    assert bench["machine"] in result.stdout

    full = [{**run, "paper_schedule": {**run["paper_schedule"], "steps": 2000}, "paper_schedule_s": s}
            for run, s in zip(runs, (100.0, 130.0, 110.0))]
    judged = {line.split("|")[1].strip(): line.split("|")[-2].strip() for line in bench_spread.table(full, 2000).splitlines()
              if line.startswith("| ")}
    assert judged["paper_schedule_s"] == "yes" and judged["time_to_quality_s"] == "no"  # median 110 s; never reached
    assert judged["peak_rss_mb"] == ("yes" if bench["peak_rss_mb"] <= 2000 else "no")
    assert judged["train_samples_per_s, reference"] == ""  # no target
    paths[1].write_text(json.dumps({**bench, "machine": "another machine"}))
    refused = run_stage("objnerf.bench_spread", *map(str, paths))
    assert refused.returncode != 0 and "differ in their machine" in refused.stderr
