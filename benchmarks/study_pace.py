"""What a study's training job costs as the workflow runs it (README, "The paper profile").

``python benchmarks/study_pace.py DATASET PROFILE RUN [JOBS [THREADS]]``: starts JOBS copies (default
2) of the workflow's training run RUN of PROFILE (its overrides from ``python -m objnerf.workflow job-args``), a
process each, on DATASET side by side, THREADS threads each (default 1, what the workflow gives a training job;
``snakemake --cores 2`` runs two such jobs at a time), and prints each job's wall time (process
start, data loading, training, evaluation and mesh), its training seconds, where the rest went
(``metrics.json``'s ``phase_seconds``) and its peak memory,
then the batch's wall time per job: a study of such jobs takes about that per job on this
machine. For example, two paper-profile jobs, then the same job alone on two threads::

    python benchmarks/study_pace.py results/bench-data/cup-640x480-100-50 paper cup_v100_d1_x0_s0_paper
    python benchmarks/study_pace.py results/bench-data/cup-640x480-100-50 paper cup_v100_d1_x0_s0_paper 1 2

The jobs write to a temporary folder, removed afterwards.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from objnerf import workflow


def main(dataset: Path, profile_name: str, run: str, jobs: int, threads: int) -> None:
    if not (dataset / "transforms.json").exists():
        sys.exit(f"{dataset} is not a dataset (no transforms.json)")
    profile, _ = workflow.load_profile(profile_name)
    overrides = workflow.train_args("test", run, profile, threads=threads)
    with tempfile.TemporaryDirectory(prefix="study-pace-") as scratch:
        started, running = time.perf_counter(), {}
        for job in range(jobs):
            out = Path(scratch) / f"job{job}"
            log = open(Path(scratch) / f"job{job}.log", "w")
            command = [sys.executable, "-m", "objnerf.train", f"data={dataset}", f"out_dir={out}", *overrides]
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
            running[process.pid] = (job, out, log, process)
        print(" ".join(["python -m objnerf.train", f"data={dataset}", "out_dir=...", *overrides]))
        while running:
            pid, status, usage = os.wait4(-1, 0)
            job, out, log, _ = running.pop(pid)
            log.close()
            wall = time.perf_counter() - started
            if os.waitstatus_to_exitcode(status) != 0:
                for *_, other in running.values():  # the others' timings would mean nothing now
                    other.kill()
                    other.wait()
                sys.exit(f"job {job} failed; its log:\n" + (Path(scratch) / f"job{job}.log").read_text()[-4000:])
            metrics = json.loads((out / "metrics.json").read_text())
            phases = ", ".join(f"{name} {seconds:.1f}" for name, seconds in metrics.get("phase_seconds", {}).items()
                               if seconds is not None)
            print(f"job {job}: {wall:.1f} s wall, {metrics['train_seconds']:.1f} s training, "
                  f"{wall - metrics['train_seconds']:.1f} s outside it ({phases} s), "
                  f"peak {usage.ru_maxrss / 1024:.0f} MB; depth MAE {metrics['depth_mae_cm']:.3f} cm, "
                  f"IoU {100 * metrics['iou']:.2f} %", flush=True)
        total = time.perf_counter() - started
    print(f"{jobs} jobs of {threads} thread(s) side by side: {total:.1f} s, {total / jobs:.1f} s a job")


if __name__ == "__main__":
    if not 4 <= len(sys.argv) <= 6:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4]) if len(sys.argv) > 4 else 2,
         int(sys.argv[5]) if len(sys.argv) > 5 else 1)
