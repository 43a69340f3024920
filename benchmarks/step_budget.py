"""Quality against training budget: one full run per step count (the learning rate decays over
``train.steps``, so a short run is not a prefix of a long one), the evidence behind the
profiles' step counts (README, "Workflow", "Choosing the profiles' sizes").

    python benchmarks/step_budget.py DATASET OBJECT OUT.json STEPS[,STEPS...] [train overrides ...]

Each run is ``python -m objnerf.train`` on the test views; OUT.json gets, per step count, the
training seconds, depth MAE, IoU, PSNR and chamfer distance, and prints a table.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

KEYS = ("train_seconds", "depth_mae_cm", "iou", "psnr", "chamfer_cm", "n_eval_views")


def main(argv: list[str]) -> None:
    if len(argv) < 4:
        raise SystemExit(__doc__)
    data, obj, out, steps, *overrides = argv
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for count in (int(s) for s in steps.split(",")):
            run = Path(scratch) / f"run{count}"
            command = [sys.executable, "-m", "objnerf.train", f"data={data}", f"object={obj}", f"out_dir={run}",
                       f"train.steps={count}", "eval.previews=0", *overrides]
            result = subprocess.run(command, capture_output=True, text=True)
            if result.returncode != 0:
                raise SystemExit(f"steps={count}: {result.stderr.strip().splitlines()[-1:]}")
            metrics = json.loads((run / "metrics.json").read_text())
            rows.append({"steps": count, **{key: metrics.get(key) for key in KEYS}})
            print(f"{count:5d} steps: {rows[-1]['train_seconds']:6.1f} s, depth MAE {rows[-1]['depth_mae_cm']:.3f} cm, "
                  f"IoU {100 * rows[-1]['iou']:.2f} %, chamfer {rows[-1]['chamfer_cm']}", flush=True)
    Path(out).write_text(json.dumps({"data": data, "object": obj, "overrides": overrides, "runs": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
