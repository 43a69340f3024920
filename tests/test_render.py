"""The render stage, for real: Blender renders tiny scenes and the geometry is checked against
the ground-truth meshes and the table plane."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from objnerf import io
from objnerf.cli import compose
from objnerf.dataset import load_dataset
from objnerf.geometry import pixel_rays, project
from objnerf.mesh import point_triangle_distance, read_mesh
from objnerf.render import shapes
from objnerf.render.cameras import hemisphere_rig
from tests.conftest import REPO, TINY_RENDER, render_once, run_stage

TINY = TINY_RENDER
# The diorama's amodal truth: two training and two test views of 64 x 48, one sample.
AMODAL_VIEWS = ["scene=diorama", "cameras=constrained", "cameras.n_train=2", "cameras.n_test=2",
                "render.width=64", "render.height=48", "render.samples=1", "render.texture_size=64"]


@pytest.fixture(scope="module")
def amodal_diorama(tmp_path_factory) -> Path:
    return render_once(tmp_path_factory, "amodal", *AMODAL_VIEWS)


@pytest.fixture(scope="module")
def realistic_diorama(tmp_path_factory) -> Path:
    """The same views as ``amodal_diorama`` through the camera model."""
    return render_once(tmp_path_factory, "realistic", *AMODAL_VIEWS, "render.realistic=true")


def back_project(dataset, frame, pixels_v, pixels_u):
    depth = io.read_depth(frame.depth_path)[pixels_v, pixels_u]
    intr = dataset.intrinsics
    origins, directions = pixel_rays(frame.gt_transform_matrix, intr.fl_x, intr.fl_y, intr.cx, intr.cy, pixels_u, pixels_v)
    return origins + depth[:, None] * directions, depth


def test_depth_lands_on_the_named_object(diorama: Path):
    dataset = load_dataset(diorama)
    meshes = {obj.id: read_mesh(diorama / "meshes" / f"{obj.name}.ply") for obj in dataset.objects}
    rng = np.random.default_rng(0)
    checked = {obj.id: 0 for obj in dataset.objects}
    for frame in dataset.frames:
        ids = io.read_instances(frame.instance_path)
        for obj_id, mesh in meshes.items():
            v, u = np.nonzero(ids == obj_id)
            if len(v) == 0:
                continue
            pick = rng.choice(len(v), size=min(60, len(v)), replace=False)
            points, depth = back_project(dataset, frame, v[pick], u[pick])
            assert np.all(depth > 0)
            distance = point_triangle_distance(points, mesh.triangles())
            assert distance.max() < 0.002, f"object {obj_id} in {frame.name}: {distance.max() * 1000:.2f} mm off its mesh"
            checked[obj_id] += len(pick)
    assert all(count > 20 for count in checked.values()), checked


def test_table_pixels_lie_on_the_table_plane(diorama: Path):
    dataset = load_dataset(diorama)
    intr = dataset.intrinsics
    half_w, half_d = shapes.TABLE_SIZE[0] / 2 - 0.02, shapes.TABLE_SIZE[1] / 2 - 0.02
    n_checked = 0
    for frame in dataset.frames:
        ids = io.read_instances(frame.instance_path)
        depth = io.read_depth(frame.depth_path)
        v, u = np.nonzero(ids == 0)
        origins, directions = pixel_rays(frame.gt_transform_matrix, intr.fl_x, intr.fl_y, intr.cx, intr.cy, u, v)
        # where each pixel's ray meets z = 0, independently of the renderer
        with np.errstate(divide="ignore", invalid="ignore"):
            z_plane = -origins[:, 2] / directions[:, 2]
        hit = origins + z_plane[:, None] * directions
        on_table = (z_plane > 0) & (np.abs(hit[:, 0]) < half_w) & (np.abs(hit[:, 1]) < half_d)
        points = origins[on_table] + depth[v[on_table], u[on_table], None] * directions[on_table]
        assert on_table.sum() > 100
        assert np.abs(points[:, 2]).max() < 0.001, f"{frame.name}: table pixel {np.abs(points[:, 2]).max() * 1000:.2f} mm off z=0"
        n_checked += on_table.sum()
    assert n_checked > 1000


def test_a_point_seen_twice_has_one_instance_id(diorama: Path):
    dataset = load_dataset(diorama)
    intr = dataset.intrinsics
    agree = total = 0
    frames = dataset.frames
    for a, b in [(0, 1), (1, 2), (0, 3)]:
        ids_a, ids_b = io.read_instances(frames[a].instance_path), io.read_instances(frames[b].instance_path)
        depth_b = io.read_depth(frames[b].depth_path)
        v, u = np.nonzero(ids_a > 0)
        points, _ = back_project(dataset, frames[a], v, u)
        xy, z = project(points, frames[b].gt_transform_matrix, intr.fl_x, intr.fl_y, intr.cx, intr.cy)
        col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
        inside = (z > 0) & (col >= 0) & (col < intr.w) & (row >= 0) & (row < intr.h)
        col, row, z, source_ids = col[inside], row[inside], z[inside], ids_a[v[inside], u[inside]]
        visible = np.abs(depth_b[row, col] - z) < 0.005  # not hidden in view b
        agree += int((ids_b[row, col][visible] == source_ids[visible]).sum())
        total += int(visible.sum())
    assert total > 200
    assert agree / total > 0.98, f"{agree}/{total} reprojected object points keep their id"


def test_outputs_follow_the_contract(diorama: Path):
    dataset = load_dataset(diorama)
    assert [f.split for f in dataset.frames] == ["train"] * 3 + ["test"]
    assert {obj.name for obj in dataset.objects} == {"laptop", "book", "cup", "bluebell"}
    for obj in dataset.objects:
        mesh = read_mesh(diorama / "meshes" / f"{obj.name}.ply")
        np.testing.assert_allclose(mesh.bounds(), obj.aabb_tight, atol=1e-6)  # float32 PLY
        assert np.all(obj.aabb[0] < obj.aabb_tight[0]) and np.all(obj.aabb[1] > obj.aabb_tight[1])
    report = json.loads((diorama / "report.json").read_text())
    assert len(report["seconds_per_frame"]) == len(report["sift_keypoints_per_frame"]) == 4
    assert dataset.provenance[0]["stage"] == "render" and dataset.provenance[0]["config"]["scene"]["kind"] == "diorama"
    seen = set()
    for frame in dataset.frames:
        seen |= set(np.unique(io.read_instances(frame.instance_path)).tolist())
    assert seen == {0, 1, 2, 3, 4}


def test_same_seed_same_cameras_and_instances(diorama: Path, tmp_path: Path):
    again = tmp_path / "again"
    result = run_stage("objnerf.render", f"out_dir={again}", "scene=diorama", "cameras=constrained",
                       "cameras.n_train=3", "cameras.n_test=1", *TINY)
    assert result.returncode == 0, result.stderr
    first, second = load_dataset(diorama), load_dataset(again)
    for a, b in zip(first.frames, second.frames, strict=True):
        np.testing.assert_array_equal(a.transform_matrix, b.transform_matrix)
        np.testing.assert_array_equal(io.read_instances(a.instance_path), io.read_instances(b.instance_path))
        np.testing.assert_array_equal(io.read_depth(a.depth_path), io.read_depth(b.depth_path))


def test_every_test_view_of_the_diorama_has_amodal_truth(amodal_diorama: Path):
    dataset = load_dataset(amodal_diorama)
    ids = {obj.id for obj in dataset.objects}
    assert [f.split for f in dataset.frames] == ["train", "train", "test", "test"]
    for frame in dataset.frames:
        assert set(frame.gt_amodal) == (ids if frame.split == "test" else set()), frame.name
        for obj_id, truth in frame.gt_amodal.items():
            assert truth.mask_path.name == f"{frame.name}_{obj_id}.png" and truth.depth_path.name == f"{frame.name}_{obj_id}.npy"
    report = json.loads((amodal_diorama / "report.json").read_text())
    assert len(report["amodal_seconds_per_test_frame"]) == 2


def test_amodal_truth_holds_the_visible_object_and_what_hides_it(amodal_diorama: Path):
    """Each object alone covers at least what the scene shows of it, at the scene's depth there;
    what it covers beyond that is hidden by another object in front; and somewhere in the test
    views one object does hide another."""
    dataset = load_dataset(amodal_diorama)
    hidden = {obj.id: 0 for obj in dataset.objects}
    for frame in [f for f in dataset.frames if f.split == "test"]:
        ids, depth = io.read_instances(frame.gt_instance_path), io.read_depth(frame.depth_path)
        for obj_id, truth in frame.gt_amodal.items():
            mask, alone = io.read_mask(truth.mask_path), io.read_depth(truth.depth_path)
            visible = ids == obj_id
            assert np.all(mask[visible]), f"{frame.name}: object {obj_id} visible outside its amodal mask"
            np.testing.assert_allclose(alone[visible], depth[visible], atol=1e-4)  # the same rays
            assert np.all(alone[mask] > 0) and np.all(alone[~mask] == 0)
            behind = mask & ~visible
            assert np.all((ids[behind] != 0) & (ids[behind] != obj_id)), "hidden by the room, not by an object"
            assert np.all(depth[behind] < alone[behind]), "the object that hides it is not in front"
            hidden[obj_id] += int(behind.sum())
    assert max(hidden.values()) > 0, f"no object is hidden anywhere in the test views: {hidden}"


@pytest.mark.blender
def test_a_single_object_scene_has_no_amodal_truth(tmp_path: Path):
    out = tmp_path / "single"
    result = run_stage("objnerf.render", f"out_dir={out}", "scene=single", "scene.object=cup", "cameras.n_train=1",
                       "cameras.n_test=1", "render.width=32", "render.height=24", "render.samples=1", "render.texture_size=32")
    assert result.returncode == 0, result.stderr
    assert all(frame.gt_amodal == {} for frame in load_dataset(out).frames)
    assert not (out / "amodal").exists()


RESTORE_CHECK = """
import sys
import numpy as np
from objnerf.cli import compose
from objnerf.render import shapes, stage
from objnerf.render.cameras import constrained_rig, intrinsics_for

cfg = compose("render", ["out_dir=x", "scene=diorama", "cameras=constrained", "render.width=32",
                         "render.height=24", "render.samples=2", "render.texture_size=32"])
objects = shapes.scene_objects("diorama", list(cfg.scene.objects))
centre, _ = stage.scene_centre(objects)
pose = constrained_rig(cfg.cameras, centre, 0).train[0]
scene = stage.blender_scene(objects, intrinsics_for(32, 24, cfg.cameras.fov_x_deg), cfg.render)
before = scene.render(pose, sample_seed=5)
scene.render_alone(pose, [1, 2, 3, 4])
after = scene.render(pose, sample_seed=5)
scene.close()
sys.exit(0 if all(np.array_equal(a, b) for a, b in zip(before, after)) else 1)
"""


def test_the_full_settings_come_back_after_the_amodal_renders():
    result = subprocess.run([sys.executable, "-c", RESTORE_CHECK], cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, "a render after render_alone differs from one before it\n" + result.stderr[-2000:]


def test_realistic_images_only_change_the_colour(amodal_diorama: Path, realistic_diorama: Path):
    ideal, real = load_dataset(amodal_diorama), load_dataset(realistic_diorama)
    for a, b in zip(ideal.frames, real.frames, strict=True):
        np.testing.assert_array_equal(io.read_depth(a.depth_path), io.read_depth(b.depth_path))
        np.testing.assert_array_equal(io.read_instances(a.instance_path), io.read_instances(b.instance_path))
        for obj_id, truth in a.gt_amodal.items():
            np.testing.assert_array_equal(io.read_mask(truth.mask_path), io.read_mask(b.gt_amodal[obj_id].mask_path))
        difference = np.abs(io.read_rgb(a.image_path).astype(int) - io.read_rgb(b.image_path).astype(int))
        assert 0.5 < difference.mean() < 40, f"{a.name}: the realistic image is {difference.mean():.1f} grey levels off"
    report = json.loads((realistic_diorama / "report.json").read_text())["sensor"]
    assert report["realistic"] is True and report["settings"]["full_well"] == 4300
    assert len(report["exposure_gain_per_frame"]) == len(report["blur_px_per_frame"]) == 4
    assert json.loads((amodal_diorama / "report.json").read_text())["sensor"] == {"realistic": False}


def test_hemisphere_views_are_nested_and_test_views_are_new():
    small = compose("render", ["out_dir=x", "cameras.n_train=10", "cameras.n_test=5"]).cameras
    large = compose("render", ["out_dir=x", "cameras.n_train=40", "cameras.n_test=5"]).cameras
    centre = np.array([0.0, 0.0, 0.03])
    rig_small, rig_large = hemisphere_rig(small, centre, seed=3), hemisphere_rig(large, centre, seed=3)
    np.testing.assert_array_equal(rig_small.train, rig_large.train[:10])
    np.testing.assert_array_equal(rig_small.test, rig_large.test)
    eyes_train, eyes_test = rig_large.train[:, :3, 3], rig_large.test[:, :3, 3]
    gaps = np.linalg.norm(eyes_test[:, None] - eyes_train[None], axis=-1)
    assert gaps.min() > 1e-3, "a test view repeats a training view"
    np.testing.assert_allclose(np.linalg.norm(eyes_train - centre, axis=1), small.radius)
    elevation = np.rad2deg(np.arcsin((eyes_train - centre)[:, 2] / small.radius))
    assert elevation.min() >= small.min_elevation_deg - 1e-9 and elevation.max() <= small.max_elevation_deg + 1e-9
    # evenly spread: every view has a neighbour, but none sits on top of another
    nearest = np.sort(np.linalg.norm(eyes_train[:, None] - eyes_train[None], axis=-1), axis=1)[:, 1]
    assert nearest.min() > 0.25 * nearest.mean()
    other_seed = hemisphere_rig(large, centre, seed=4)
    assert not np.allclose(other_seed.train, rig_large.train)


@pytest.mark.parametrize("override, key, allowed", [
    ("scene.object=mug", "scene.object", "cup, laptop, book, bluebell"),
    ("cameras.n_train=0", "cameras.n_train", "at least 1"),
    ("cameras.radius=0.05", "cameras.radius", "use more than"),
    ("render.samples=0", "render.samples", "at least 1"),
    ("render.sensor.vignetting=2", "render.sensor.vignetting", "[0, 1]"),
    ("render.sensor.full_well=0", "render.sensor.full_well", "more than 0"),
])
def test_bad_input_is_one_line(tmp_path: Path, override: str, key: str, allowed: str):
    out = tmp_path / "out"
    result = run_stage("objnerf.render", f"out_dir={out}", *TINY, override)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert key in lines[0] and allowed in lines[0], lines[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unwritable_out_dir(tmp_path: Path):
    (tmp_path / "file").write_text("")
    result = run_stage("objnerf.render", f"out_dir={tmp_path / 'file' / 'out'}", *TINY)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "out_dir" in result.stderr, result.stderr


def test_unknown_key_fails_before_rendering(tmp_path: Path):
    result = run_stage("objnerf.render", f"out_dir={tmp_path / 'out'}", "cameras.raduis=0.6", *TINY)
    assert result.returncode != 0
    assert "raduis" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()
