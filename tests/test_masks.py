"""The mask stage: the paper's boundary-patch noise, the GrabCut segmenter and user mask files."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from objnerf import io
from objnerf.dataset import load_dataset
from objnerf.evaluation.image import mask_iou as iou
from objnerf.masks.noise import corrupt_instances
from tests.conftest import run_stage


def touching_objects(seed: int) -> np.ndarray:
    """A 160 x 120 instance map with three objects, two of them touching, one small."""
    rng = np.random.default_rng(seed)
    ids = np.zeros((120, 160), np.uint16)
    cv2.circle(ids, (int(rng.integers(45, 55)), 60), int(rng.integers(22, 30)), 1, thickness=-1)
    cv2.rectangle(ids, (72, int(rng.integers(30, 40))), (130, 95), 2, thickness=-1)  # meets object 1
    cv2.ellipse(ids, (140, 20), (9, 7), 0, 0, 360, 3, thickness=-1)  # ~200 pixels
    return ids


@pytest.mark.parametrize("target", [0.95, 0.9, 0.8, 0.7])
def test_mask_noise_lands_on_the_target_iou(target: float):
    checked = 0
    for seed in range(12):
        truth = touching_objects(seed)
        noisy = corrupt_instances(truth, [1, 2, 3], target, 0.01, 200, np.random.default_rng(seed))
        for obj_id in (1, 2, 3):
            visible = (truth == obj_id).sum()
            value = iou(noisy == obj_id, truth == obj_id)
            if visible >= 200:
                assert abs(value - target) <= 0.01 + 1e-12, f"seed {seed} object {obj_id}: IoU {value:.4f}"
                checked += 1
            else:
                assert value == 1.0, "objects under min_pixels are left as they are"
        # the noise never takes pixels that belong to another object in the truth
        for obj_id in (1, 2, 3):
            grown = (noisy == obj_id) & (truth != obj_id)
            assert not np.any(grown & (truth != 0))
        # and it really is noise: pixels both added and removed, not a clean erosion or dilation
        added = ((noisy != 0) & (truth == 0)).sum()
        removed = ((noisy == 0) & (truth != 0)).sum()
        assert added > 0 and removed > 0
    assert checked >= 24


def test_mask_noise_is_seeded():
    truth = touching_objects(0)
    first = corrupt_instances(truth, [1, 2, 3], 0.8, 0.01, 200, np.random.default_rng(4))
    np.testing.assert_array_equal(first, corrupt_instances(truth, [1, 2, 3], 0.8, 0.01, 200, np.random.default_rng(4)))
    assert not np.array_equal(first, corrupt_instances(truth, [1, 2, 3], 0.8, 0.01, 200, np.random.default_rng(5)))


def test_noise_stage_on_a_render(diorama_sequence: Path, tmp_path: Path):
    out, again = tmp_path / "noisy", tmp_path / "again"
    for folder in (out, again):
        result = run_stage("objnerf.masks", f"in_dir={diorama_sequence}", f"out_dir={folder}", "masks=noise",
                           "masks.target_iou=0.8", "seed=2")
        assert result.returncode == 0, result.stderr
    source, noisy = load_dataset(diorama_sequence), load_dataset(out)
    n_checked = 0
    for a, b, c in zip(source.frames, noisy.frames, load_dataset(again).frames, strict=True):
        assert b.gt_instance_path == a.instance_path and b.image_path == a.image_path
        np.testing.assert_array_equal(b.transform_matrix, a.transform_matrix)
        used = io.read_instances(b.instance_path)
        np.testing.assert_array_equal(used, io.read_instances(c.instance_path))  # same seed, same masks
        truth = io.read_instances(a.instance_path)
        if a.split == "test":
            assert b.instance_path == a.instance_path
            continue
        for obj in source.objects:
            if (truth == obj.id).sum() >= 200:
                assert abs(iou(used == obj.id, truth == obj.id) - 0.8) <= 0.01
                n_checked += 1
    assert n_checked > 30
    report = json.loads((out / "report.json").read_text())
    for name, stats in report["per_object"].items():
        if stats["n_frames"]:
            assert stats["min_iou"] <= stats["mean_iou"] <= stats["max_iou"]


def test_segmenter_finds_the_objects(diorama_sequence: Path, tmp_path: Path):
    out = tmp_path / "segmented"
    result = run_stage("objnerf.masks", f"in_dir={diorama_sequence}", f"out_dir={out}", "masks=segmenter")
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())["per_object"]
    # a real segmenter: clearly better than nothing, clearly worse than the truth
    assert report["laptop"]["mean_iou"] > 0.6 and report["cup"]["mean_iou"] > 0.5, report
    assert all(stats["mean_iou"] < 0.995 for stats in report.values() if stats["n_frames"]), report


def test_mask_files(tiny_dataset: Path, tmp_path: Path):
    masks = tmp_path / "user-masks"
    dataset = load_dataset(tiny_dataset)
    for frame in dataset.split("train"):
        ids = io.read_instances(frame.instance_path).copy()
        ids[0, 0] = 2
        io.write_instances(masks / f"{frame.name}.png", ids)
    out = tmp_path / "out"
    result = run_stage("objnerf.masks", f"in_dir={tiny_dataset}", f"out_dir={out}", "masks=files", f"masks.dir={masks}")
    assert result.returncode == 0, result.stderr
    derived = load_dataset(out)
    for frame in derived.split("train"):
        assert io.read_instances(frame.instance_path)[0, 0] == 2
        assert frame.gt_instance_path != frame.instance_path
    assert derived.split("test")[0].instance_path == dataset.split("test")[0].instance_path


@pytest.mark.parametrize("damage, message", [
    (lambda folder: (folder / "0001.png").unlink(), "0001.png: mask file missing"),
    (lambda folder: io.write_instances(folder / "0000.png", np.zeros((5, 8), np.uint16)), "0000.png: mask is 8x5"),
    (lambda folder: io.write_instances(folder / "0000.png", np.full((6, 8), 9, np.uint16)), "0000.png: instance ids [9]"),
])
def test_bad_mask_files_name_the_file(tiny_dataset: Path, tmp_path: Path, damage, message: str):
    masks = tmp_path / "user-masks"
    for frame in load_dataset(tiny_dataset).split("train"):
        io.write_instances(masks / f"{frame.name}.png", io.read_instances(frame.instance_path))
    damage(masks)
    out = tmp_path / "out"
    result = run_stage("objnerf.masks", f"in_dir={tiny_dataset}", f"out_dir={out}", "masks=files", f"masks.dir={masks}")
    assert result.returncode == 2
    last = result.stderr.strip().splitlines()[-1]
    assert message in last and "Traceback" not in result.stderr, result.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["tiny", "user-masks"]


@pytest.mark.parametrize("override, key", [("masks.target_iou=1.5", "masks.target_iou"), ("masks.target_iou=0", "masks.target_iou")])
def test_bad_noise_config(tiny_dataset: Path, tmp_path: Path, override: str, key: str):
    result = run_stage("objnerf.masks", f"in_dir={tiny_dataset}", f"out_dir={tmp_path / 'out'}", "masks=noise", override)
    assert result.returncode == 2 and result.stderr.strip().startswith(f"error: {key}:"), result.stderr
