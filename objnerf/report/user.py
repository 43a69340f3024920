"""The small report of a user's scene (``python -m objnerf.report step=user results=results/user/NAME``).

Reads ``NAME/data`` (the ingested dataset) and ``NAME/runs/OBJECT/metrics.json`` and writes
``NAME/report/``: ``metrics.csv`` (one row per object), ``panel.png`` (per object, for up to
three held-out frames: the photo, the NeRF's colour render, and its silhouette over the given
mask) and ``index.md`` that shows both and says what the numbers are measured against.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from objnerf import io
from objnerf.dataset import load_dataset
from objnerf.errors import ObjnerfError
from objnerf.report.figures import around

COLUMNS = ["object", "iou", "depth_mae_cm", "psnr", "n_eval_views", "eval_masked_pixels", "steps", "train_seconds", "mesh_faces"]
VIEWS = 3


def panel(dataset, runs: dict[str, Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = {frame.name: frame for frame in dataset.frames}
    rows = []
    for name, run in runs.items():
        previews = sorted((run / "renders").glob("*_silhouette.png"))[:VIEWS]
        for preview in previews:
            frame = preview.name.removesuffix("_silhouette.png")
            rows.append((name, frame, io.read_rgb(by_name[frame].image_path),
                         io.read_rgb(run / "renders" / f"{frame}_colour.png"), io.read_rgb(preview)))
    fig, axes = plt.subplots(max(1, len(rows)), 3, figsize=(7.5, 2.2 * max(1, len(rows))), squeeze=False)
    for ax_row, (name, frame, photo, colour, silhouette) in zip(axes, rows):
        window = around(silhouette, margin=0.6)
        for ax, image, title in zip(ax_row, (photo[window], colour[window], silhouette[window]),
                                    (f"{name}, frame {frame}", "NeRF colour", "silhouette vs mask")):
            ax.imshow(image)
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    fig.suptitle("Held-out frames (silhouette: white both, red NeRF only, blue mask only, grey not scored)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def occluded_sentence(table: pd.DataFrame) -> str:
    pixels = pd.to_numeric(table["eval_masked_pixels"], errors="coerce").fillna(0)
    if pixels.sum() == 0:
        return "No held-out pixel was left out: no object stands in front of another there."
    counts = ", ".join(f"{row.object} {int(p)}" for row, p in zip(table.itertuples(), pixels))
    return (f"Pixels where another object stands in front are not scored (the capture cannot say what is "
            f"behind them; `eval.occluded=score` counts them): {counts} pixels.")


def user_report(folder: Path) -> Path:
    dataset = load_dataset(folder / "data")
    runs = {obj.name: folder / "runs" / obj.name for obj in dataset.objects}
    rows = []
    for name, run in runs.items():
        if not (run / "metrics.json").is_file():
            raise ObjnerfError(run / "metrics.json", "missing: the object's run has not finished")
        metrics = io.read_json(run / "metrics.json")
        rows.append({key: metrics.get(key) for key in COLUMNS} | {"object": name})
    table = pd.DataFrame(rows, columns=COLUMNS)
    ingest = io.read_json(folder / "data" / "report.json")
    units = ingest["scale"]["world_units"]
    with io.StagedDir(folder / "report", marker="index.md") as staging:
        table.to_csv(staging.path / "metrics.csv", index=False)
        panel(dataset, runs, staging.path / "panel.png")
        number = lambda column, digits, factor=1.0: (factor * pd.to_numeric(table[column], errors="coerce")).round(digits)
        shown = table.assign(iou=number("iou", 2, 100.0), depth_mae_cm=number("depth_mae_cm", 3),
                             psnr=number("psnr", 2), train_seconds=number("train_seconds", 0))
        lines = [f"# {folder.name}: one NeRF per object", "",
                 f"{ingest['train_frames']} training and {ingest['test_frames']} held-out frames "
                 f"({ingest['held_out']}); world units: {units}.",
                 "Metrics are on the held-out frames, against the masks and depth the capture came with "
                 "(they are the only truth here): IoU in %, depth MAE in cm"
                 + ("" if ingest["depth"] else " (none: the capture has no depth)") + ".",
                 occluded_sentence(table), "Trained with " + ("the paper's method (`train=paper`: no term of ours)." if metrics.get("method") == "paper"
                                    else "our default training (method `ours`; `--config train_overrides=train=paper` "
                                         "trains the paper's method instead)."), "",
                 shown.to_markdown(index=False), "", "![held-out frames](panel.png)", ""]
        (staging.path / "index.md").write_text("\n".join(lines))
    return folder / "report"
