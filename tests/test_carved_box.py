"""An object's box from its masks alone (``objnerf/ingest/boxes.py``, ``carved_box``): the
visual hull on the analytic scene, with the true masks and with the paper's mask noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from objnerf import io
from objnerf.dataset import load_dataset
from objnerf.ingest.boxes import MaskedView, carved_box, object_box
from objnerf.masks.noise import corrupt_instances
from tests.analytic_scene import CRATE_ID, SPHERE_ID, SceneSpec, write_analytic_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return write_analytic_scene(tmp_path_factory.mktemp("hull") / "scene", SceneSpec(n_train=30, n_test=2, width=96, height=72))


def mask_views(scene: Path, noise_iou: float | None = None) -> list[MaskedView]:
    dataset = load_dataset(scene)
    views = []
    for index, frame in enumerate(dataset.split("train")):
        ids = io.read_instances(frame.instance_path)
        if noise_iou is not None:
            ids = corrupt_instances(ids, [SPHERE_ID, CRATE_ID], noise_iou, 0.02, 20, np.random.default_rng(index))
        views.append(MaskedView(dataset.intrinsics, frame.transform_matrix, ids, None))
    return views


@pytest.mark.parametrize("noise_iou", [None, 0.8])
@pytest.mark.parametrize("name", ["sphere", "crate"])
def test_the_carved_box_encloses_the_object_and_is_not_much_larger(scene, name, noise_iou):
    obj = load_dataset(scene).object_named(name)
    box = object_box(mask_views(scene, noise_iou), obj.id, name, sfm_points=None)
    assert box.source == "masks (visual hull)"
    truth = obj.aabb_tight
    assert np.all(box.tight[0] <= truth[0] + 1e-3) and np.all(box.tight[1] >= truth[1] - 1e-3), (box.tight, truth)
    ratio = (box.tight[1] - box.tight[0]) / (truth[1] - truth[0])
    assert np.all(ratio <= 1.5), ratio
    assert np.all(box.loose[0] < box.tight[0]) and np.all(box.loose[1] > box.tight[1])


def test_an_object_in_too_few_masks_is_a_one_line_error(scene):
    views = mask_views(scene)[:2]
    with pytest.raises(Exception) as caught:
        carved_box(views, SPHERE_ID, "sphere")
    assert "needs 3" in str(caught.value) and "\n" not in str(caught.value)
