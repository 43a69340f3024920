"""``python -m objnerf.bench_spread FILE.json FILE.json ...``: the median and spread of several
bench runs (each written by ``python -m objnerf.bench out=FILE.json``), as a Markdown table with
the performance targets beside the measures that have one. ``make bench-spread`` runs the bench three
times in a row and prints this table.

The bench's figures drift with the machine's load by tens of percent, so one run says little:
the median of three or more, with the smallest and largest, is what ``docs/performance.md``
quotes. Runs from different machines or datasets are refused, since their spread would be the
machines' difference, not the noise. A target is judged on the median, and only for full runs
(the default schedule's steps; ``quick=true`` runs are smoke checks).

Example (three runs whose ``paper_schedule_s`` were 130, 125 and 134 s)::

    | measure | median | min | max | target | met |
    |---|---|---|---|---|---|
    | paper_schedule_s | 130.0 | 125.0 | 134.0 | <= 120 | no |
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Measure:
    label: str
    path: tuple[str, ...]  # keys into the bench's JSON
    digits: int  # decimals shown (0: thousands separated)
    at_least: float | None = None  # the target: the median must be >= this ...
    at_most: float | None = None  # ... or <= this
    suffix: str = ""
    scale: float = 1.0  # shown as value x scale (fractions as percent)
    null_means: str = "not measured"  # what a null from the bench says


# the bench's headline measures, in the order docs/performance.md lists them, with their targets
MEASURES = (
    Measure("train_samples_per_s, default", ("train_samples_per_s", "default"), 0, at_least=1.5e6),
    Measure("train_samples_per_s, reference", ("train_samples_per_s", "reference"), 0),
    Measure("ratio (same run)", ("ratios", "train_samples_per_s"), 1, at_least=15.0, suffix="x"),
    Measure("samples a step, steady state", ("steady_state_samples_per_step",), 0),
    Measure("encoding_points_per_s, default", ("encoding_points_per_s", "default"), 0),
    Measure("encoding ratio (same run)", ("ratios", "encoding_points_per_s"), 1, suffix="x"),
    Measure("adam_step_s, reachable rows (the default)", ("adam_step_s", "default"), 4),
    Measure("adam_step_s, every entry", ("adam_step_s", "every_entry"), 4),
    Measure("grid_update_s (one refresh, not in the step)", ("grid_update_s", "default"), 3),
    Measure("time_to_quality_s", ("time_to_quality_s",), 1, at_most=10.0, null_means="not reached"),
    Measure("paper_schedule_s", ("paper_schedule_s",), 1, at_most=120.0),
    Measure("default_batch_schedule_s", ("default_batch_schedule_s",), 1),
    Measure("mean samples a step over the schedule", ("paper_schedule", "mean_samples_per_step"), 0),
    Measure("peak_rss_mb", ("peak_rss_mb",), 0, at_most=2000.0),
    Measure("surface_metrics_s, default", ("surface_metrics_s", "default"), 2),
    Measure("surface_metrics_s, reference", ("surface_metrics_s", "reference"), 2),
    Measure("mesh_extraction_s", ("mesh_extraction_s",), 2),
    Measure("final test IoU (%)", ("final_metrics", "iou"), 2, scale=100.0),
    Measure("final test depth MAE (cm)", ("final_metrics", "depth_mae_cm"), 3),
)


class SpreadError(ValueError):
    """The runs cannot be summarised together (unreadable, or from different set-ups)."""


def value_at(result: dict, path: tuple[str, ...]):
    """The value at ``path`` (None where the bench wrote null or the key is absent)."""
    for key in path:
        if not isinstance(result, dict) or key not in result:
            return None
        result = result[key]
    return result


def spread(values: list[float | None]) -> tuple[float, float, float] | None:
    """(median, min, max) of the runs' values; None where any run has none (a time to quality
    not reached within the bench's budget, a measure an older bench did not write).

    >>> spread([130.0, 125.0, 134.0])
    (130.0, 125.0, 134.0)
    """
    if not values or any(v is None for v in values):
        return None
    return statistics.median(values), min(values), max(values)


def load_runs(paths: list[Path]) -> list[dict]:
    """The bench results in ``paths``, checked to come from one machine and one dataset."""
    if not paths:
        raise SpreadError("give at least one bench result (python -m objnerf.bench out=FILE.json)")
    runs = []
    for path in paths:
        try:
            runs.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as error:
            raise SpreadError(f"{path}: not a bench result ({error})") from None
        if "machine" not in runs[-1] or "paper_schedule_s" not in runs[-1]:
            raise SpreadError(f"{path}: not a bench result (no machine or paper_schedule_s)")
    for key in ("machine", "dataset"):
        seen = {run.get(key) for run in runs}
        if len(seen) > 1:
            raise SpreadError(f"the runs differ in their {key}: {sorted(map(str, seen))}; summarise each set-up on its own")
    return runs


def full_schedule_steps() -> int:
    """The default schedule's steps (``objnerf/conf/train/default.yaml``): runs with fewer were quick."""
    from objnerf.cli import compose

    return int(compose("train", ["data=unused", "object=unused", "out_dir=unused"]).train.steps)


def shown(value: float, measure: Measure) -> str:
    value *= measure.scale
    return (f"{value:,.0f}" if measure.digits == 0 else f"{value:.{measure.digits}f}") + measure.suffix


def table(runs: list[dict], full_steps: int) -> str:
    """The Markdown table of every measure's median, min and max, with the targets judged."""
    judged = all(value_at(run, ("paper_schedule", "steps")) == full_steps for run in runs)
    rows = ["| measure | median | min | max | target | met |", "|---|---|---|---|---|---|"]
    for measure in MEASURES:
        result = spread([value_at(run, measure.path) for run in runs])
        target = (f">= {shown(measure.at_least, measure)}" if measure.at_least is not None
                  else f"<= {shown(measure.at_most, measure)}" if measure.at_most is not None else "")
        if result is None:
            missing = sum(value_at(run, measure.path) is None for run in runs)
            met = "no" if target and judged else ""
            rows.append(f"| {measure.label} | null in {missing} of {len(runs)} runs ({measure.null_means}) | | | {target} | {met} |")
            continue
        median, low, high = result
        met = ""
        if target and judged:
            ok = median >= measure.at_least if measure.at_least is not None else median <= measure.at_most
            met = "yes" if ok else "no"
        rows.append(f"| {measure.label} | {shown(median, measure)} | {shown(low, measure)} | {shown(high, measure)} | {target} | {met} |")
    steps = value_at(runs[0], ("paper_schedule", "steps"))
    notes = [f"{len(runs)} runs, the paper schedule at {steps} steps"
             + ("" if judged else f" (quick runs: targets judged only at {full_steps})"),
             f"dataset: {runs[0].get('dataset')}", f"machine: {runs[0]['machine']}"]
    return "\n".join(rows) + "\n\n" + "\n".join(notes)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m objnerf.bench_spread", description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", type=Path, help="bench results (python -m objnerf.bench out=FILE.json)")
    args = parser.parse_args(argv)
    try:
        runs = load_runs(args.results)
    except SpreadError as error:
        sys.exit(f"bench_spread: {error}")
    print(table(runs, full_schedule_steps()))


if __name__ == "__main__":
    main()
