"""The report's rules: runs of one commit and compute record only (unless told), the paper's depth
measure as the headline beside the paper's values, and each method named."""

from __future__ import annotations

import pandas as pd
import pytest

from objnerf.errors import ObjnerfError
from objnerf.report.findings import findings
from objnerf.report.stage import PROVENANCE, provenance, table2

CPU = {f"compute_{k}": v for k, v in zip(("device", "kernels", "mlp_dtype", "threads", "torch", "cpu"),
                                          ("cpu", "fused", "float32", 1, "2.13.0+cpu", "Some CPU"))}


def constrained_rows() -> pd.DataFrame:
    """Table II's ideal-mask, ideal-pose, depth-on cell under both methods, two objects each; the
    paper's depth (D) and ours (D/O) differ on purpose, so the table shows which it quotes."""
    rows = []
    for method, d_hat, d_over_o in (("paper", 0.7, 0.2), ("ours", 0.9, 0.4)):
        for obj, shift in (("cup", 0.0), ("book", 0.2)):
            rows.append({"experiment": "constrained", "object": obj, "masks_kind": "ideal", "poses_kind": "ideal",
                         "depth": True, "extrinsics": False, "robust": False, "method": method, "iou": 0.9,
                         "depth_mae_cm_unnormalised": d_hat + shift, "depth_mae_cm": d_over_o + shift,
                         "git_commit": "commit-one", **CPU})
    return pd.DataFrame(rows)


def test_runs_of_two_commits_or_computes_are_refused_unless_allowed():
    frame = constrained_rows()
    assert "commit-one" in provenance(frame, allow_mixed=False) and "Some CPU" in provenance(frame, allow_mixed=False)
    mixed = frame.assign(git_commit=["commit-one", "commit-one", "commit-two", "commit-two"])
    with pytest.raises(ObjnerfError, match="2 commits"):
        provenance(mixed, allow_mixed=False)
    assert "commit-one, commit-two" in provenance(mixed, allow_mixed=True) and "allow_mixed" in provenance(mixed, allow_mixed=True)
    other_cpu = frame.assign(compute_kernels=["fused", "reference", "fused", "fused"])
    with pytest.raises(ObjnerfError, match="2 compute records"):
        provenance(other_cpu, allow_mixed=False)
    with pytest.raises(ObjnerfError, match="git_commit"):
        provenance(frame.drop(columns=PROVENANCE[:1]), allow_mixed=True)


def test_table_two_quotes_the_papers_depth_first_and_names_each_method():
    md, tex = table2(constrained_rows())
    cells = {line.split("|")[4].strip(): [c.strip() for c in line.split("|")[5:11]] for line in md.splitlines()
             if line.startswith("| Ideal | True | Ideal |")}
    assert set(cells) == {"paper", "ours"}
    assert cells["paper"][:3] == ["0.80 ± 0.10", "90.00 ± 0.00", "0.30 ± 0.10"]  # D, IoU, D/O: means over the objects
    assert cells["ours"][0] == "1.00 ± 0.10" and cells["ours"][3:5] == ["0.5 ± 0.3", "98 ± 1.5"]  # the paper's own values
    assert "\\hat D" in tex and "paper &" in tex


def test_findings_judge_each_method_apart():
    frame = pd.concat([constrained_rows().assign(experiment="baseline", n_views=100, radius=0.6)])
    text = findings(frame)
    paper, ours = text.split("# Method: ours")
    assert paper.startswith("# Method: the paper's") and "0.80 ± 0.10 (n=2)" in paper and "1.00 ± 0.10 (n=2)" in ours
