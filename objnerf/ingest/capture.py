"""Read a COLMAP model, a nerfstudio (or Instant-NGP) ``transforms.json`` or NeRF's Blender layout
into one convention.

Both readers give a :class:`Capture`: per image, its file, its camera (a ``pycolmap.Camera``, so
that every distortion model COLMAP knows is handled by COLMAP's own code) and its
camera-to-world pose in the OpenGL axes of docs/interface.md (looks down -Z, +Y up).

- COLMAP stores ``cam_from_world`` (world-to-camera) in OpenCV axes (looks down +Z, +Y down):
  ``c2w = inverse(cam_from_world)`` with its Y and Z columns negated.
- NeRF's Blender layout (``transforms_train.json``, ``_val``, ``_test``) stores the same OpenGL
  camera-to-world matrices, one field of view ``camera_angle_x`` for every frame, and RGBA images
  whose alpha is the object's mask (``instances=alpha``).
- nerfstudio stores ``transform_matrix``, already camera-to-world in OpenGL axes, in the world of
  the file; ``ns-process-data`` has applied ``applied_transform`` (COLMAP's world to the file's)
  to the poses and to the ``ply_file_path`` points alike, so both are used as they are and the
  transform is only recorded. Its dataparser sorts frames by file name and reads depth in
  millimetres unless told otherwise (``depth_unit_scale_factor = 1e-3``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from objnerf import io
from objnerf.errors import ObjnerfError
from objnerf.geometry import rigid_transform_problem

NERFSTUDIO_DEPTH_SCALE = 1e-3  # nerfstudio's dataparser default: depth files hold millimetres
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # flips a camera's Y and Z axes (right-multiplied)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


@dataclass
class CaptureFrame:
    """One image of a capture. ``name`` (the image's stem) names its instance map, its depth map
    and the files ingest writes for it."""

    name: str
    image_path: Path
    camera: Any  # pycolmap.Camera: size, intrinsics and distortion of this image
    c2w: np.ndarray  # 4 x 4, camera-to-world, OpenGL axes
    depth_path: Path | None = None
    observed: np.ndarray | None = None  # indices into Capture.points of what this image observed


@dataclass
class Capture:
    frames: list[CaptureFrame]
    points: np.ndarray | None = None  # N x 3 structure-from-motion points in the same world
    test_names: set[str] | None = None  # the frames the capture itself holds out, where it says
    depth_scale: float | None = None  # the format's own factor from depth-file values to metres
    notes: dict[str, Any] = field(default_factory=dict)  # what the reader found, for report.json
    dropped: list[dict[str, str]] = field(default_factory=list)  # drop_missing=true: {"frame", "missing"}


def unique_names(frames: list[CaptureFrame], where: Path) -> None:
    seen: dict[str, Path] = {}
    for frame in frames:
        if frame.name in seen:
            raise ObjnerfError(where, f"images {seen[frame.name]} and {frame.image_path} have the same "
                               f"name {frame.name!r}: instance maps and depth are matched by name")
        seen[frame.name] = frame.image_path


# --------------------------------------------------------------------------------------------- COLMAP


def colmap_model_dir(source: Path) -> Path:
    """``source/sparse/0`` (what COLMAP's mapper writes), or ``source/sparse`` if the model is there."""
    for candidate in (source / "sparse" / "0", source / "sparse"):
        for ext in ("bin", "txt"):
            if (candidate / f"cameras.{ext}").is_file() and (candidate / f"images.{ext}").is_file():
                return candidate
    raise ObjnerfError(source / "sparse" / "0", "no COLMAP model here (cameras.bin and images.bin, or "
                       "cameras.txt and images.txt)")


def read_colmap(source: Path, drop_missing: bool = False) -> Capture:
    """The registered images of the COLMAP model in ``source/sparse/0`` with ``source/images``;
    ``drop_missing``: images the model names but the folder lacks are dropped (and listed), not refused."""
    import pycolmap

    model_dir = colmap_model_dir(source)
    try:
        model = pycolmap.Reconstruction(str(model_dir))
    except Exception as err:  # pycolmap raises plain RuntimeErrors on malformed files
        raise ObjnerfError(model_dir, f"cannot be read as a COLMAP model: {str(err).splitlines()[0]}") from None
    image_dir = source / "images"
    if not image_dir.is_dir():
        raise ObjnerfError(image_dir, "folder not found (a COLMAP capture keeps its images in images/)")
    point_ids = sorted(model.points3D)
    point_index = {point_id: index for index, point_id in enumerate(point_ids)}
    frames, missing = [], []
    for image in sorted(model.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        path = image_dir / image.name
        if not path.is_file():
            missing.append(image.name)
            continue
        world_to_camera = np.eye(4)
        world_to_camera[:3] = image.cam_from_world().matrix()
        c2w = np.linalg.inv(world_to_camera) @ OPENCV_TO_OPENGL
        observed = np.array(sorted(point_index[p.point3D_id] for p in image.points2D if p.has_point3D()), dtype=np.int64)
        frames.append(CaptureFrame(Path(image.name).stem, path, model.cameras[image.camera_id], c2w, observed=observed))
    if missing and not drop_missing:
        raise ObjnerfError(model_dir, f"{len(missing)} of the model's images are not in {image_dir} "
                           f"(first: {missing[0]!r}): the model and the folder do not match (drop_missing=true drops them)")
    if not frames:
        raise ObjnerfError(model_dir, "the model registers no image")
    unique_names(frames, model_dir)
    registered = {frame.image_path.name for frame in frames}
    unregistered = sorted(p.name for p in image_dir.iterdir() if p.suffix in IMAGE_SUFFIXES and p.name not in registered)
    points = np.array([model.points3D[i].xyz for i in point_ids], dtype=np.float64).reshape(-1, 3)
    if not any(len(frame.observed) for frame in frames):  # points without tracks: visibility unknown
        for frame in frames:
            frame.observed = None
    return Capture(frames, points=points if len(points) else None,
                   notes={"model": str(model_dir), "unregistered_images": unregistered},
                   dropped=[{"frame": Path(name).stem, "missing": str(image_dir / name)} for name in missing])


# ----------------------------------------------------------------------------------------- nerfstudio


def nerfstudio_camera(values: dict[str, Any], where: str) -> Any:
    """The ``pycolmap.Camera`` of nerfstudio's intrinsics keys (``fl_x``, ..., ``k1``..``k4``,
    ``p1``, ``p2``, ``camera_model``).

    nerfstudio's perspective distortion is OpenCV's (``k1``, ``k2``, ``k3`` radial, ``p1``,
    ``p2`` tangential) plus an r^8 term ``k4`` that no COLMAP model has; its ``OPENCV_FISHEYE``
    is OpenCV's fisheye model with ``k1``..``k4``.
    """
    import pycolmap

    def number(key: str, default: float | None = None) -> float:
        value = values.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ObjnerfError(f"{where}{key}", "missing" if value is None else f"must be a finite number, got {value!r}")
        return float(value)

    model = values.get("camera_model", "OPENCV")
    width, height = int(number("w")), int(number("h"))
    fx, fy, cx, cy = number("fl_x"), number("fl_y"), number("cx"), number("cy")
    if min(width, height, fx, fy) <= 0:
        raise ObjnerfError(where.rstrip("."), f"w, h, fl_x and fl_y must be positive, got {width}, {height}, {fx}, {fy}")
    k1, k2, k3, k4, p1, p2 = (number(k, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2"))
    if model == "OPENCV_FISHEYE":
        return pycolmap.Camera(model="OPENCV_FISHEYE", width=width, height=height, params=[fx, fy, cx, cy, k1, k2, k3, k4])
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "PERSPECTIVE"):
        raise ObjnerfError(f"{where}camera_model", f"{model!r} is not supported (OPENCV, OPENCV_FISHEYE or a pinhole)")
    if k4 != 0:
        raise ObjnerfError(f"{where}k4", "nerfstudio's r^8 radial term has no COLMAP or OpenCV model; undistort first")
    if k3 != 0:
        return pycolmap.Camera(model="FULL_OPENCV", width=width, height=height,
                               params=[fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0])
    return pycolmap.Camera(model="OPENCV", width=width, height=height, params=[fx, fy, cx, cy, k1, k2, p1, p2])


INTRINSIC_KEYS = ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h")
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


NGP_ANGLE_KEYS = {"fl_x": ("camera_angle_x", "w"), "fl_y": ("camera_angle_y", "h")}


def frame_intrinsics(meta: dict, frame: dict) -> dict[str, Any]:
    """nerfstudio's rule: a key at the top of the file holds for every frame; a key missing there
    is read per frame. The distortion keys go together: any of them at the top fixes them all.

    Instant-NGP's files (``colmap2nerf.py``) differ in three ways, read here: a focal length may
    be given only as a field of view, ``camera_angle_x`` (``fl_x = w / (2 tan(angle / 2))``, and
    ``camera_angle_y`` for ``fl_y``; without it ``fl_y = fl_x``); ``cx``, ``cy`` default to the
    image centre; and ``is_fisheye: true`` is OpenCV's fisheye model."""
    values = {k: meta[k] if k in meta else frame.get(k) for k in INTRINSIC_KEYS}
    source = meta if any(k in meta for k in DISTORTION_KEYS) else frame
    values.update({k: source[k] for k in DISTORTION_KEYS if k in source})
    for key, (angle_key, size_key) in NGP_ANGLE_KEYS.items():
        angle = meta.get(angle_key, frame.get(angle_key))
        if values[key] is None and isinstance(angle, (int, float)) and isinstance(values[size_key], (int, float)) and 0 < angle < math.pi:
            values[key] = values[size_key] / (2.0 * math.tan(angle / 2.0))
    if values["fl_y"] is None and values["fl_x"] is not None and "camera_angle_y" not in meta:
        values["fl_y"] = values["fl_x"]
    for key, size_key in (("cx", "w"), ("cy", "h")):
        if values[key] is None and isinstance(values[size_key], (int, float)):
            values[key] = values[size_key] / 2.0
    if values["camera_model"] is None and meta.get("is_fisheye", frame.get("is_fisheye")) is True:
        values["camera_model"] = "OPENCV_FISHEYE"
    return {k: v for k, v in values.items() if v is not None}


def frame_pose(raw: dict, where: str) -> np.ndarray:
    """A frame's ``transform_matrix`` (4 x 4, or 3 x 4 with the last row implied), checked rigid."""
    try:
        pose = np.array(raw.get("transform_matrix"), dtype=np.float64)
    except (TypeError, ValueError):
        pose = np.zeros(0)
    if pose.shape == (3, 4):
        pose = np.vstack([pose, [0.0, 0.0, 0.0, 1.0]])
    problem = "must be a 4x4 matrix of numbers" if pose.shape != (4, 4) else rigid_transform_problem(pose)
    if problem:
        raise ObjnerfError(f"{where}transform_matrix", problem)
    return pose


def read_nerfstudio(source: Path, drop_missing: bool = False) -> Capture:
    """The frames of ``source/transforms.json`` (or of ``source`` when it is the JSON file);
    ``drop_missing``: frames whose image is missing are dropped (and listed), not refused."""
    file = source if source.suffix == ".json" else source / "transforms.json"
    if not file.is_file():
        raise ObjnerfError(file, "file not found (a nerfstudio capture is a folder with transforms.json)")
    meta = io.read_json(file)
    root = file.parent
    raw_frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(raw_frames, list) or not raw_frames:
        raise ObjnerfError(f"{file}: frames", "must be a non-empty list")
    with_depth = sum("depth_file_path" in f for f in raw_frames if isinstance(f, dict))
    if with_depth not in (0, len(raw_frames)):
        raise ObjnerfError(f"{file}: frames", f"{with_depth} of {len(raw_frames)} frames have depth_file_path: all or none must")
    frames, dropped = [], []
    for index, raw in enumerate(raw_frames):
        where = f"{file}: frames[{index}]."
        if not isinstance(raw, dict) or not isinstance(raw.get("file_path"), str):
            raise ObjnerfError(f"{where}file_path", "missing (each frame names its image)")
        image = root / raw["file_path"]
        if not image.is_file() and drop_missing:
            dropped.append({"frame": image.stem, "missing": str(image)})
            continue
        if not image.is_file():
            raise ObjnerfError(f"{where}file_path", f"file not found: {image} (drop_missing=true drops such frames)")
        pose = frame_pose(raw, where)
        depth = root / raw["depth_file_path"] if "depth_file_path" in raw else None
        frames.append(CaptureFrame(image.stem, image, nerfstudio_camera(frame_intrinsics(meta, raw), where), pose, depth))
    frames.sort(key=lambda f: str(f.image_path))
    unique_names(frames, file)
    held_out = [Path(name).stem for key in ("val_filenames", "test_filenames") for name in meta.get(key, [])]
    points = None
    if "ply_file_path" in meta:
        points = read_points_ply(root / meta["ply_file_path"])
    notes = {k: meta[k] for k in ("applied_transform", "applied_scale") if k in meta}
    notes.update(instant_ngp_notes(meta, raw_frames))
    if any("mask_path" in f for f in raw_frames):
        notes["mask_path"] = "ignored: nerfstudio's keep/ignore masks are not instance ids (instances= gives those)"
    if not frames:
        raise ObjnerfError(f"{file}: frames", "every frame's image is missing")
    return Capture(frames, points=points, test_names=set(held_out) if held_out else None,
                   depth_scale=NERFSTUDIO_DEPTH_SCALE if with_depth else None, notes=notes, dropped=dropped)


NGP_NOTES = {  # Instant-NGP's keys that change how it trains, not what the capture is
    "aabb_scale": "Instant-NGP marches rays out to this many times its unit cube; not used here (each object has its box)",
    "scale": "Instant-NGP scales the poses by this into its unit cube; the poses are read as the file gives them",
    "offset": "Instant-NGP shifts the scaled poses by this; the poses are read as the file gives them",
    "sharpness": "colmap2nerf's blur measure of each image (the variance of its Laplacian); recorded, not used",
}


def instant_ngp_notes(meta: dict, raw_frames: list) -> dict[str, Any]:
    """Instant-NGP's keys of a ``transforms.json`` and what each means here (:data:`NGP_NOTES`)."""
    notes: dict[str, Any] = {}
    for key in ("aabb_scale", "scale", "offset"):
        if key in meta:
            notes[f"instant_ngp_{key}"] = {"value": meta[key], "here": NGP_NOTES[key]}
    sharpness = [f["sharpness"] for f in raw_frames if isinstance(f, dict) and isinstance(f.get("sharpness"), (int, float))]
    if sharpness:
        notes["instant_ngp_sharpness"] = {"min": min(sharpness), "median": float(np.median(sharpness)),
                                          "max": max(sharpness), "here": NGP_NOTES["sharpness"]}
    return notes


def read_points_ply(path: Path) -> np.ndarray:
    """The vertices of a point-cloud PLY (ASCII or binary), N x 3."""
    import trimesh

    if not path.is_file():
        raise ObjnerfError(path, "file not found (transforms.json names it as ply_file_path)")
    try:
        cloud = trimesh.load(path, process=False)
    except Exception as err:  # trimesh raises many types on a malformed file
        raise ObjnerfError(path, f"cannot be read as a PLY point cloud: {err}") from None
    vertices = np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    return vertices if len(vertices) else None


# ----------------------------------------------------------------------------------------- Blender

BLENDER_SPLITS = ("train", "val", "test")


def read_blender(source: Path, drop_missing: bool = False) -> Capture:
    """NeRF's Blender layout: ``source/transforms_{train,val,test}.json``, each with
    ``camera_angle_x`` (and, where present, ``camera_angle_y``, ``fl_x``, ``fl_y``, ``cx``, ``cy``)
    and frames naming their image without its extension (``./train/r_0``). The splits are kept as
    given: train trains, test is held out; val is not used (its count is recorded). Frame names
    carry their split (``train_r_0``), since every split numbers its images from 0."""
    for split in ("train", "test"):
        if not (source / f"transforms_{split}.json").is_file():
            raise ObjnerfError(source / f"transforms_{split}.json", "file not found (the Blender layout has "
                               "transforms_train.json, transforms_val.json and transforms_test.json)")
    frames, test_names, dropped, notes = [], set(), [], {}
    for split in BLENDER_SPLITS:
        file = source / f"transforms_{split}.json"
        if not file.is_file():
            continue
        meta = io.read_json(file)
        raw_frames = meta.get("frames") if isinstance(meta, dict) else None
        if not isinstance(raw_frames, list) or not raw_frames:
            raise ObjnerfError(f"{file}: frames", "must be a non-empty list")
        if split == "val":
            notes["blender_val_frames"] = f"{len(raw_frames)} frames in transforms_val.json, not used"
            continue
        for index, raw in enumerate(raw_frames):
            where = f"{file}: frames[{index}]."
            if not isinstance(raw, dict) or not isinstance(raw.get("file_path"), str):
                raise ObjnerfError(f"{where}file_path", "missing (each frame names its image)")
            image = source / raw["file_path"]
            if not image.suffix:
                image = image.with_suffix(".png")
            if not image.is_file():
                if drop_missing:
                    dropped.append({"frame": f"{split}_{image.stem}", "missing": str(image)})
                    continue
                raise ObjnerfError(f"{where}file_path", f"file not found: {image} (drop_missing=true drops such frames)")
            width, height, _, _ = io.png_header(image)
            sizes = {"w": meta.get("w", width), "h": meta.get("h", height)}
            camera = nerfstudio_camera(frame_intrinsics({**meta, **sizes}, raw), where)
            pose = frame_pose(raw, where)
            frame = CaptureFrame(f"{split}_{image.stem}", image, camera, pose)
            frames.append(frame)
            if split == "test":
                test_names.add(frame.name)
    if not frames:
        raise ObjnerfError(source, "every frame's image is missing")
    frames.sort(key=lambda f: f.name)
    unique_names(frames, source)
    return Capture(frames, test_names=test_names, notes=notes, dropped=dropped)
