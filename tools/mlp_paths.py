"""The MLPs' paths against each other (docs/performance.md): in bfloat16 the fused AMX kernel
(``csrc/mlp.cpp``) and one oneDNN product a layer; in float32 the fused AVX-512 and AVX2
kernels (``csrc/mlp_f32.cpp``) and plain PyTorch.

``python tools/mlp_paths.py kernels``: forward, and forward plus backward, of the field's two
MLPs (density 32-64-16, colour 31-64-64-3) at 18.7 k, 70 k and 200 k rows (a late, a middle and
an early step's samples), every path this machine has each in turn, three rounds, medians of 15
calls.

``python tools/mlp_paths.py train DATASET OBJECT STEPS EVAL_STEPS...``: two trainers of the
default config, a step each in turn from step 0 (so that the machine's drift falls on both): on
a CPU with AMX one on each bfloat16 path, else one on each float32 path; at each of EVAL_STEPS a
JSON line per path: the training seconds so far and the test views' IoU and depth MAE (the paths
round differently, so the metrics differ by run-to-run noise, not by a bit).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from encoding_paths import median_ms  # tools/ is on the path when this runs as a script
from objnerf.train.mlp import BiasFreeMLP, amx_mlp_here, float32_kernels_here

SHAPES = {"density": [32, 64, 16], "colour": [31, 64, 64, 3]}


def paths_here() -> dict[str, dict]:
    """Each MLP path this machine runs: its label -> BiasFreeMLP's keyword arguments."""
    paths = {}
    if amx_mlp_here():
        paths["amx"] = {"compute_dtype": torch.bfloat16, "bfloat16_kernel": "amx"}
        paths["onednn"] = {"compute_dtype": torch.bfloat16, "bfloat16_kernel": "onednn"}
    for kernel in float32_kernels_here():
        paths[kernel] = {"compute_dtype": torch.float32, "float32_kernel": kernel}
    paths["float32"] = {"compute_dtype": torch.float32}
    return paths


def kernels() -> None:
    torch.manual_seed(0)
    for name, widths in SHAPES.items():
        for rows in (18_700, 70_000, 200_000):
            x = torch.randn(rows, widths[0])
            upstream = torch.randn(rows, widths[-1])
            template = BiasFreeMLP(widths)
            for round_ in range(3):
                for label, path in paths_here().items():
                    mlp = BiasFreeMLP(widths, **path)
                    mlp.load_state_dict(template.state_dict())
                    leaf = x.clone().requires_grad_(True)

                    def both():
                        leaf.grad = None
                        mlp.zero_grad()
                        (mlp(leaf) * upstream).sum().backward()

                    for _ in range(3):  # warm: oneDNN builds its kernels on a shape's first call
                        both()
                    with torch.no_grad():
                        forward = median_ms(lambda: mlp(x))
                    print(f"{name} {rows} rows, round {round_ + 1}, {label:8s}: forward {forward:.2f} ms, "
                          f"forward + backward {median_ms(both):.2f} ms", flush=True)


def train(data: str, obj: str, steps: int, eval_steps: set[int]) -> None:
    from objnerf.bench import evaluate_now, train_config
    from objnerf.train.trainer import Trainer, prepare

    cfg = train_config(Path(data), steps, obj=obj)
    setup = prepare(cfg)
    paths = paths_here()
    # the default and the path it replaced: bfloat16 where the CPU has AMX, else float32
    fused_float32 = float32_kernels_here()
    pair = ["amx", "onednn"] if "amx" in paths else [fused_float32[0] if fused_float32 else "none", "float32"]
    if pair[0] not in paths:
        sys.exit("no fused MLP kernel (AMX, AVX-512, AVX2) is built here: nothing to compare")
    runs = {}
    for label in pair:
        trainer = Trainer(cfg, setup, torch.device("cpu"))
        for network in (trainer.field.density_net, trainer.field.colour_net):
            network.compute_dtype = paths[label]["compute_dtype"]
            network.bfloat16_kernel = paths[label].get("bfloat16_kernel", network.bfloat16_kernel)
            network.float32_kernel = paths[label].get("float32_kernel", "plain")
        runs[label] = [trainer, 0.0]
    for step in range(1, steps + 1):
        for run in runs.values():
            start = time.perf_counter()
            run[0].train_step()
            run[1] += time.perf_counter() - start
        if step in eval_steps:
            for kernel, (trainer, seconds) in runs.items():
                print(json.dumps({"kernel": kernel, "step": step, "train_s": round(seconds, 1), **evaluate_now(cfg, trainer)}),
                      flush=True)


if __name__ == "__main__":
    if len(sys.argv) == 2 and sys.argv[1] == "kernels":
        kernels()
    elif len(sys.argv) >= 6 and sys.argv[1] == "train":
        train(sys.argv[2], sys.argv[3], int(sys.argv[4]), {int(a) for a in sys.argv[5:]})
    else:
        sys.exit(__doc__)
