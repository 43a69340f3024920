"""The trainer on a scene it has never seen from Blender: a plane, a sphere and a dark box,
ray-cast exactly in numpy (``tests/analytic_scene.py``).

It guards the trainer independently of the render stage. The dark box is the case that once
trained into a half-transparent black fog under the paper's loss (``objnerf/train/engine/losses.py``,
:func:`~objnerf.train.engine.losses.surface_colour_error` says why).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from objnerf import io
from objnerf.cli import compose
from objnerf.dataset import load_dataset
from objnerf.evaluation.run import render_view
from objnerf.train.engine.trainer import Trainer, prepare
from tests.analytic_scene import CRATE, CRATE_ID, LOOK_AT, cast, write_analytic_scene
from tests.conftest import run_stage

pytestmark = pytest.mark.slow  # each trains a field to convergence on the analytic scene


@pytest.fixture(scope="module")
def analytic_scene(tmp_path_factory) -> Path:
    return write_analytic_scene(tmp_path_factory.mktemp("analytic") / "scene")


def test_the_scene_is_what_it_says(analytic_scene):
    """Independent checks of the ray caster: a ray straight down onto the crate's top ends at
    its height, and every view's depth and ids agree with the camera and the boxes."""
    origin = np.array([[0.15, -0.01, 1.0]])
    _, distance, ids = cast(origin, np.array([[0.0, 0.0, -1.0]]), ("sphere", "crate"))
    assert ids[0] == CRATE_ID and distance[0] == pytest.approx(1.0 - CRATE[1, 2])

    dataset = load_dataset(analytic_scene)
    assert [obj.name for obj in dataset.objects] == ["sphere", "crate"]
    for obj in dataset.objects:
        assert np.all(obj.aabb[0] < obj.aabb_tight[0]) and np.all(obj.aabb[1] > obj.aabb_tight[1])
    test = dataset.split("test")
    assert len(dataset.split("train")) == 60 and len(test) == 8
    for frame in test:
        visible = io.read_instances(frame.gt_instance_path) == CRATE_ID
        alone = io.read_mask(frame.gt_amodal[CRATE_ID].mask_path)
        assert alone[visible].all()  # the crate alone covers at least what is visible of it
        depth = io.read_depth(frame.gt_amodal[CRATE_ID].depth_path)
        assert np.all((depth > 0) == alone)
        camera_distance = np.linalg.norm(frame.gt_transform_matrix[:3, 3] - LOOK_AT)
        assert camera_distance == pytest.approx(0.6)
        # the crate lies 0.4 to 0.8 m from a camera 0.6 m from the scene's centre
        assert 0.4 < depth[alone].min() and depth[alone].max() < 0.8


def test_dataset_round_trips_amodal_truth(analytic_scene):
    record = json.loads((analytic_scene / "transforms.json").read_text())["frames"][-1]
    assert record["gt_amodal"][str(CRATE_ID)] == {"mask": f"amodal/0067_{CRATE_ID}.png", "depth": f"amodal/0067_{CRATE_ID}.npy"}


def crate_colour_after(scene: Path, *overrides: str) -> float:
    """Mean rendered colour inside the crate's silhouette after 60 steps of 256 rays."""
    cfg = compose("train", [f"data={scene}", "object=crate", "out_dir=/nonexistent", "train.steps=60",
                            "train.rays_per_step=256", *overrides])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(cfg.train.steps):
        trainer.train_step()
    frame = setup.eval_frames[0]
    view = render_view(trainer.field, trainer.grid, torch.from_numpy(frame.gt_transform_matrix).float(),
                       setup.dataset.intrinsics, setup.step, setup.max_samples, cfg.train.early_stop_transmittance)
    return float(view.colour[io.read_mask(frame.gt_amodal[CRATE_ID].mask_path)].mean())


def test_dark_crate_keeps_its_colour(analytic_scene):
    """The cause, early: under the paper's loss as written (``||e_rgb||_2``) the colour MLP's
    sigmoid saturates to black within 60 steps (below 1/255 everywhere); with the surface-colour
    term it does not."""
    assert crate_colour_after(analytic_scene, "train=paper", "train.rgb_loss=norm") < 1 / 255
    assert crate_colour_after(analytic_scene) > 0.05


@pytest.mark.parametrize("name", ["sphere", "crate"])
def test_every_object_trains(analytic_scene, tmp_path, name):
    """Default settings but a shorter schedule (300 steps of 2048 rays; the full one takes minutes a run): IoU and
    depth MAE on the test views, scored against each object's amodal truth; and its mesh, the
    outer surface (``objnerf/evaluation/extract.py``), against the true one. Raw, the ball's level
    set held its inside too: accuracy 1.07 cm and F-score 0.75 at 1 cm after 800 steps."""
    out = tmp_path / name
    result = run_stage("objnerf.train", f"data={analytic_scene}", f"object={name}", f"out_dir={out}",
                       "train.steps=300", "train.rays_per_step=2048")
    assert result.returncode == 0, result.stderr[-2000:]
    metrics = io.read_json(out / "metrics.json")
    assert metrics["iou"] >= 0.95, metrics
    assert metrics["depth_mae_cm"] <= 1.0, metrics
    assert metrics["accuracy_cm"] <= 0.3 and metrics["fscore_1cm"] >= 0.95, metrics
    assert metrics["mesh_faces"] <= 100_000, metrics
    assert metrics["eval_masked_pixels"] == 0 and set(metrics["eval_truth"].values()) == {"amodal"}
    phases = metrics["phase_seconds"]  # where the job's wall time went, each phase timed
    assert set(phases) == {"startup", "prepare", "train", "image_metrics", "surface_metrics"}, phases
    assert all(seconds > 0 for seconds in phases.values()), phases
    assert phases["train"] >= metrics["train_seconds"], (phases, metrics["train_seconds"])
    # the same renders scored as a capture without amodal truth would be: with the masked
    # region left out within a point of the amodal IoU; counted, the crate loses what the ball hides
    iou = {how: rescored_iou(analytic_scene, out, name, how) for how in ("amodal", "leave_out", "score")}
    assert iou["amodal"] == pytest.approx(metrics["iou"], abs=1e-9)
    assert abs(iou["leave_out"] - iou["amodal"]) <= 0.01, iou
    if name == "crate":
        assert iou["amodal"] - iou["score"] > 0.01, iou


def rescored_iou(dataset_dir: Path, run: Path, name: str, how: str) -> float:
    from objnerf.evaluation.run import RenderedView, occluded_region, pooled_metrics, score_view

    dataset = load_dataset(dataset_dir)
    target = dataset.object_named(name)
    scores = []
    for frame in dataset.split("test"):
        opacity = np.load(run / "renders" / f"{frame.name}_opacity.npy")
        depth = np.load(run / "renders" / f"{frame.name}_depth.npy")
        view = RenderedView(np.zeros(opacity.shape + (3,)), opacity, depth, depth)
        visible = io.read_instances(frame.gt_instance_path) == target.id
        rgb = io.read_rgb(frame.image_path)
        if how == "amodal":
            truth = frame.gt_amodal[target.id]
            scores.append(score_view(view, io.read_mask(truth.mask_path), io.read_depth(truth.depth_path), rgb, 0.5, visible))
        else:
            left_out = occluded_region(dataset, frame, target, frame.transform_matrix) if how == "leave_out" else None
            scores.append(score_view(view, visible, io.read_depth(frame.depth_path), rgb, 0.5, visible, left_out))
    return pooled_metrics(scores)["iou"]


def test_evaluation_scores_against_the_amodal_truth_unless_told_not_to(analytic_scene):
    """``eval.amodal``: the crate's full silhouette where the sphere hides part of it, and the
    visible instance map when switched off (what evaluation scored before amodal truth)."""
    from objnerf.evaluation.run import evaluation_truth

    dataset = load_dataset(analytic_scene)
    crate = dataset.object_named("crate")
    hidden_somewhere = False
    for frame in dataset.split("test"):
        visible = io.read_instances(frame.gt_instance_path) == CRATE_ID
        whole, whole_depth = evaluation_truth(dataset, frame, crate, amodal=True)
        seen, seen_depth = evaluation_truth(dataset, frame, crate, amodal=False)
        np.testing.assert_array_equal(seen, visible)
        np.testing.assert_array_equal(whole, io.read_mask(frame.gt_amodal[CRATE_ID].mask_path))
        np.testing.assert_array_equal(seen_depth, io.read_depth(frame.depth_path))
        hidden_somewhere |= bool((whole & ~visible).any())
        # where the crate is visible, its depth alone is the scene's depth
        np.testing.assert_allclose(whole_depth[visible], seen_depth[visible], atol=1e-5)
    assert hidden_somewhere


def test_test_views_are_rendered_at_their_estimated_pose_unless_told_not_to(analytic_scene):
    import dataclasses

    from objnerf.evaluation.run import view_pose

    frame = load_dataset(analytic_scene).split("test")[0]
    moved = frame.gt_transform_matrix.copy()
    moved[:3, 3] += 0.01
    estimated = dataclasses.replace(frame, transform_matrix=moved)
    cfg = compose("train", ["data=x", "object=crate", "out_dir=y"])
    assert cfg.eval.test_poses == "estimated" and cfg.eval.amodal is True  # the defaults
    np.testing.assert_array_equal(view_pose(cfg, estimated, np.zeros((0, 4, 4)), {}), moved)
    cfg.eval.test_poses = "ground_truth"
    np.testing.assert_array_equal(view_pose(cfg, estimated, np.zeros((0, 4, 4)), {}), frame.gt_transform_matrix)


def test_the_qualitative_panels_of_a_run_without_a_surface(analytic_scene, tmp_path):
    """A run whose field held no surface writes a mesh.ply without triangles (``mesh_faces`` 0):
    the report draws its mesh panel black instead of failing; a run with a mesh draws it."""
    from objnerf.mesh import TriMesh, write_ply
    from objnerf.report.figures import run_panels

    dataset = load_dataset(analytic_scene)
    frame = dataset.split("test")[0]
    corners = np.array([[x, y, z] for x in CRATE[:, 0] for y in CRATE[:, 1] for z in CRATE[:, 2]])
    cube = TriMesh(corners, np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]))
    silhouette = np.full((dataset.intrinsics.h, dataset.intrinsics.w, 3), 255, dtype=np.uint8)  # no crop
    for faces, mesh in ((0, TriMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))), (12, cube)):
        run = tmp_path / f"run{faces}"
        (run / "renders").mkdir(parents=True)
        io.write_rgb(run / "renders" / f"{frame.name}_silhouette.png", silhouette)
        io.write_rgb(run / "renders" / f"{frame.name}_colour.png", silhouette)
        write_ply(run / "mesh.ply", mesh)
        io.write_json(run / "metrics.json", {"config": {"data": str(analytic_scene)}, "mesh_faces": faces})
        name, (colour, _, mesh_panel) = run_panels(tmp_path, run.name)
        assert name == frame.name and mesh_panel.shape == colour.shape
        assert (mesh_panel.max() == 0) == (faces == 0), faces
