"""Ingest and export: captures written the way COLMAP and nerfstudio write them, the round trip,
and the one-line errors.

The captures here are made from a real render (``cup_close``) by the test's own code following
each tool's documented layout (COLMAP's text model, ``ns-process-data``'s ``transforms.json``),
not by :mod:`objnerf.export`, so that a convention misread on both sides cannot pass.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from objnerf import io
from objnerf.dataset import load_dataset
from objnerf.geometry import pixel_rays, project
from objnerf.ingest.cameras import pinhole_of, resampling_maps
from objnerf.ingest.capture import nerfstudio_camera
from tests.conftest import SMALL_TRAIN, run_stage

OPENCV_DISTORTION = (-0.08, 0.02, 0.002, -0.001)  # k1, k2, p1, p2: a mild barrel lens


def ingest(*args: str):
    return run_stage("objnerf.ingest", *args)


def same_frames(a, b) -> dict:
    by_name = {frame.name: frame for frame in a.frames}
    return {frame.name: (by_name[frame.name], frame) for frame in b.frames}


# ------------------------------------------------------------------------ cameras, against OpenCV


@pytest.mark.parametrize("values", [
    {"camera_model": "OPENCV", "k1": -0.08, "k2": 0.02, "p1": 0.002, "p2": -0.001},
    {"camera_model": "OPENCV", "k1": 0.05, "k2": -0.01, "k3": 0.004, "p1": 0.0, "p2": 0.001},
    {"camera_model": "OPENCV_FISHEYE", "k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": -0.001},
])
def test_resampling_maps_invert_opencvs_lens_models(values: dict):
    """Each target pixel's source position, undistorted by OpenCV's own code, is the target
    pixel's ray again (nerfstudio's keys -> a COLMAP camera -> the maps)."""
    intrinsics = {"fl_x": 120.0, "fl_y": 118.0, "cx": 41.0, "cy": 29.5, "w": 80, "h": 60}
    camera = nerfstudio_camera({**intrinsics, **values}, "test.")
    target = pinhole_of(camera)
    map_x, map_y = resampling_maps(camera, target)
    source = np.stack([map_x, map_y], axis=-1).reshape(-1, 1, 2).astype(np.float64) + 0.5
    K = np.array([[120.0, 0, 41.0], [0, 118.0, 29.5], [0, 0, 1]])
    if values["camera_model"] == "OPENCV_FISHEYE":
        rays = cv2.fisheye.undistortPoints(source, K, np.array([values[k] for k in ("k1", "k2", "k3", "k4")]))
    else:
        dist = np.array([values["k1"], values["k2"], values["p1"], values["p2"], values.get("k3", 0.0)])
        rays = cv2.undistortPointsIter(source, K, dist, None, None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    u, v = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
    expected = np.stack([(u - 41.0) / 120.0, (v - 29.5) / 118.0], axis=-1).reshape(-1, 1, 2)
    assert np.abs(rays - expected).max() < 1e-5


def test_nerfstudio_k4_and_unknown_models_are_refused():
    base = {"fl_x": 50.0, "fl_y": 50.0, "cx": 20.0, "cy": 15.0, "w": 40, "h": 30}
    with pytest.raises(Exception, match="k4"):
        nerfstudio_camera({**base, "k4": 0.01}, "t.")
    with pytest.raises(Exception, match="EQUIRECTANGULAR"):
        nerfstudio_camera({**base, "camera_model": "EQUIRECTANGULAR"}, "t.")


# ------------------------------------------------------------------ captures in the tools' layouts


def distort_into(image: np.ndarray, dist: tuple, K: np.ndarray, nearest: bool) -> np.ndarray:
    """What a lens with OpenCV distortion ``dist`` would have taken of the pinhole ``image``:
    each distorted pixel reads the pinhole pixel of its undistorted ray (OpenCV's code)."""
    h, w = image.shape[:2]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, np.array(dist)).reshape(h, w, 2)
    map_x = (K[0, 0] * rays[..., 0] + K[0, 2] - 0.5).astype(np.float32)
    map_y = (K[1, 1] * rays[..., 1] + K[1, 2] - 0.5).astype(np.float32)
    return cv2.remap(image, map_x, map_y, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def surface_points(dataset, per_view: int = 150) -> np.ndarray:
    """Points of the scene's surfaces from the true depth of each training view."""
    rng = np.random.default_rng(1)
    k = dataset.intrinsics
    points = []
    for frame in dataset.split("train"):
        depth = io.read_depth(frame.depth_path)
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(v), per_view, replace=False)
        origins, directions = pixel_rays(frame.gt_transform_matrix, k.fl_x, k.fl_y, k.cx, k.cy, u[pick], v[pick])
        points.append(origins + depth[v[pick], u[pick], None] * directions)
    return np.concatenate(points)


def write_colmap_text_capture(dataset, out: Path, dist: tuple) -> None:
    """A COLMAP capture as COLMAP's mapper and ``model_converter --output_type TXT`` leave it:
    ``images/``, ``sparse/0/{cameras,images,points3D}.txt`` with world-to-camera quaternions
    (QW QX QY QZ) in OpenCV axes and points whose tracks name the images that see them."""
    k = dataset.intrinsics
    K = k.matrix()
    (out / "images").mkdir(parents=True)
    (out / "instances").mkdir()
    model = out / "sparse" / "0"
    model.mkdir(parents=True)
    points = surface_points(dataset)
    observations: dict[int, list[tuple[float, float, int]]] = {}
    tracks: list[list[tuple[int, int]]] = [[] for _ in points]
    for image_id, frame in enumerate(dataset.frames, start=1):
        cv2.imwrite(str(out / "images" / f"{frame.name}.jpg"), distort_into(io.read_rgb(frame.image_path)[:, :, ::-1], dist, K, False))
        io.write_instances(out / "instances" / f"{frame.name}.png", distort_into(io.read_instances(frame.instance_path), dist, K, True))
        pixels, z = project(points, frame.gt_transform_matrix, k.fl_x, k.fl_y, k.cx, k.cy)
        depth = io.read_depth(frame.depth_path)
        col, row = np.clip(pixels.astype(int), 0, [k.w - 1, k.h - 1]).T
        visible = (z > 0) & np.all((pixels >= 0) & (pixels < [k.w, k.h]), axis=1) & (np.abs(depth[row, col] - z) < 0.01)
        observations[image_id] = []
        for index in np.flatnonzero(visible):
            tracks[index].append((image_id, len(observations[image_id])))
            observations[image_id].append((*pixels[index], index + 1))
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             "# Number of cameras: 1", f"1 OPENCV {k.w} {k.h} {k.fl_x} {k.fl_y} {k.cx} {k.cy} " + " ".join(map(str, dist))]
    (model / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(dataset.frames)}"]
    for image_id, frame in enumerate(dataset.frames, start=1):
        cam_from_world = np.linalg.inv(frame.gt_transform_matrix @ np.diag([1.0, -1.0, -1.0, 1.0]))
        qx, qy, qz, qw = Rotation.from_matrix(cam_from_world[:3, :3]).as_quat()
        tx, ty, tz = cam_from_world[:3, 3]
        lines.append(f"{image_id} {qw} {qx} {qy} {qz} {tx} {ty} {tz} 1 {frame.name}.jpg")
        lines.append(" ".join(f"{x} {y} {pid if len(tracks[pid - 1]) >= 2 else -1}" for x, y, pid in observations[image_id]))
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for index, (point, track) in enumerate(zip(points, tracks), start=1):
        if len(track) >= 2:
            lines.append(f"{index} {point[0]} {point[1]} {point[2]} 128 128 128 0.5 " + " ".join(f"{i} {j}" for i, j in track))
    (model / "points3D.txt").write_text("\n".join(lines) + "\n")


def test_a_distorted_colmap_text_capture_without_depth(cup_close: Path, tmp_path: Path):
    """JPEG images through an OPENCV lens, a text model, no depth: ingest undistorts back to the
    render's pinhole camera and finds the box from the SfM points that land in the masks."""
    truth = load_dataset(cup_close)
    capture = tmp_path / "capture"
    write_colmap_text_capture(truth, capture, OPENCV_DISTORTION)
    (capture / "objects.json").write_text(json.dumps({"1": "cup"}))
    out = tmp_path / "data"
    result = ingest("format=colmap", f"source={capture}", f"out_dir={out}", f"instances={capture / 'instances'}",
                    f"objects={capture / 'objects.json'}")
    assert result.returncode == 0, result.stderr[-2000:]
    data = load_dataset(out)
    report = json.loads((out / "report.json").read_text())
    assert data.intrinsics == truth.intrinsics and report["resampled_frames"] == len(truth.frames)
    assert report["scale"]["world_units"].startswith("capture") and all(f.depth_path is None for f in data.frames)
    for original, ingested in same_frames(truth, data).values():
        assert np.abs(ingested.transform_matrix - original.gt_transform_matrix).max() < 1e-6
        a, b = io.read_instances(original.instance_path) == 1, io.read_instances(ingested.instance_path) == 1
        assert (a & b).sum() / (a | b).sum() > 0.9  # nearest neighbour twice moves edges by a pixel at most
    assert [f.split for f in data.frames] == ["test" if i % 8 == 0 else "train" for i in range(len(data.frames))]
    box, true_box = data.object_named("cup").aabb, truth.object_named("cup").aabb_tight
    assert np.all(box[0] <= true_box[0] + 0.01) and np.all(box[1] >= true_box[1] - 0.01), (box, true_box)
    assert np.all(box[1] - box[0] < 2.5 * (true_box[1] - true_box[0])), (box, true_box)


def write_nerfstudio_capture(dataset, out: Path) -> None:
    """A capture as ``ns-process-data`` writes it: ``transforms.json`` with OpenGL camera-to-world
    ``transform_matrix``, ``applied_transform``, per-frame intrinsics, 16-bit millimetre depth
    PNGs under ``depth_file_path`` (nerfstudio reads them with its default scale 0.001), frames
    in no particular order."""
    k = dataset.intrinsics
    (out / "images").mkdir(parents=True)
    (out / "depths").mkdir()
    (out / "masks").mkdir()
    frames = []
    for index, frame in enumerate(dataset.frames):
        name = f"frame_{index + 1:05d}"
        shutil.copyfile(frame.image_path, out / "images" / f"{name}.png")
        millimetres = np.round(io.read_depth(frame.depth_path) * 1000).astype(np.uint16)
        cv2.imwrite(str(out / "depths" / f"{name}.png"), millimetres)
        shutil.copyfile(frame.instance_path, out / "masks" / f"{name}.png")
        frames.append({"file_path": f"images/{name}.png", "depth_file_path": f"depths/{name}.png",
                       "transform_matrix": frame.gt_transform_matrix.tolist(), "colmap_im_id": index + 1,
                       "fl_x": k.fl_x, "fl_y": k.fl_y, "cx": k.cx, "cy": k.cy, "w": k.w, "h": k.h})
    meta = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames[::-1],
            "applied_transform": [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-0.0, -1.0, -0.0, -0.0]]}
    (out / "transforms.json").write_text(json.dumps(meta, indent=4))


def test_a_nerfstudio_capture_with_millimetre_depth(cup_close: Path, tmp_path: Path):
    truth = load_dataset(cup_close)
    capture = tmp_path / "capture"
    write_nerfstudio_capture(truth, capture)
    out = tmp_path / "data"
    result = ingest("format=nerfstudio", f"source={capture}", f"out_dir={out}", f"instances={capture / 'masks'}")
    assert result.returncode == 0, result.stderr[-2000:]
    data = load_dataset(out)
    report = json.loads((out / "report.json").read_text())
    assert report["depth_scale"] == 0.001 and report["scale"]["world_units"] == "metres" and not report["scale"]["rescaled"]
    assert [f.name for f in data.frames] == [f"frame_{i + 1:05d}" for i in range(len(truth.frames))]  # sorted, as nerfstudio does
    assert data.object_named("object_1").id == 1
    for original, ingested in zip(truth.frames, data.frames):
        assert np.array_equal(ingested.transform_matrix, original.gt_transform_matrix)
        assert np.abs(io.read_depth(ingested.depth_path) - io.read_depth(original.depth_path)).max() <= 0.0005 + 1e-6
        assert np.array_equal(io.read_rgb(ingested.image_path), io.read_rgb(original.image_path))
    box, true_box = data.objects[0].aabb_tight, truth.objects[0].aabb_tight
    assert np.abs(box - true_box)[:, :2].max() < 0.005 and np.abs(box - true_box).max() < 0.01, (box, true_box)


def test_the_scale_comes_from_the_depth(cup_close: Path, tmp_path: Path):
    """A COLMAP model at 0.37 times the world's size (and moved), with metric depth: ingest
    rescales it by 1 / 0.37, so camera-to-camera distances are the render's again."""
    import pycolmap

    export = tmp_path / "export"
    assert run_stage("objnerf.export", "format=colmap", f"in_dir={cup_close}", f"out_dir={export}").returncode == 0
    model = pycolmap.Reconstruction(str(export / "sparse" / "0"))
    model.transform(pycolmap.Sim3d(0.37, pycolmap.Rotation3d(np.eye(3)), np.array([0.5, -0.2, 0.1])))
    model.write(str(export / "sparse" / "0"))
    out = tmp_path / "data"
    result = ingest("format=colmap", f"source={export}", f"out_dir={out}", f"instances={export / 'instances'}",
                    f"depths={export / 'depth'}", "depth_scale=0.001")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())["scale"]
    assert report["rescaled"] and abs(report["metres_per_capture_unit"] * 0.37 - 1) < 0.003, report
    truth, data = load_dataset(cup_close), load_dataset(out)
    centres = lambda d: np.array([f.transform_matrix[:3, 3] for f in sorted(d.frames, key=lambda f: f.name)])
    distances = lambda c: np.linalg.norm(c[:, None] - c[None], axis=-1)
    assert np.abs(distances(centres(data)) - distances(centres(truth))).max() < 0.002
    assert "rescaled by 2.70" in result.stdout


# ------------------------------------------------------------------------------- the round trip


@pytest.fixture(scope="module")
def exported(cup_close: Path, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("export")
    for fmt in ("colmap", "nerfstudio"):
        result = run_stage("objnerf.export", f"format={fmt}", f"in_dir={cup_close}", f"out_dir={root / fmt}")
        assert result.returncode == 0, result.stderr[-2000:]
    return {"colmap": root / "colmap", "nerfstudio": root / "nerfstudio"}


def test_exports_are_what_the_tools_read(exported: dict[str, Path], cup_close: Path):
    import pycolmap

    truth = load_dataset(cup_close)
    model = pycolmap.Reconstruction(str(exported["colmap"] / "sparse" / "0"))
    assert model.num_reg_images() == len(truth.frames) and model.num_points3D() > 0
    for original in truth.frames:
        image = model.find_image_with_name(f"{original.name}.png")
        centre = image.projection_center()  # COLMAP's own idea of where the camera is
        assert np.allclose(centre, original.transform_matrix[:3, 3], atol=1e-9)
        assert np.allclose(image.viewing_direction(), -original.transform_matrix[:3, 2], atol=1e-9)
    meta = json.loads((exported["nerfstudio"] / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and len(meta["frames"]) == len(truth.frames)
    assert sorted(meta["val_filenames"]) == sorted(f"images/{f.name}.png" for f in truth.split("test"))
    depth = cv2.imread(str(exported["nerfstudio"] / meta["frames"][0]["depth_file_path"]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and abs(depth.max() * 0.001 - io.read_depth(truth.frames[0].depth_path).max()) < 0.001


def ingest_export(exported: dict[str, Path], fmt: str, out: Path) -> Path:
    source = exported[fmt]
    args = [f"format={fmt}", f"source={source}", f"out_dir={out}", f"instances={source / 'instances'}",
            f"objects={source / 'objects.json'}"]
    if fmt == "colmap":
        args += [f"depths={source / 'depth'}", "depth_scale=0.001", f"test_list={source / 'test.txt'}"]
    result = ingest(*args)
    assert result.returncode == 0, result.stderr[-2000:]
    return out


@pytest.mark.parametrize("fmt", ["colmap", "nerfstudio"])
def test_the_round_trip_keeps_the_dataset(exported: dict[str, Path], cup_close: Path, tmp_path: Path, fmt: str):
    truth, data = load_dataset(cup_close), load_dataset(ingest_export(exported, fmt, tmp_path / "data"))
    assert data.intrinsics == truth.intrinsics and [o.name for o in data.objects] == ["cup"]
    pairs = same_frames(truth, data)
    assert len(pairs) == len(truth.frames)
    for original, ingested in pairs.values():
        assert ingested.split == original.split
        assert np.abs(ingested.transform_matrix - original.transform_matrix).max() < 1e-9
        assert np.array_equal(io.read_instances(ingested.instance_path), io.read_instances(original.instance_path))
        assert np.abs(io.read_depth(ingested.depth_path) - io.read_depth(original.depth_path)).max() <= 0.0005 + 1e-6


@pytest.mark.slow
def test_training_on_the_round_trip_matches_training_on_the_render(exported: dict[str, Path], cup_close: Path, tmp_path: Path):
    """The same run on the render and on its COLMAP round trip: both meet the overfit test's bars,
    and their metrics differ by no more than the box (found, not given) explains."""
    data = ingest_export(exported, "colmap", tmp_path / "data")
    metrics = {}
    for name, source in (("render", cup_close), ("round trip", data)):
        out = tmp_path / name.replace(" ", "_")
        result = run_stage("objnerf.train", f"data={source}", "object=cup", f"out_dir={out}", "train.steps=150",
                           "eval.split=train", "train.threads=1", "eval.mesh.resolution=32", *SMALL_TRAIN)
        assert result.returncode == 0, result.stderr[-2000:]
        metrics[name] = json.loads((out / "metrics.json").read_text())
    for m in metrics.values():
        assert m["iou"] > 0.9 and m["depth_mae_cm"] < 3.0, metrics
    assert abs(metrics["render"]["iou"] - metrics["round trip"]["iou"]) < 0.03, metrics
    assert abs(metrics["render"]["depth_mae_cm"] - metrics["round trip"]["depth_mae_cm"]) < 0.5, metrics


# ------------------------------------------------------------------------------------ bad input


def test_a_stray_mask_pixel_on_the_far_wall_does_not_swell_the_box(exported: dict[str, Path], tmp_path: Path):
    source = tmp_path / "capture"
    shutil.copytree(exported["colmap"], source)
    clean = load_dataset(ingest_export({"colmap": source}, "colmap", tmp_path / "clean")).objects[0]
    for name in ("0001", "0003"):
        ids = io.read_instances(source / "instances" / f"{name}.png")
        depth = cv2.imread(str(source / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        far = np.unravel_index(np.argmax(np.where(ids == 0, depth, 0)), ids.shape)  # the farthest background pixel
        ids[far] = 1
        io.write_instances(source / "instances" / f"{name}.png", ids)
    stray = load_dataset(ingest_export({"colmap": source}, "colmap", tmp_path / "stray")).objects[0]
    assert np.abs(stray.aabb - clean.aabb).max() < 0.002, (stray.aabb, clean.aabb)


def break_capture(capture: Path, how: str) -> list[str]:
    """Damage a copy of the exported COLMAP capture; returns the extra ingest arguments."""
    if how == "mask of the wrong size":
        io.write_instances(capture / "instances" / "0003.png", np.zeros((10, 12), np.uint16))
    elif how == "image with no mask":
        (capture / "instances" / "0004.png").unlink()
    elif how == "model names an image that is not there":
        (capture / "images" / "0002.png").rename(capture / "images" / "renamed.png")
    elif how == "depth with no scale":
        return [f"depths={capture / 'depth'}"]
    elif how == "objects.json names an id no mask has":
        (capture / "objects.json").write_text(json.dumps({"1": "cup", "7": "ball"}))
    return [f"depths={capture / 'depth'}", "depth_scale=0.001"]


@pytest.mark.parametrize("how, expected", [
    ("mask of the wrong size", "0003.png: mask is 12x10, its image is 64x48"),
    ("image with no mask", "image has no mask"),
    ("model names an image that is not there", "the model and the folder do not match"),
    ("depth with no scale", "depth_scale: depths= needs depth_scale="),
    ("objects.json names an id no mask has", "'ball' (id 7) appear in no mask"),
])
def test_bad_captures_are_one_line_errors_and_write_nothing(exported: dict[str, Path], tmp_path: Path, how: str, expected: str):
    capture = tmp_path / "capture"
    shutil.copytree(exported["colmap"], capture)
    extra = break_capture(capture, how)
    out = tmp_path / "data"
    result = ingest("format=colmap", f"source={capture}", f"out_dir={out}", f"instances={capture / 'instances'}",
                    f"objects={capture / 'objects.json'}", *extra)
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and expected in lines[-1], lines[-3:]
    assert not any("Traceback" in line for line in lines)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture"]  # no out_dir, no staging left
