"""The paper's figures as curves: mean over objects with its spread, each object faint behind.

Every figure has two rows, depth MAE (cm) and IoU (%), against one axis, one colour per setting
(depth on or off, the training mode, extrinsics optimisation) and one line style per second
setting (camera radius, view count). A setting's line is the mean over the objects at each
axis value, the band around it one standard deviation over the objects, and each object's own
line is drawn thin and faint in the same colour. Where a profile ran both methods (the paper's
and ours), the figure has one column of panels for each, the paper's first. Depth MAE is the
paper's measure, ``D = sum_i w_i t_i``. Each figure is written as PNG and SVG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from objnerf.geometry import project

STYLES = ["-", "--", ":", "-."]
COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]
METRICS = [("depth_mae_cm_unnormalised", "depth MAE, the paper's D (cm)", 1.0), ("iou", "IoU (%)", 100.0)]
METHOD_LABELS = {"paper": "method: the paper's", "ours": "method: ours"}


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: Path) -> list[Path]:
    """``path`` (PNG) and the same figure as SVG beside it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    fig.savefig(path.with_suffix(".svg"))
    pyplot().close(fig)
    return [path, path.with_suffix(".svg")]


def placeholder(path: Path, text: str) -> list[Path]:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 1.5))
    ax.text(0.5, 0.5, text, ha="center", va="center")
    ax.axis("off")
    return save(fig, path)


def label(column: str, value) -> str:
    names = {"depth": ("depth", {True: "depth on", False: "depth off"}),
             "robust": ("mode", {True: "ours, mask-robust", False: "ours, masks as given"}),
             "extrinsics": ("extrinsics", {True: "extrinsics optimised", False: "extrinsics fixed"})}
    if column in names:
        return names[column][1].get(bool(value), str(value))
    return {"radius": f"r = {value:g} m", "n_views": f"{value:g} views"}.get(column, f"{column} = {value}")


def curves(ax, frame: pd.DataFrame, x: str, metric: str, scale: float, colour_by: str, style_by: str | None) -> None:
    """One panel: a mean line with a ±1 std band per (colour, style) setting, objects faint."""
    colour_values = sorted(frame[colour_by].dropna().unique())
    style_values = [None] if style_by is None else sorted(frame[style_by].dropna().unique())
    for ci, colour_value in enumerate(colour_values):
        for si, style_value in enumerate(style_values):
            part = frame[frame[colour_by] == colour_value]
            if style_by is not None:
                part = part[part[style_by] == style_value]
            part = part.dropna(subset=[metric])
            if part.empty:
                continue
            colour, style = COLOURS[ci % len(COLOURS)], STYLES[si % len(STYLES)]
            for _, one in part.groupby("object"):
                one = one.groupby(x)[metric].mean().sort_index()
                ax.plot(one.index, one.values * scale, style, color=colour, lw=0.8, alpha=0.25)
            stats = part.groupby(x)[metric].agg(["mean", "std", "count"]).sort_index()
            mean, spread = stats["mean"] * scale, stats["std"].fillna(0.0) * scale
            name = label(colour_by, colour_value) + ("" if style_by is None else f", {label(style_by, style_value)}")
            ax.plot(stats.index, mean, style, color=colour, lw=2, marker="o", ms=4, label=name)
            low, high = mean - spread, mean + spread
            if metric == "iou":  # a share: a band past 100 % would show nothing real
                low, high = low.clip(lower=0.0), high.clip(upper=scale)
            ax.fill_between(stats.index, low, high, color=colour, alpha=0.12, lw=0)


def curve_figure(frame: pd.DataFrame, x: str, xlabel: str, colour_by: str, style_by: str | None, path: Path,
                 title: str, facet: str | None = None, facet_labels: dict | None = None, invert_x: bool = False) -> list[Path]:
    """Depth MAE and IoU against ``x`` (module docstring), one column per ``facet`` value."""
    if frame.empty:
        return placeholder(path, f"{title}: no runs of this experiment in this profile")
    if facet != "method" and "method" in frame and frame.method.nunique() == 1:
        title = f"{title}, {METHOD_LABELS.get(frame.method.iloc[0], frame.method.iloc[0])}"
    plt = pyplot()
    facets = [None] if facet is None else list(dict.fromkeys(frame[facet]))
    fig, axes = plt.subplots(2, len(facets), figsize=(4.6 * len(facets), 6.4), squeeze=False)
    for column, value in enumerate(facets):
        part = frame if value is None else frame[frame[facet] == value]
        for row, (metric, ylabel, scale) in enumerate(METRICS):
            ax = axes[row][column]
            curves(ax, part, x, metric, scale, colour_by, style_by)
            ax.set_ylabel(ylabel)
            ax.set_xlabel(xlabel if facet is None else (facet_labels or {}).get(value, xlabel))
            if facet == "method":
                ax.set_title(METHOD_LABELS.get(value, str(value)), fontsize=9)
            ax.grid(alpha=0.3)
            if invert_x:
                ax.invert_xaxis()
    handles, labels = axes[0][0].get_legend_handles_labels()
    n_objects = frame.object.nunique()
    fig.suptitle(f"{title}\nmean over {n_objects} object{'s' * (n_objects > 1)} (band: ±1 std; faint: each object)", fontsize=10)
    # two entries a column of panels, so that a one-column figure keeps its legend inside it
    columns = max(1, min(len(labels), 2 * len(facets)))
    rows = -(-len(labels) // columns)
    fig.legend(handles, labels, loc="lower center", ncol=columns, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.02 + 0.035 * rows, 1, 1))
    return save(fig, path)


def with_bools(frame: pd.DataFrame) -> pd.DataFrame:
    frame = frame.copy()
    for column in ("depth", "extrinsics", "robust"):
        if column in frame:
            frame[column] = frame[column].map(lambda v: {"true": True, "false": False}.get(str(v).lower(), v))
    return frame


def by_method(rows: pd.DataFrame) -> dict:
    """``curve_figure``'s facet arguments: a column of panels per method, the paper's first."""
    if "method" not in rows or rows.method.nunique() < 2:
        return {}
    rows.sort_values("method", key=lambda m: m.map({"paper": 0, "ours": 1}), inplace=True, kind="stable")
    return {"facet": "method"}


def baseline_figure(frame: pd.DataFrame, path: Path) -> list[Path]:
    rows = with_bools(frame[frame.experiment == "baseline"])
    facet = by_method(rows)
    return curve_figure(rows, "n_views", "training views", "depth", "radius", path,
                        "Ideal data by number of views (paper Fig. 7)", **facet)


def instance_noise_figure(frame: pd.DataFrame, path: Path) -> list[Path]:
    rows = with_bools(frame[frame.experiment == "instance_noise"])
    facet = by_method(rows)
    return curve_figure(rows, "target_iou", "training-mask IoU", "depth", "n_views", path,
                        "Noisy instance masks (paper Fig. 8)", invert_x=True, **facet)


def pose_noise_figure(frame: pd.DataFrame, path: Path) -> list[Path]:
    rows = with_bools(frame[frame.experiment == "pose_noise"])
    if rows.empty:
        return placeholder(path, "Pose noise: no runs of this experiment in this profile")
    translation = rows[rows.sigma_r_deg == 0].assign(noise=lambda d: d.sigma_t_cm, kind="translation")
    rotation = rows[rows.sigma_t_cm == 0].assign(noise=lambda d: d.sigma_r_deg, kind="rotation")
    both = pd.concat([translation, rotation])
    return curve_figure(both, "noise", "", "extrinsics", "depth", path,
                        "Noisy poses, scored on the training views (paper Fig. 9)", facet="kind",
                        facet_labels={"translation": "σ_t (cm), σ_r = 0", "rotation": "σ_r (deg), σ_t = 0"})


def mask_robust_figure(frame: pd.DataFrame, path: Path) -> list[Path]:
    rows = with_bools(frame[frame.experiment == "mask_robust"])
    return curve_figure(rows, "target_iou", "training-mask IoU", "robust", "depth", path,
                        "Mask-robust training (ours) against ours without it, on noisy masks", invert_x=True)


# ---------------------------------------------------------------------------------- qualitative


def mesh_preview(mesh, c2w: np.ndarray, intrinsics, samples: int = 400_000, seed: int = 0) -> np.ndarray:
    """A grey shaded picture of ``mesh`` seen from ``c2w``: points spread over the faces by area,
    each pixel showing its nearest point, shaded by how squarely its face looks at the camera.

    >>> # an empty mesh gives a black H x W x 3 image
    """
    h, w = intrinsics.h, intrinsics.w
    image = np.zeros((h, w, 3), np.uint8)
    if len(mesh.faces) == 0:
        return image
    a, b, c = np.moveaxis(mesh.triangles(), 1, 0)
    normals = np.cross(b - a, c - a)
    area = np.linalg.norm(normals, axis=1)
    rng = np.random.default_rng(seed)
    face = rng.choice(len(area), size=samples, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(samples)), rng.random(samples)
    points = (1 - r1)[:, None] * a[face] + (r1 * (1 - r2))[:, None] * b[face] + (r1 * r2)[:, None] * c[face]
    unit = normals[face] / np.maximum(area[face], 1e-20)[:, None]
    towards = c2w[:3, 3] - points
    shade = np.abs(np.sum(unit * towards, axis=1)) / np.linalg.norm(towards, axis=1)
    pixels, z = project(points, c2w, intrinsics.fl_x, intrinsics.fl_y, intrinsics.cx, intrinsics.cy)
    col, row = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
    keep = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    index, z, shade = row[keep] * w + col[keep], z[keep], shade[keep]
    nearest = np.full(h * w, np.inf)
    np.minimum.at(nearest, index, z)
    front = z <= nearest[index]
    grey = np.zeros(h * w)
    grey[index[front]] = 60 + 195 * shade[front]
    return np.repeat(grey.reshape(h, w, 1), 3, axis=2).astype(np.uint8)


def around(silhouette: np.ndarray, margin: float = 0.35) -> tuple[slice, slice]:
    """Rows and columns around a silhouette preview's non-black pixels, with a margin."""
    rows, cols = np.nonzero(silhouette.any(axis=2))
    if len(rows) == 0:
        return slice(None), slice(None)
    pad = int(margin * max(np.ptp(rows), np.ptp(cols))) + 2
    return slice(max(rows.min() - pad, 0), rows.max() + pad + 1), slice(max(cols.min() - pad, 0), cols.max() + pad + 1)


def run_panels(results: Path, run_dir: str) -> tuple[str, list[np.ndarray]] | None:
    """The colour render, silhouette and mesh of a run's first previewed view, cropped alike (the
    mesh panel black where the run extracted no surface)."""
    from objnerf import io
    from objnerf.dataset import load_dataset
    from objnerf.mesh import read_mesh

    run = results / run_dir
    previews = sorted((run / "renders").glob("*_silhouette.png"))
    if not previews or not (run / "mesh.ply").exists():
        return None
    name = previews[0].name.removesuffix("_silhouette.png")
    metrics = io.read_json(run / "metrics.json")
    dataset = load_dataset(metrics["config"]["data"], check_files=False)
    frame = next(f for f in dataset.frames if f.name == name)
    silhouette = io.read_rgb(previews[0])
    if metrics.get("mesh_faces", 1) == 0:  # the field held no surface: its mesh.ply has no triangle to draw
        mesh = np.zeros_like(silhouette)
    else:
        mesh = mesh_preview(read_mesh(run / "mesh.ply"), frame.gt_transform_matrix, dataset.intrinsics)
    window = around(silhouette)
    return name, [io.read_rgb(run / "renders" / f"{name}_colour.png")[window], silhouette[window], mesh[window]]


def qualitative_figure(frame: pd.DataFrame, results: Path, path: Path) -> list[Path]:
    """Per object: its NeRF's colour render, silhouette over the truth and mesh from ideal masks
    against the noisiest masks of the instance-noise experiment (same views, depth on), trained
    with the paper's method where the profile ran it."""
    rows = with_bools(frame[frame.experiment == "instance_noise"])
    rows = rows[rows.depth == True] if (rows.depth == True).any() else rows  # noqa: E712 (a column of bools)
    if "method" in rows and (rows.method == "paper").any():
        rows = rows[rows.method == "paper"]
    if rows.empty:
        return placeholder(path, "Qualitative: no instance-noise runs in this profile")
    rows = rows[rows.n_views == rows.n_views.max()]
    panels = []
    for obj, runs in rows.groupby("object"):
        ideal, noisy = runs.loc[runs.target_iou.idxmax()], runs.loc[runs.target_iou.idxmin()]
        shown = [run_panels(results, run.run_dir) for run in (ideal, noisy)]
        if all(shown):
            panels.append((obj, ideal, noisy, shown))
    if not panels:
        return placeholder(path, "Qualitative: the instance-noise runs have no previews or meshes")
    plt = pyplot()
    fig, axes = plt.subplots(len(panels), 6, figsize=(12, 2.45 * len(panels) + 0.3), squeeze=False)  # room for titles
    for ax_row, (obj, ideal, noisy, shown) in zip(axes, panels):
        for half, (run, (_, images)) in enumerate(zip((ideal, noisy), shown)):
            quality = f"IoU {100 * run.iou:.1f} %, MAE {run.depth_mae_cm_unnormalised:.2f} cm"
            for k, (image, what) in enumerate(zip(images, ("colour", "silhouette", "mesh"))):
                ax = ax_row[3 * half + k]
                ax.imshow(image)
                ax.axis("off")
                masks = "ideal masks" if run.target_iou >= 1 else f"masks IoU {run.target_iou:g}"
                ax.set_title(f"{obj}, {masks}: {what}" if k == 0 else (quality if k == 1 else what), fontsize=7)
    method = f", method: {METHOD_LABELS.get(rows.method.iloc[0], '')[8:]}" if "method" in rows else ""
    fig.suptitle(f"Ideal against noisy masks{method} (silhouette: white both, red NeRF only, blue truth only)", fontsize=9)
    fig.tight_layout()
    return save(fig, path)
