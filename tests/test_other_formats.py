"""Captures in formats other tools write (``objnerf/ingest``): NeRF's Blender layout with alpha
masks, Instant-NGP's ``transforms.json``, captures without depth or points, frames with missing
files; each ingests, and the Blender one trains as the same scene in our own format does."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from objnerf import io
from objnerf.dataset import load_dataset
from tests.analytic_scene import SPHERE_ID, SceneSpec, write_analytic_scene, write_blender_capture
from tests.conftest import run_stage
from tests.test_workflow import snakemake

SMALL = SceneSpec(n_train=24, n_test=4, width=80, height=60, objects=("sphere",))
TRAIN = ("train.steps=200", "train.rays_per_step=1024", "eval.mesh.resolution=64", "train.threads=1")


@pytest.fixture(scope="module")
def ball(tmp_path_factory) -> Path:
    return write_analytic_scene(tmp_path_factory.mktemp("formats") / "ball", SMALL)


@pytest.fixture(scope="module")
def blender_capture(ball: Path, tmp_path_factory) -> Path:
    return write_blender_capture(ball, tmp_path_factory.mktemp("formats") / "blender")


def ingest(*args: str):
    return run_stage("objnerf.ingest", *args)


def test_the_blender_layout_ingests_with_alpha_masks_and_a_carved_box(ball: Path, blender_capture: Path, tmp_path: Path):
    out = tmp_path / "data"
    result = ingest("format=blender", f"source={blender_capture}", f"out_dir={out}", "instances=alpha")
    assert result.returncode == 0, result.stderr[-2000:]
    dataset, original = load_dataset(out), load_dataset(ball)
    assert len(dataset.split("train")) == SMALL.n_train and len(dataset.split("test")) == SMALL.n_test  # val left out
    assert dataset.intrinsics.fl_x == pytest.approx(original.intrinsics.fl_x)
    report = io.read_json(out / "report.json")
    assert report["objects"]["object_1"]["from"] == "masks (visual hull)" and "blender_val_frames" in report["capture"]
    truth, box = original.object_named("sphere").aabb_tight, dataset.objects[0].aabb_tight
    assert np.all(box[0] <= truth[0] + 1e-3) and np.all(box[1] >= truth[1] - 1e-3)
    frame = dataset.split("train")[0]
    np.testing.assert_array_equal(io.read_instances(frame.instance_path) == 1,
                                  io.read_instances(original.split("train")[0].instance_path) == SPHERE_ID)
    # the colour over black where the image is transparent
    assert (io.read_rgb(frame.image_path)[io.read_instances(frame.instance_path) == 0] == 0).all()


@pytest.mark.slow
def test_the_blender_layout_trains_as_our_format_does(ball: Path, blender_capture: Path, tmp_path: Path):
    out = tmp_path / "data"
    assert ingest("format=blender", f"source={blender_capture}", f"out_dir={out}", "instances=alpha",
                  f"objects={write_objects(tmp_path, {'1': 'sphere'})}").returncode == 0
    ious = {}
    for label, data in (("ours", ball), ("blender", out)):
        result = run_stage("objnerf.train", f"data={data}", "object=sphere", f"out_dir={tmp_path / label}", "train.depth=false", *TRAIN)
        assert result.returncode == 0, result.stderr[-2000:]
        ious[label] = io.read_json(tmp_path / label / "metrics.json")["iou"]
    assert ious["ours"] >= 0.9 and abs(ious["blender"] - ious["ours"]) <= 0.02, ious


def write_objects(folder: Path, objects: dict) -> Path:
    path = folder / "objects.json"
    path.write_text(json.dumps(objects))
    return path


def nerfstudio_capture(ball: Path, out: Path, **top: object) -> Path:
    """The ball as an Instant-NGP ``transforms.json`` (colmap2nerf's keys, field of view instead
    of focal lengths, no depth, no points), with instance masks beside it."""
    dataset = load_dataset(ball)
    k = dataset.intrinsics
    (out / "images").mkdir(parents=True)
    shutil.copytree(ball / "instances", out / "instances")
    frames = []
    for frame in dataset.frames:
        shutil.copy(frame.image_path, out / "images" / frame.image_path.name)
        frames.append({"file_path": f"images/{frame.image_path.name}", "sharpness": 100.0 + len(frames),
                       "transform_matrix": np.asarray(frame.transform_matrix).tolist()})
    meta = {"camera_angle_x": float(2 * np.arctan(k.w / (2 * k.fl_x))), "w": k.w, "h": k.h,
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "aabb_scale": 4, **top, "frames": frames}
    (out / "transforms.json").write_text(json.dumps(meta))
    return out


def test_an_instant_ngp_capture_without_depth_or_points_ingests_with_a_carved_box(ball: Path, tmp_path: Path):
    capture = nerfstudio_capture(ball, tmp_path / "ngp")
    out = tmp_path / "data"
    result = ingest("format=nerfstudio", f"source={capture}", f"out_dir={out}", f"instances={capture / 'instances'}")
    assert result.returncode == 0, result.stderr[-2000:]
    dataset, original = load_dataset(out), load_dataset(ball)
    assert dataset.intrinsics.fl_x == pytest.approx(original.intrinsics.fl_x) and dataset.intrinsics.cx == pytest.approx(original.intrinsics.cx)  # the image centre
    report = io.read_json(out / "report.json")
    assert report["capture"]["instant_ngp_aabb_scale"]["value"] == 4
    assert report["capture"]["instant_ngp_sharpness"]["min"] == 100.0
    truth, box = original.object_named("sphere").aabb_tight, dataset.objects[0].aabb_tight
    assert report["objects"]["object_1"]["from"] == "masks (visual hull)"
    assert np.all(box[0] <= truth[0] + 1e-3) and np.all(box[1] >= truth[1] - 1e-3)
    assert np.all((box[1] - box[0]) <= 1.5 * (truth[1] - truth[0]))


def test_a_box_in_objects_json_is_used_as_it_is(ball: Path, tmp_path: Path):
    capture = nerfstudio_capture(ball, tmp_path / "ngp")
    given = [[-0.1, -0.1, -0.01], [0.1, 0.1, 0.16]]
    out = tmp_path / "data"
    result = ingest("format=nerfstudio", f"source={capture}", f"out_dir={out}", f"instances={capture / 'instances'}",
                    f"objects={write_objects(tmp_path, {'1': {'name': 'ball', 'aabb': given}})}")
    assert result.returncode == 0, result.stderr[-2000:]
    ball_object = load_dataset(out).object_named("ball")
    np.testing.assert_allclose(ball_object.aabb, given)
    assert io.read_json(out / "report.json")["objects"]["ball"]["from"] == "objects.json"
    bad = ingest("format=nerfstudio", f"source={capture}", f"out_dir={tmp_path / 'bad'}", f"instances={capture / 'instances'}",
                 f"objects={write_objects(tmp_path, {'1': {'name': 'ball', 'aabb': [[0, 0, 0], [0, 1, 1]]}})}")
    assert bad.returncode != 0 and "aabb must be" in bad.stderr and not (tmp_path / "bad").exists()


def test_frames_with_missing_files_are_refused_or_dropped_and_listed(ball: Path, tmp_path: Path):
    capture = nerfstudio_capture(ball, tmp_path / "ngp")
    first, second = sorted((capture / "images").iterdir())[:2]
    first.unlink()  # an image the file lists
    (capture / "instances" / second.name).unlink()  # a mask
    refused = ingest("format=nerfstudio", f"source={capture}", f"out_dir={tmp_path / 'refused'}", f"instances={capture / 'instances'}")
    assert refused.returncode != 0 and "drop_missing=true" in refused.stderr and not (tmp_path / "refused").exists()
    out = tmp_path / "data"
    result = ingest("format=nerfstudio", f"source={capture}", f"out_dir={out}", f"instances={capture / 'instances'}",
                    "drop_missing=true")
    assert result.returncode == 0, result.stderr[-2000:]
    dropped = io.read_json(out / "report.json")["dropped_frames"]
    assert sorted(d["frame"] for d in dropped) == sorted([first.stem, second.stem])
    assert len(load_dataset(out).frames) == SMALL.n_train + SMALL.n_test - 2


@pytest.mark.slow
def test_a_blender_capture_end_to_end_through_the_workflow(blender_capture: Path, tmp_path: Path):
    results = tmp_path / "results"
    result = snakemake("--cores", "2", "user_scene", "--config", f"scene={blender_capture}", "format=blender",
                       "instances=alpha", "background=1,1,1", f"results={results}",
                       "train_overrides=train.steps=40 eval.mesh.resolution=32 train.rays_per_step=512")
    assert result.returncode == 0, result.stderr[-4000:]
    index = (results / "user" / "blender" / "report" / "index.md").read_text()
    assert "| object_1 " in index and "world units: capture" in index
    frame = load_dataset(results / "user" / "blender" / "data").split("train")[0]
    assert (io.read_rgb(frame.image_path)[io.read_instances(frame.instance_path) == 0] == 255).all()  # over white


@pytest.mark.slow
def test_an_instant_ngp_capture_end_to_end_through_the_workflow(ball: Path, tmp_path: Path):
    """No depth, no points, no boxes: the box carved from the masks, then one run and the report."""
    capture = nerfstudio_capture(ball, tmp_path / "ngp")
    results = tmp_path / "results"
    result = snakemake("--cores", "2", "user_scene", "--config", f"scene={capture}", "format=nerfstudio",
                       f"instances={capture / 'instances'}", f"objects={write_objects(tmp_path, {'1': 'ball'})}",
                       f"results={results}", "train_overrides=train.steps=40 eval.mesh.resolution=32 train.rays_per_step=512")
    assert result.returncode == 0, result.stderr[-4000:]
    index = (results / "user" / "ngp" / "report" / "index.md").read_text()
    assert "| ball " in index and "(none: the capture has no depth)" in index
    assert io.read_json(results / "user" / "ngp" / "data" / "report.json")["objects"]["ball"]["from"] == "masks (visual hull)"
