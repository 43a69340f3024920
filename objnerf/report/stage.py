"""``python -m objnerf.report step=aggregate|figures study=PROFILE results=DIR [allow_mixed=true]``
(and ``step=user results=results/user/NAME``, a user's scene: :mod:`objnerf.report.user`).

- ``aggregate``: ``results/metrics.csv``, one row per (experiment, training run): every axis of
  the run as a column (``method`` among them), every metric of its ``metrics.json``, its
  ``git_commit`` and its ``compute`` record (``compute_device``, ``compute_kernels``, ...);
- ``figures``: ``results/report/``: ``table2.md`` and ``table2.tex`` (the paper's Table II with
  its values beside ours), ``baseline.png``, ``instance_noise.png``, ``pose_noise.png`` (the
  paper's Figs. 7 to 9: mean over objects, error bars one standard deviation),
  ``mask_robust.png`` (ours: the mask-robust mode against our training without it over mask noise),
  ``surface.md`` (ours: the surface metrics of every experiment beside its image metrics) and
  ``qualitative.png`` (silhouettes against the truth at rising mask noise, the paper's Fig. 1) and
  ``findings.md`` (each of the paper's findings measured: :mod:`objnerf.report.findings`).
  The headline depth error beside the paper's is the paper's own, ``D = sum_i w_i t_i``
  (``depth_mae_cm_unnormalised``); ours normalised by the opacity (D/O, ``depth_mae_cm``) stands
  beside it. The figures step refuses runs of different commits or compute records unless
  ``allow_mixed=true``, and names the commit and compute it was made from.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from omegaconf import DictConfig

from objnerf import io
from objnerf import workflow as study
from objnerf.cli import stage_main
from objnerf.errors import ConfigError, ObjnerfError
from objnerf.report import figures
from objnerf.report.findings import findings

# Paper Table II: (masks, depth, poses) -> (depth MAE cm mean, std, IoU % mean, std)
PAPER_TABLE2 = {
    ("ideal", True, "ideal"): (0.5, 0.3, 98, 1.5),
    ("ideal", True, "sfm"): (0.6, 0.3, 98, 0.6),
    ("ideal", False, "ideal"): (1.1, 0.3, 98, 0.8),
    ("ideal", False, "sfm"): (1.4, 0.3, 98, 1.1),
    ("segmenter", True, "sfm"): (1.2, 0.1, 85, 5.8),
    ("segmenter", True, "ideal"): (1.3, 0.2, 85, 7.4),
    ("segmenter", False, "sfm"): (2.3, 0.4, 83, 6.3),
    ("segmenter", False, "ideal"): (2.3, 0.4, 82, 7.8),
}
NAMES = {"ideal": "Ideal", "segmenter": "Segmenter (paper: MaskRCNN)", "sfm": "SfM (paper: ORB-SLAM)"}
METRICS = ["depth_mae_cm", "iou", "psnr", "n_eval_views", "train_seconds", "steps", "samples_per_second",
           "depth_mae_cm_unnormalised", "mean_samples_per_step", "mean_rays_per_step",
           "pose_rot_err_deg_init", "pose_rot_err_deg_final", "pose_trans_err_cm_init", "pose_trans_err_cm_final",
           "pose_rot_err_deg_final_aligned", "pose_trans_err_cm_final_aligned",
           "accuracy_cm", "completeness_cm", "chamfer_cm", "fscore_5mm", "fscore_1cm", "eval_masked_pixels"]


COMPUTE_KEYS = ("device", "kernels", "mlp_dtype", "threads", "torch", "cpu")  # metrics.json's "compute"
PROVENANCE = ["git_commit", *(f"compute_{key}" for key in COMPUTE_KEYS)]
HEADLINE_DEPTH = "depth_mae_cm_unnormalised"  # the paper's D = sum_i w_i t_i


def aggregate(profile: str, results: Path) -> pd.DataFrame:
    _, experiments = study.load_profile(profile)
    rows = []
    for run in study.all_runs(experiments):
        metrics_file = results / run.run_dir / "metrics.json"
        if not metrics_file.exists():
            raise ObjnerfError(metrics_file, "missing: the run has not finished")
        metrics = io.read_json(metrics_file)
        if metrics.get("method", run.method) != run.method:
            raise ObjnerfError(metrics_file, f"trained method={metrics['method']}, but its folder says {run.method}")
        rows.append({"experiment": run.experiment, "object": run.object, "scene": run.scene, "poses": run.poses,
                     "masks": run.masks, "eval_split": run.split, "n_views": run.n_views, "depth": run.depth,
                     "extrinsics": run.extrinsics, "seed": run.seed, "robust": run.robust, "method": run.method,
                     **dict(run.axes), **{key: metrics.get(key) for key in METRICS}, "git_commit": metrics.get("git_commit"),
                     **{f"compute_{key}": (metrics.get("compute") or {}).get(key) for key in COMPUTE_KEYS},
                     "run_dir": run.run_dir})
    return pd.DataFrame(rows)


def provenance(frame: pd.DataFrame, allow_mixed: bool) -> str:
    """One line naming the commit and compute record the runs came from; runs of several of
    either are refused (an ObjnerfError) unless ``allow_mixed``, and then all are named."""
    missing = [c for c in PROVENANCE if c not in frame]
    if missing:
        raise ObjnerfError("metrics.csv", f"has no {', '.join(missing)} column: aggregate it again with this version")
    commits = sorted(frame.git_commit.fillna("unknown").astype(str).unique())
    computes = sorted({", ".join(str(row[c]) for c in PROVENANCE[1:]) for _, row in frame.iterrows()})
    if (len(commits) > 1 or len(computes) > 1) and not allow_mixed:
        raise ObjnerfError("metrics.csv", f"its runs come from {len(commits)} commits ({', '.join(commits)}) and "
                           f"{len(computes)} compute records ({'; '.join(computes)}); rerun them at one, or pool them "
                           "with allow_mixed=true")
    mixed = " (pooled with allow_mixed=true)" if len(commits) > 1 or len(computes) > 1 else ""
    return (f"Made from {len(frame)} runs at commit {', '.join(commits)}, computed on "
            f"{'; '.join(computes)} (device, kernels, MLP dtype, threads, torch, CPU){mixed}.")


def mean_std(values: pd.Series) -> str:
    values = values.dropna()
    if values.empty:
        return "n/a"
    std = values.std(ddof=0) if len(values) > 1 else 0.0
    return f"{values.mean():.2f} ± {std:.2f}"


def table2(frame: pd.DataFrame) -> tuple[str, str]:
    """The paper's Table II beside ours: for each cell the paper's values, then one row per method
    (and ours with the mask-robust mode, where the profile ran it). Depth MAE is the paper's
    ``D = sum_i w_i t_i`` on correctly categorised pixels; D/O, ours normalised by the opacity,
    beside it."""
    rows = frame[frame.experiment == "constrained"]
    header = ("| Masks | Depth | Poses | Method | Depth MAE D (cm) | IoU (%) | Depth MAE D/O (cm) | "
              "Depth MAE (cm), paper | IoU (%), paper | objects |")
    md = [header, "|---|---|---|---|---|---|---|---|---|---|"]
    tex = [r"\begin{tabular}{llllrrrrr}", r"\toprule",
           r"Masks & Depth & Poses & Method & MAE $\hat D$ & IoU & MAE $D/O$ & MAE paper & IoU paper \\", r"\midrule"]
    robust = rows.robust.astype(str).str.lower() == "true" if "robust" in rows else pd.Series(False, index=rows.index)
    method = rows.method if "method" in rows else pd.Series("ours", index=rows.index)
    for (masks, depth, poses), paper in PAPER_TABLE2.items():
        cell = (rows.masks_kind == masks) & (rows.depth.astype(str).str.lower() == str(depth).lower()) & (rows.poses_kind == poses)
        paper_mae, paper_iou = f"{paper[0]} ± {paper[1]}", f"{paper[2]} ± {paper[3]}"
        for name, which, mode in (("paper", "paper", False), ("ours", "ours", False), ("ours, mask-robust", "ours", True)):
            group = rows[cell & (method == which) & (robust == mode)]
            if group.empty and (mode or which not in set(method)):
                continue  # a row only for what the profile ran
            mae, iou, normalised = mean_std(group[HEADLINE_DEPTH]), mean_std(group.iou * 100), mean_std(group.depth_mae_cm)
            md.append(f"| {NAMES[masks]} | {depth} | {NAMES[poses]} | {name} | {mae} | {iou} | {normalised} | "
                      f"{paper_mae} | {paper_iou} | {len(group)} |")
            tex.append(f"{NAMES[masks]} & {depth} & {NAMES[poses]} & {name} & {mae} & {iou} & {normalised} & {paper_mae} & "
                       f"{paper_iou} \\\\".replace("±", r"$\pm$"))
    tex += [r"\bottomrule", r"\end{tabular}"]
    note = ("\nOurs: mean ± standard deviation over the objects of each configuration (n/a: not in this profile). "
            "Method paper: the paper's loss, nothing of ours, and Instant-NGP's training where the paper is silent; "
            "ours: our default training. "
            "Depth MAE D is the paper's measure (D = sum_i w_i t_i); D/O is ours, normalised by the opacity. "
            "Paper: Abou-Chakra et al. 2022, Table II.\n")
    return "\n".join(md) + "\n" + note, "\n".join(tex) + "\n"


SURFACE = ["chamfer_cm", "accuracy_cm", "completeness_cm", "fscore_5mm", "fscore_1cm"]
EXPERIMENT_AXES = {"baseline": ["n_views", "depth", "radius"], "instance_noise": ["target_iou", "depth"],
                   "pose_noise": ["sigma_t_cm", "sigma_r_deg", "extrinsics"], "constrained": ["masks_kind", "poses_kind", "depth", "robust"],
                   "mask_robust": ["target_iou", "depth", "robust"]}


def surface_table(frame: pd.DataFrame) -> str:
    """Ours: every experiment's surface metrics beside its image metrics, mean over the objects
    at each setting of its main axes."""
    lines = ["# Surface metrics beside the image metrics", "",
             "Mean over the objects of each setting. Surface metrics of `mesh.ply` against the true mesh "
             "(`objnerf/evaluation/surface.py`): accuracy (reconstruction to truth), completeness (observed truth to "
             "reconstruction), chamfer (their mean), F-score at 5 mm and 1 cm.", ""]
    for experiment, axes in EXPERIMENT_AXES.items():
        rows = frame[frame.experiment == experiment]
        axes = [a for a in ["method", *axes] if a in rows]
        if rows.empty or not axes:
            continue
        columns = [HEADLINE_DEPTH, "depth_mae_cm", "iou", *SURFACE]
        present = [c for c in columns if c in rows]
        table = rows.groupby(axes, dropna=False)[present].mean().reset_index()
        lines += [f"## {experiment}", "", "| " + " | ".join(axes + present) + " |", "|" + "---|" * (len(axes) + len(present))]
        for _, row in table.iterrows():
            cells = [str(row[a]) for a in axes] + [f"{row[c]:.3f}" if pd.notna(row[c]) else "n/a" for c in present]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def occluded_line(frame: pd.DataFrame) -> str:
    """One line on the pixels no metric scored: another object in front, in frames without amodal
    truth (``eval_masked_pixels``; ``eval.occluded``)."""
    if "eval_masked_pixels" not in frame or frame.eval_masked_pixels.isna().all():
        return "These runs predate `eval_masked_pixels`: whether occluded pixels were scored is not recorded."
    pixels = frame.eval_masked_pixels.fillna(0)
    if pixels.sum() == 0:
        return "No pixel was left out: every held-out frame had amodal truth or no object in front."
    return (f"Occluded pixels (another object in front, in frames without amodal truth) are not scored: "
            f"{int(pixels.sum())} pixels left out over {int((pixels > 0).sum())} of {len(frame)} runs.")


def write_report(profile: str, results: Path, allow_mixed: bool = False) -> None:
    frame = pd.read_csv(results / "metrics.csv")
    made_from = provenance(frame, allow_mixed) + "\n" + occluded_line(frame)
    report = results / "report"
    with io.StagedDir(report, marker="table2.md") as staging:
        md, tex = table2(frame)
        (staging.path / "table2.md").write_text(md + "\n" + made_from + "\n")
        (staging.path / "table2.tex").write_text(tex)
        figures.baseline_figure(frame, staging.path / "baseline.png")
        figures.instance_noise_figure(frame, staging.path / "instance_noise.png")
        figures.pose_noise_figure(frame, staging.path / "pose_noise.png")
        figures.mask_robust_figure(frame, staging.path / "mask_robust.png")
        (staging.path / "surface.md").write_text(surface_table(frame))
        figures.qualitative_figure(frame, results, staging.path / "qualitative.png")
        (staging.path / "findings.md").write_text(findings(frame) + "\n" + made_from + "\n")


@stage_main("report")
def main(cfg: DictConfig) -> None:
    results = Path(cfg.results)
    if cfg.step == "aggregate":
        frame = aggregate(cfg.study, results)
        partial = results / ".metrics.csv.partial"
        frame.to_csv(partial, index=False)
        partial.replace(results / "metrics.csv")
        print(f"wrote {results / 'metrics.csv'}: {len(frame)} rows")
    elif cfg.step == "figures":
        write_report(cfg.study, results, cfg.allow_mixed)
        print(f"wrote {results / 'report'}")
    elif cfg.step == "user":
        from objnerf.report.user import user_report

        print(f"wrote {user_report(results)}")
    else:
        raise ConfigError("step", f"must be aggregate, figures or user, got {cfg.step!r}")

