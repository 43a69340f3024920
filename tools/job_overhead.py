"""What a training job spends outside its steps before evaluation (README, "The paper profile").

``python tools/job_overhead.py DATASET PROFILE RUN``: on one thread, as a workflow job runs,
times the imports a job starts with, composing its config (the overrides ``tools/job_args.py``
gives), loading its views into the ray pool (``prepare``), building the trainer, its first step,
and three saves of its checkpoint (a job saves one every ``train.checkpoint_every`` steps, with
its size). Evaluation is not timed here: it depends on the trained field (``tools/study_pace.py``
times whole jobs).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

started = time.perf_counter()
import torch  # noqa: E402  (the imports are what is timed first)

from objnerf import provenance, workflow  # noqa: E402
from objnerf.cli import compose  # noqa: E402
from objnerf.train.trainer import Trainer, prepare, save_checkpoint  # noqa: E402


def main(dataset: Path, profile_name: str, run: str) -> None:
    mark = [started]

    def lap(what: str) -> None:
        now = time.perf_counter()
        print(f"{what}: {now - mark[0]:.2f} s", flush=True)
        mark[0] = now

    lap("imports")
    profile, _ = workflow.load_profile(profile_name)
    with tempfile.TemporaryDirectory(prefix="job-overhead-") as scratch:
        cfg = compose("train", [f"data={dataset}", f"out_dir={scratch}/run", *workflow.train_args("test", run, profile, threads=1)])
        provenance.set_threads(cfg.train.threads)
        lap("config")
        setup = prepare(cfg)
        lap(f"loading {len(setup.train_frames)} views ({len(setup.pool)} rays)")
        trainer = Trainer(cfg, setup, torch.device("cpu"))
        lap("trainer")
        trainer.train_step()  # a checkpoint holds Adam's moments, which the first step makes
        lap("the first step")
        path = Path(scratch) / "checkpoint.pt"
        for _ in range(3):
            save_checkpoint(path, trainer, "timing")
            lap(f"checkpoint ({path.stat().st_size / 1e6:.0f} MB; {cfg.train.steps // cfg.train.checkpoint_every - 1} a run)")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), sys.argv[2], sys.argv[3])
