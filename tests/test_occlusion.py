"""Scoring without amodal truth: the pixels where another object stands in front are left out,
by the rule training uses for its masked region R_m (``objnerf/evaluation/run.py``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from objnerf import io
from objnerf.dataset import load_dataset
from objnerf.evaluation.run import RenderedView, occluded_region, pooled_metrics, score_view
from objnerf.train.engine.data import frame_regions
from objnerf.train.engine.rays import MASKED
from tests.analytic_scene import CRATE_ID, SPHERE_ID, SceneSpec, write_analytic_scene

SMALL = SceneSpec(n_train=2, n_test=8, width=80, height=60)


@pytest.fixture(scope="module")
def two_objects(tmp_path_factory) -> Path:
    return write_analytic_scene(tmp_path_factory.mktemp("occlusion") / "scene", SMALL)


@pytest.fixture(scope="module")
def ball_alone(tmp_path_factory) -> Path:
    return write_analytic_scene(tmp_path_factory.mktemp("occlusion") / "ball", replace(SMALL, objects=("sphere",)))


def perfect_render(dataset, frame, object_id: int) -> RenderedView:
    """What a perfect NeRF of the object renders: its whole silhouette and depth, as if alone."""
    mask = io.read_mask(frame.gt_amodal[object_id].mask_path)
    depth = io.read_depth(frame.gt_amodal[object_id].depth_path)
    rgb = io.read_rgb(frame.image_path).astype(np.float32) / 255.0
    return RenderedView(colour=rgb, opacity=mask.astype(np.float32), depth_z=depth, depth_z_unnormalised=depth)


def scores(dataset, frame, object_id: int, how: str):
    """A perfect render of the object scored against its amodal truth, the visible mask with
    R_m left out, or the visible mask counting every pixel (today's option ``score``)."""
    target = dataset.object_named("crate" if object_id == CRATE_ID else "sphere")
    view = perfect_render(dataset, frame, object_id)
    visible = io.read_instances(frame.gt_instance_path) == object_id
    rgb = io.read_rgb(frame.image_path)
    if how == "amodal":
        truth = frame.gt_amodal[object_id]
        return score_view(view, io.read_mask(truth.mask_path), io.read_depth(truth.depth_path), rgb, 0.5, visible)
    left_out = occluded_region(dataset, frame, target, frame.transform_matrix) if how == "leave_out" else None
    return score_view(view, visible, io.read_depth(frame.depth_path), rgb, 0.5, visible, left_out)


def test_the_masked_region_is_trainings(two_objects):
    """Evaluation's R_m of every frame is the one training builds for the same object."""
    dataset = load_dataset(two_objects)
    crate = dataset.object_named("crate")
    somewhere = False
    for frame in dataset.frames:
        region = occluded_region(dataset, frame, crate, frame.transform_matrix)
        np.testing.assert_array_equal(region, frame_regions(dataset, frame, crate) == MASKED)
        somewhere |= bool(region.any())
    assert somewhere  # the ball stands in front of the crate in some view


def test_leaving_out_the_masked_region_agrees_with_the_amodal_truth(two_objects):
    """A perfect render of the crate scores IoU 1 against its amodal truth. Against the visible
    mask it loses the part the ball hides, unless R_m is left out."""
    dataset = load_dataset(two_objects)
    frames = dataset.split("test")
    for object_id in (CRATE_ID, SPHERE_ID):
        amodal = pooled_metrics([scores(dataset, f, object_id, "amodal") for f in frames])
        left_out = pooled_metrics([scores(dataset, f, object_id, "leave_out") for f in frames])
        assert amodal["iou"] == pytest.approx(1.0)
        assert abs(left_out["iou"] - amodal["iou"]) <= 0.01, object_id
        assert left_out["depth_mae_cm"] < 1e-4
    counted = pooled_metrics([scores(dataset, f, CRATE_ID, "score") for f in frames])
    assert counted["iou"] < 0.97  # the ball's pixels counted as the crate's false positives


def test_a_frame_without_an_occluder_scores_the_same_bit_for_bit(ball_alone):
    dataset = load_dataset(ball_alone)
    ball = dataset.object_named("sphere")
    for frame in dataset.split("test"):
        assert not occluded_region(dataset, frame, ball, frame.transform_matrix).any()
        assert scores(dataset, frame, SPHERE_ID, "leave_out") == scores(dataset, frame, SPHERE_ID, "score")
