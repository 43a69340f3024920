"""How the mesh settings were chosen (``eval.mesh``; docs/evaluation.md, "Meshes and surface metrics").

``python benchmarks/mesh_level_sweep.py OBJECT DATASET OUT.json [RESOLUTIONS [train overrides ...]]``:
trains OBJECT on DATASET with the default config (the paper's 2000 steps of 4096 rays; overrides
change it), then extracts its surface at every level below and every resolution (default
128,256,384), raw (the level set) and outer (the inside filled, at the default closing level and skirt),
each with every face and decimated to the default ``max_faces``, and scores each against the
true mesh, as every run's evaluation does. Prints one JSON line per setting and writes them all
to OUT.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from objnerf.cli import compose
from objnerf.evaluation.extract import density_level, extract_mesh
from objnerf.evaluation.run import FSCORE_THRESHOLDS_M, seen_by_training_views
from objnerf.evaluation.surface import surface_metrics
from objnerf.mesh import read_mesh
from objnerf.train.engine.trainer import Trainer, prepare

RESOLUTIONS = (128, 256, 384)
LEVELS = (0.05, 0.2, 0.5, 0.8, 0.95)


def main(obj: str, data: str, out: str, resolutions: tuple[int, ...] = RESOLUTIONS, overrides: tuple[str, ...] = ()) -> None:
    cfg = compose("train", [f"data={data}", f"object={obj}", "out_dir=unused", *overrides])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(cfg.train.steps):
        trainer.train_step()
    truth = read_mesh(setup.target.mesh_path)
    settings = cfg.eval.mesh
    seen = seen_by_training_views(setup, settings.visibility_tolerance_m)
    rows = []
    closing = density_level(settings.closing_opacity, setup.step)
    for resolution in resolutions:
        for level in LEVELS:
            for outer in (False, True):
                for max_faces in (None, settings.max_faces):
                    start = time.perf_counter()
                    mesh = extract_mesh(trainer.field, trainer.grid, resolution, density_level(level, setup.step),
                                        closing if outer else None, max_faces, settings.skirt_steps * setup.step)
                    row = {"object": obj, "resolution": resolution, "level_opacity": level, "outer_only": outer,
                           "max_faces": max_faces, "faces": len(mesh.faces), "extract_s": time.perf_counter() - start,
                           **surface_metrics(mesh, truth, seen, settings.samples, cfg.seed, FSCORE_THRESHOLDS_M)}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    Path(out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    obj, data, out, *rest = sys.argv[1:]
    resolutions = tuple(int(r) for r in rest[0].split(",")) if rest else RESOLUTIONS
    main(obj, data, out, resolutions, tuple(rest[1:]))
