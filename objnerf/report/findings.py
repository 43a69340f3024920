"""The numbers behind the Findings: each of the paper's findings, measured in a study's
``metrics.csv``. The workflow's report writes them to ``results/report/findings.md``; by hand::

    python -m objnerf.report.findings docs/results/study/metrics.csv

One block per finding: the quantities the results page quotes, each a mean over the objects
(``n`` says how many runs); a finding whose experiment the study did not run is left out.
Nothing here judges: ``docs/results.md`` does, beside the paper's values.
"""

from __future__ import annotations

import sys

import pandas as pd


def mean(rows: pd.DataFrame, column: str, scale: float = 1.0) -> str:
    values = rows[column].dropna() * scale
    if values.empty:
        return "n/a"
    return f"{values.mean():.2f} ± {values.std(ddof=0):.2f} (n={len(values)})"


def value(rows: pd.DataFrame, column: str) -> float:
    return float(rows[column].dropna().mean())


def booleans(frame: pd.DataFrame) -> pd.DataFrame:
    for column in ("depth", "extrinsics", "robust"):
        frame[column] = frame[column].astype(str).str.lower() == "true"
    return frame


DEPTH = "depth_mae_cm_unnormalised"  # the paper's depth error, D = sum_i w_i t_i
METHOD_TITLES = {"paper": "Method: the paper's (its loss, nothing of ours; Instant-NGP's training where the paper is silent)",
                 "ours": "Method: ours (our default training)"}


def findings(frame: pd.DataFrame) -> str:
    """The findings measured in ``frame`` (a study's ``metrics.csv``), as Markdown: one section a
    method, the paper's first (a ``metrics.csv`` without a method column is one section)."""
    methods = [m for m in ("paper", "ours") if "method" in frame and (frame.method == m).any()]
    if not methods:
        return blocks(frame)
    return "\n".join(f"# {METHOD_TITLES[m]}\n\n" + blocks(frame[frame.method == m]) for m in methods)


def blocks(frame: pd.DataFrame) -> str:
    """Each finding's block for runs of one method."""
    frame = booleans(frame.copy())
    lines: list[str] = []
    print = lines.append  # each block below reads as the lines it writes
    ran = set(frame.experiment)
    base = frame[frame.experiment == "baseline"]
    most = base.n_views.max()

    if "baseline" in ran:
        print(f"## 1. ideal data ({most} views, radius 0.6; Table II ideal rows)")
        for depth in (False, True):
            rows = base[(base.n_views == most) & (base.radius == 0.6) & (base.depth == depth)]
            print(f"  depth {'on ' if depth else 'off'}: depth MAE D {mean(rows, DEPTH)} cm, IoU {mean(rows, 'iou', 100)} %")
        table = frame[(frame.experiment == "constrained") & ~frame.robust]
        for (masks, poses, depth), rows in table.groupby(["masks_kind", "poses_kind", "depth"]):
            print(f"  Table II {masks:9s} masks, {poses:5s} poses, depth {'on ' if depth else 'off'}: "
                  f"depth MAE D {mean(rows, DEPTH)} cm, IoU {mean(rows, 'iou', 100)} %")

    if "baseline" in ran:
        print("## 2. views (radius 0.6): depth MAE D cm / IoU % by view count")
        for depth in (False, True):
            rows = base[(base.radius == 0.6) & (base.depth == depth)]
            cells = [f"{v}: {value(r, DEPTH):.3f} / {100 * value(r, 'iou'):.2f}" for v, r in rows.groupby("n_views")]
            print(f"  depth {'on ' if depth else 'off'}: " + ", ".join(cells))

    if "baseline" in ran:
        print(f"## 3. distance ({most} views): radius 1.1 against 0.6, per object and over all")
        for depth in (False, True):
            near = base[(base.n_views == most) & (base.radius == 0.6) & (base.depth == depth)].set_index("object")
            far = base[(base.n_views == most) & (base.radius == 1.1) & (base.depth == depth)].set_index("object")
            both = near.index.intersection(far.index)
            cells = [f"{o} {near[DEPTH][o]:.3f} -> {far[DEPTH][o]:.3f} cm, {100 * near.iou[o]:.1f} -> {100 * far.iou[o]:.1f} %"
                     for o in both]
            print(f"  depth {'on ' if depth else 'off'}: " + "; ".join(cells))
            print(f"    mean: depth MAE D {near[DEPTH][both].mean():.3f} -> {far[DEPTH][both].mean():.3f} cm, "
                  f"IoU {100 * near.iou[both].mean():.2f} -> {100 * far.iou[both].mean():.2f} %")

    if "instance_noise" in ran:
        print("## 4. mask noise: IoU % and depth MAE D cm at training-mask IoU 1.0 and the lowest")
        noise = frame[(frame.experiment == "instance_noise") & ~frame.robust]
        lowest = noise.target_iou.min()
        for (views, depth), rows in noise.groupby(["n_views", "depth"]):
            clean, noisy = rows[rows.target_iou == 1.0], rows[rows.target_iou == lowest]
            print(f"  {views:3d} views, depth {'on ' if depth else 'off'}: IoU {100 * value(clean, 'iou'):.2f} -> {100 * value(noisy, 'iou'):.2f}, "
                  f"depth MAE D {value(clean, DEPTH):.3f} -> {value(noisy, DEPTH):.3f} (masks at IoU {lowest:g})")

    if "pose_noise" in ran:
        print("## 5. pose noise (training views): depth MAE D cm / IoU % without -> with extrinsics optimisation")
        pose = frame[frame.experiment == "pose_noise"]
        for depth in (True, False):
            for (t, r), rows in pose[pose.depth == depth].groupby(["sigma_t_cm", "sigma_r_deg"]):
                fixed, optimised = rows[~rows.extrinsics], rows[rows.extrinsics]
                print(f"  depth {'on ' if depth else 'off'}, σ_t {t:g} cm, σ_r {r:g}°: "
                      f"{value(fixed, DEPTH):.3f} / {100 * value(fixed, 'iou'):.2f} -> "
                      f"{value(optimised, DEPTH):.3f} / {100 * value(optimised, 'iou'):.2f}; "
                      f"final pose error {value(optimised, 'pose_trans_err_cm_final'):.2f} cm, {value(optimised, 'pose_rot_err_deg_final'):.2f}°")

    if "constrained" in ran:
        print("## 6. Table II: segmenter against ideal masks, SfM against ideal poses")
        for depth in (True, False):
            rows = table[table.depth == depth]
            get = lambda masks, poses, column: value(rows[(rows.masks_kind == masks) & (rows.poses_kind == poses)], column)
            for poses in ("ideal", "sfm"):
                print(f"  depth {'on ' if depth else 'off'}, {poses} poses: segmenter masks x{get('segmenter', poses, DEPTH) / get('ideal', poses, DEPTH):.2f} "
                      f"depth MAE D, {100 * (get('ideal', poses, 'iou') - get('segmenter', poses, 'iou')):.1f} IoU points")
            for masks in ("ideal", "segmenter"):
                print(f"  depth {'on ' if depth else 'off'}, {masks} masks: SfM poses x{get(masks, 'sfm', DEPTH) / get(masks, 'ideal', DEPTH):.2f} "
                      f"depth MAE D, {100 * (get(masks, 'ideal', 'iou') - get(masks, 'sfm', 'iou')):.1f} IoU points")

    if "mask_robust" in ran:
        print("## ours: the mask-robust mode (share of what the mask noise cost that it wins back)")
        robust = frame[frame.experiment == "mask_robust"]
        for (iou, depth), rows in robust.groupby(["target_iou", "depth"]):
            clean = robust[(robust.target_iou == 1.0) & (robust.depth == depth) & ~robust.robust]
            plain, robust_rows = rows[~rows.robust], rows[rows.robust]
            line = (f"  masks IoU {iou:g}, depth {'on ' if depth else 'off'}: IoU {100 * value(plain, 'iou'):.2f} -> {100 * value(robust_rows, 'iou'):.2f}, "
                    f"depth MAE D {value(plain, DEPTH):.3f} -> {value(robust_rows, DEPTH):.3f}")
            if iou < 1.0:
                lost = value(clean, "iou") - value(plain, "iou")
                won = value(robust_rows, "iou") - value(plain, "iou")
                line += f"; IoU won back {100 * won / lost:.0f} %" if lost > 0 else ""
            print(line)
        table_robust = frame[(frame.experiment == "constrained") & frame.robust & (frame.masks_kind == "segmenter")]
        table_plain = table[table.masks_kind == "segmenter"]
        print(f"  Table II segmenter rows: IoU {mean(table_plain, 'iou', 100)} -> {mean(table_robust, 'iou', 100)} %, "
              f"depth MAE D {mean(table_plain, DEPTH)} -> {mean(table_robust, DEPTH)} cm")

    if "chamfer_cm" in frame and DEPTH in frame:
        print("## ours: surface metrics against image metrics (every run with both)")
        both = frame.dropna(subset=["chamfer_cm", DEPTH])
        print(f"  Spearman rank correlation of chamfer and depth MAE D over {len(both)} runs: "
              f"{both.chamfer_cm.corr(both[DEPTH], method='spearman'):.2f}; of chamfer and IoU: "
              f"{both.chamfer_cm.corr(both.iou, method='spearman'):.2f}")
        for experiment, rows in both.groupby("experiment"):
            # an empty mesh scores an infinite chamfer: last in the ranks, left out of the mean
            meshed = rows[rows.chamfer_cm < float("inf")]
            empty = f" ({len(rows) - len(meshed)} empty meshes left out)" if len(meshed) < len(rows) else ""
            print(f"  {experiment}: chamfer {mean(meshed, 'chamfer_cm')} cm{empty}, depth MAE D {mean(rows, DEPTH)} cm, "
                  f"Spearman {rows.chamfer_cm.corr(rows[DEPTH], method='spearman'):.2f}")

    return "\n".join(markdown_line(line) for line in lines) + "\n"


def markdown_line(line: str) -> str:
    """A block's heading stays; its indented lines become list items (four spaces: nested).

    >>> markdown_line("## 1. ideal data"), markdown_line("  depth on : 0.3"), markdown_line("    mean: 0.2")
    ('## 1. ideal data', '- depth on : 0.3', '  - mean: 0.2')
    """
    if line.startswith("    "):
        return "  - " + line.strip()
    if line.startswith("  "):
        return "- " + line.strip()
    return line


def main(path: str) -> None:
    sys.stdout.write(findings(pd.read_csv(path)))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
