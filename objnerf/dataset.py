"""The dataset folder of docs/interface.md: typed records, a validating loader and an atomic writer.

A dataset is a folder holding ``transforms.json`` (nerfstudio's layout plus our keys) and the
images, z-depth maps and instance maps it names. Paths in the file are relative to that folder
and may leave it (a derived dataset reuses its source's files); in memory they are absolute.

Every rule the loader checks has a message of the form ``"<file>: <field>: <what is wrong>"``,
raised as :class:`~objnerf.errors.DatasetError`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from objnerf import io
from objnerf.errors import DatasetError, ObjnerfError
from objnerf.geometry import rigid_transform_problem
from objnerf.mesh import read_mesh

TRANSFORMS = "transforms.json"
SPLITS = ("train", "test")
DISTORTION_KEYS = ("k1", "k2", "p1", "p2")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; pixel centres at +0.5 (docs/interface.md)."""

    fl_x: float
    fl_y: float
    cx: float
    cy: float
    w: int
    h: int

    def matrix(self) -> np.ndarray:
        """The 3x3 calibration matrix ``K``."""
        return np.array([[self.fl_x, 0.0, self.cx], [0.0, self.fl_y, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class AmodalTruth:
    """One object's full silhouette and z-depth in one view, as if no other object were there."""

    mask_path: Path  # uint8 PNG, 255 where the object covers the pixel
    depth_path: Path  # float32 .npy, metres, 0 elsewhere


@dataclass
class Frame:
    """One view. ``transform_matrix`` and ``instance_path`` are what training sees (possibly
    corrupted by the pose and mask stages); the ``gt_`` fields are the truth."""

    image_path: Path
    depth_path: Path | None
    instance_path: Path
    gt_instance_path: Path
    transform_matrix: np.ndarray
    gt_transform_matrix: np.ndarray
    split: str
    extra: dict[str, Any] = field(default_factory=dict)
    gt_amodal: dict[int, AmodalTruth] = field(default_factory=dict)  # by object id; evaluation frames

    @property
    def name(self) -> str:
        """The frame's file stem (``"0007"``): names its renders and derived files."""
        return self.image_path.stem


@dataclass
class SceneObject:
    """An object of interest. ``aabb`` encloses it loosely (what training uses); ``aabb_tight``
    is its true extent. Both are ``[[x0, y0, z0], [x1, y1, z1]]`` in world metres. ``mesh_path``:
    its true surface (``meshes/NAME.ply``, world frame), where the dataset has one."""

    id: int
    name: str
    aabb: np.ndarray
    aabb_tight: np.ndarray
    mesh_path: Path | None = None


@dataclass
class Dataset:
    root: Path
    intrinsics: Intrinsics
    frames: list[Frame]
    objects: list[SceneObject]
    provenance: list[dict[str, Any]] = field(default_factory=list)
    depth_unit_scale_factor: float = 1.0
    extra: dict[str, Any] = field(default_factory=dict)

    def split(self, name: str) -> list[Frame]:
        return [frame for frame in self.frames if frame.split == name]

    def object_named(self, name: str) -> SceneObject:
        for obj in self.objects:
            if obj.name == name:
                return obj
        known = ", ".join(obj.name for obj in self.objects)
        raise ObjnerfError("object", f"{name!r} is not an object of {self.root / TRANSFORMS} (it has: {known})")


# --------------------------------------------------------------------------------------------
# Loading and validation


class _Checker:
    """Reads fields of one JSON object and raises a one-line error naming file and field."""

    def __init__(self, file: Path):
        self.file = file

    def fail(self, where: str, what: str) -> DatasetError:
        return DatasetError(f"{self.file}: {where}", what)

    def get(self, record: dict, key: str, where: str, default: Any = ...) -> Any:
        if key not in record:
            if default is ...:
                raise self.fail(f"{where}{key}", "missing")
            return default
        return record[key]

    def number(self, record: dict, key: str, where: str = "", default: Any = ..., positive: bool = False) -> float:
        value = self.get(record, key, where, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(f"{where}{key}", f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(f"{where}{key}", f"must be positive, got {value!r}")
        return float(value)

    def integer(self, record: dict, key: str, where: str = "", positive: bool = False) -> int:
        value = self.get(record, key, where)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(f"{where}{key}", f"must be an integer, got {value!r}")
        if positive and value <= 0:
            raise self.fail(f"{where}{key}", f"must be positive, got {value!r}")
        return value

    def string(self, record: dict, key: str, where: str = "", default: Any = ...) -> str:
        value = self.get(record, key, where, default)
        if not isinstance(value, str) or not value:
            raise self.fail(f"{where}{key}", f"must be a non-empty string, got {value!r}")
        return value

    def rigid(self, record: dict, key: str, where: str, default: Any = ...) -> np.ndarray:
        value = self.get(record, key, where, default)
        try:
            matrix = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(f"{where}{key}", "must be a 4x4 matrix of numbers") from None
        problem = rigid_transform_problem(matrix)
        if problem:
            raise self.fail(f"{where}{key}", f"not a rigid transform: {problem}")
        return matrix

    def box(self, record: dict, key: str, where: str) -> np.ndarray:
        value = self.get(record, key, where)
        try:
            box = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(f"{where}{key}", "must be [[x0, y0, z0], [x1, y1, z1]]") from None
        if box.shape != (2, 3) or not np.all(np.isfinite(box)):
            raise self.fail(f"{where}{key}", f"must be [[x0, y0, z0], [x1, y1, z1]] of finite numbers, got {value!r}")
        if np.any(box[0] >= box[1]):
            raise self.fail(f"{where}{key}", f"minimum corner must be below the maximum on every axis, got {value!r}")
        return box


def load_dataset(path: Path | str, check_files: bool = True) -> Dataset:
    """Load and validate the dataset at ``path`` (a folder or its ``transforms.json``).

    ``check_files=False`` skips opening the images, depth and instance maps (structure only).
    """
    path = Path(path)
    file = path if path.name == TRANSFORMS else path / TRANSFORMS
    root = file.parent.absolute()
    if not file.exists():
        raise DatasetError(file, "file not found (not a dataset folder?)")
    data = io.read_json(file)
    check = _Checker(file)
    if not isinstance(data, dict):
        raise check.fail("(top level)", "must be a JSON object")

    model = check.string(data, "camera_model", default="OPENCV")
    if model not in ("OPENCV", "PINHOLE"):
        raise check.fail("camera_model", f"must be OPENCV (or PINHOLE) with zero distortion, got {model!r}")
    for key in DISTORTION_KEYS:
        if check.number(data, key, default=0.0) != 0.0:
            raise check.fail(key, "lens distortion is not supported: must be 0")
    intrinsics = Intrinsics(
        fl_x=check.number(data, "fl_x", positive=True), fl_y=check.number(data, "fl_y", positive=True),
        cx=check.number(data, "cx"), cy=check.number(data, "cy"),
        w=check.integer(data, "w", positive=True), h=check.integer(data, "h", positive=True))
    depth_scale = check.number(data, "depth_unit_scale_factor", default=1.0, positive=True)

    objects = _load_objects(check, data, root)
    raw_frames = check.get(data, "frames", "")
    if not isinstance(raw_frames, list) or not raw_frames:
        raise check.fail("frames", "must be a non-empty list")
    frames = [_load_frame(check, root, raw, index) for index, raw in enumerate(raw_frames)]
    provenance = check.get(data, "provenance", "", default=[])
    if not isinstance(provenance, list):
        raise check.fail("provenance", "must be a list")
    known = {"camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "frames", "objects", "provenance",
             "depth_unit_scale_factor", *DISTORTION_KEYS}
    dataset = Dataset(root=root, intrinsics=intrinsics, frames=frames, objects=objects,
                      provenance=provenance, depth_unit_scale_factor=depth_scale,
                      extra={k: v for k, v in data.items() if k not in known})
    if check_files:
        validate_files(dataset, file)
    return dataset


def _load_objects(check: _Checker, data: dict, root: Path) -> list[SceneObject]:
    raw_objects = check.get(data, "objects", "")
    if not isinstance(raw_objects, list) or not raw_objects:
        raise check.fail("objects", "must be a non-empty list")
    objects: list[SceneObject] = []
    for index, raw in enumerate(raw_objects):
        where = f"objects[{index}]."
        if not isinstance(raw, dict):
            raise check.fail(f"objects[{index}]", "must be a JSON object")
        obj_id = check.integer(raw, "id", where, positive=True)
        if obj_id > 65535:
            raise check.fail(f"{where}id", f"must fit a uint16 instance map (1..65535), got {obj_id}")
        name = check.string(raw, "name", where)
        aabb = check.box(raw, "aabb", where)
        tight = check.box(raw, "aabb_tight", where)
        if np.any(aabb[0] > tight[0]) or np.any(aabb[1] < tight[1]):
            raise check.fail(f"{where}aabb", f"does not enclose aabb_tight ({aabb.tolist()} vs {tight.tolist()})")
        if any(o.id == obj_id for o in objects):
            raise check.fail(f"{where}id", f"id {obj_id} is used twice")
        if any(o.name == name for o in objects):
            raise check.fail(f"{where}name", f"name {name!r} is used twice")
        mesh = check.string(raw, "mesh_path", where) if "mesh_path" in raw else None
        if mesh is None and (root / "meshes" / f"{name}.ply").exists():  # datasets rendered before the key
            mesh = f"meshes/{name}.ply"
        objects.append(SceneObject(id=obj_id, name=name, aabb=aabb, aabb_tight=tight,
                                   mesh_path=None if mesh is None else (root / mesh).resolve()))
    return objects


def _load_frame(check: _Checker, root: Path, raw: Any, index: int) -> Frame:
    where = f"frames[{index}]."
    if not isinstance(raw, dict):
        raise check.fail(f"frames[{index}]", "must be a JSON object")
    image = root / check.string(raw, "file_path", where)
    depth_rel = raw.get("depth_file_path")
    depth = None if depth_rel is None else root / check.string(raw, "depth_file_path", where)
    instances = root / check.string(raw, "instance_path", where)
    gt_instances = root / check.string(raw, "gt_instance_path", where, default=str(instances))
    pose = check.rigid(raw, "transform_matrix", where)
    gt_pose = check.rigid(raw, "gt_transform_matrix", where, default=pose.tolist())
    split = check.string(raw, "split", where)
    if split not in SPLITS:
        raise check.fail(f"{where}split", f"must be one of {', '.join(SPLITS)}, got {split!r}")
    amodal = {}
    raw_amodal = check.get(raw, "gt_amodal", where, default={})
    if not isinstance(raw_amodal, dict):
        raise check.fail(f"{where}gt_amodal", "must be a JSON object {id: {mask, depth}}")
    for key, record in raw_amodal.items():
        inner = f"{where}gt_amodal.{key}."
        if not str(key).isdigit() or not isinstance(record, dict):
            raise check.fail(f"{where}gt_amodal.{key}", "must map an object id to {\"mask\": PNG, \"depth\": .npy}")
        amodal[int(key)] = AmodalTruth(Path(os.path.normpath(root / check.string(record, "mask", inner))),
                                       Path(os.path.normpath(root / check.string(record, "depth", inner))))
    known = {"file_path", "depth_file_path", "instance_path", "gt_instance_path", "transform_matrix",
             "gt_transform_matrix", "split", "gt_amodal"}
    return Frame(image_path=Path(os.path.normpath(image)),
                 depth_path=None if depth is None else Path(os.path.normpath(depth)),
                 instance_path=Path(os.path.normpath(instances)),
                 gt_instance_path=Path(os.path.normpath(gt_instances)),
                 transform_matrix=pose, gt_transform_matrix=gt_pose, split=split,
                 extra={k: v for k, v in raw.items() if k not in known}, gt_amodal=amodal)


def validate_files(dataset: Dataset, file: Path) -> None:
    """Check that every file a frame names exists and agrees with the header: image, depth and
    instance sizes match ``w`` x ``h``; depth is float32, finite and non-negative; instance maps
    hold only declared object ids (or 0); amodal truths name declared objects and fit the size."""
    width, height = dataset.intrinsics.w, dataset.intrinsics.h
    declared = np.array(sorted({0, *(obj.id for obj in dataset.objects)}), dtype=np.uint16)
    seen_instance_files: set[Path] = set()
    for index, obj in enumerate(dataset.objects):
        if obj.mesh_path is not None:
            _require_file(obj.mesh_path, f"{file}: objects[{index}].mesh_path")
            try:  # read now: an unreadable mesh must stop a run before it trains, not after
                read_mesh(obj.mesh_path)
            except ObjnerfError as error:
                raise DatasetError(obj.mesh_path, f"{error.what} ({file}: objects[{index}].mesh_path)") from None
    for index, frame in enumerate(dataset.frames):
        where = f"{file}: frames[{index}]"
        _require_file(frame.image_path, f"{where}.file_path")
        w, h, bits, colour = io.png_header(frame.image_path)
        if (w, h) != (width, height):
            raise DatasetError(frame.image_path, f"image is {w}x{h}, but {file} says w={width}, h={height}")
        if bits != 8 or colour not in ("RGB", "RGBA"):
            raise DatasetError(frame.image_path, f"must be 8-bit RGB, got {bits}-bit {colour}")
        if frame.depth_path is not None:
            _check_depth(frame.depth_path, f"{where}.depth_file_path", file, width, height)
        for object_id, truth in frame.gt_amodal.items():
            if object_id not in declared[1:]:
                raise DatasetError(f"{where}.gt_amodal", f"object id {object_id} is not declared in {file} objects")
            _require_file(truth.mask_path, f"{where}.gt_amodal.{object_id}.mask")
            if io.read_mask(truth.mask_path).shape != (height, width):
                raise DatasetError(truth.mask_path, f"amodal mask is not {width}x{height} as {file} says")
            _check_depth(truth.depth_path, f"{where}.gt_amodal.{object_id}.depth", file, width, height)
        for key, path in (("instance_path", frame.instance_path), ("gt_instance_path", frame.gt_instance_path)):
            if path in seen_instance_files:
                continue
            seen_instance_files.add(path)
            _require_file(path, f"{where}.{key}")
            ids = io.read_instances(path)
            if ids.shape != (height, width):
                raise DatasetError(path, f"instance map is {ids.shape[1]}x{ids.shape[0]}, but {file} says w={width}, h={height}")
            # the ids present by counting, not sorting: np.unique sorted every map (0.5 s of a
            # 150-view job's start)
            undeclared = np.setdiff1d(np.flatnonzero(np.bincount(ids.ravel())), declared)
            if undeclared.size:
                raise DatasetError(path, f"instance ids {undeclared.tolist()} are not declared in {file} objects (declared: {declared[1:].tolist()})")


def _check_depth(path: Path, where: str, file: Path, width: int, height: int) -> None:
    _require_file(path, where)
    depth = io.read_depth(path)
    if depth.shape != (height, width):
        raise DatasetError(path, f"depth is {depth.shape[1] if depth.ndim > 1 else '?'}x{depth.shape[0]} (shape {depth.shape}), but {file} says w={width}, h={height}")
    if depth.dtype != np.float32:
        raise DatasetError(path, f"depth must be float32 metres, got {depth.dtype}")
    if not np.all(np.isfinite(depth)) or depth.min() < 0:
        raise DatasetError(path, "depth must be finite and >= 0 (0 = unknown)")


def _require_file(path: Path, where: str) -> None:
    if not path.is_file():
        raise DatasetError(where, f"file not found: {path}")


# --------------------------------------------------------------------------------------------
# Writing


def dataset_to_json(dataset: Dataset, root: Path | None = None) -> dict[str, Any]:
    """The ``transforms.json`` content, with paths relative to ``root`` (default ``dataset.root``)."""
    root = Path(root or dataset.root).absolute()

    def rel(path: Path) -> str:
        return Path(os.path.relpath(path, root)).as_posix()

    intr = dataset.intrinsics
    frames = []
    for frame in dataset.frames:
        record: dict[str, Any] = {"file_path": rel(frame.image_path)}
        if frame.depth_path is not None:
            record["depth_file_path"] = rel(frame.depth_path)
        record.update({
            "instance_path": rel(frame.instance_path),
            "gt_instance_path": rel(frame.gt_instance_path),
            "transform_matrix": np.asarray(frame.transform_matrix).tolist(),
            "gt_transform_matrix": np.asarray(frame.gt_transform_matrix).tolist(),
            "split": frame.split,
        })
        if frame.gt_amodal:
            record["gt_amodal"] = {str(k): {"mask": rel(t.mask_path), "depth": rel(t.depth_path)}
                                   for k, t in sorted(frame.gt_amodal.items())}
        record.update(frame.extra)
        frames.append(record)
    return {
        "camera_model": "OPENCV",
        "fl_x": intr.fl_x, "fl_y": intr.fl_y, "cx": intr.cx, "cy": intr.cy, "w": intr.w, "h": intr.h,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "depth_unit_scale_factor": dataset.depth_unit_scale_factor,
        "frames": frames,
        "objects": [{"id": o.id, "name": o.name, "aabb": np.asarray(o.aabb).tolist(),
                     "aabb_tight": np.asarray(o.aabb_tight).tolist(),
                     **({"mesh_path": rel(o.mesh_path)} if o.mesh_path is not None else {})} for o in dataset.objects],
        "provenance": dataset.provenance,
        **dataset.extra,
    }


class DatasetWriter(io.StagedDir):
    """Writes a dataset folder completely or not at all.

    Files go into a hidden sibling of ``out_dir``; :meth:`commit` writes ``transforms.json``,
    validates the whole folder with :func:`load_dataset`, and the folder is renamed into place
    when the ``with`` block ends. An exception, or leaving the block without committing, removes
    everything::

        with DatasetWriter(out_dir) as writer:
            io.write_rgb(writer.staged("images/0000.png"), rgb)
            frame = Frame(image_path=writer.final("images/0000.png"), ...)
            writer.commit(Dataset(root=writer.out_dir, frames=[frame], ...), report={...})
    """

    def __init__(self, out_dir: Path | str):
        super().__init__(out_dir, marker=TRANSFORMS)
        self._committed = False

    def staged(self, relative: str) -> Path:
        """Where to write the file that will end up at ``out_dir / relative``."""
        path = self.path / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def final(self, relative: str) -> Path:
        """The path ``out_dir / relative`` (what a Frame should hold)."""
        return self.out_dir / relative

    def commit(self, dataset: Dataset, report: dict[str, Any] | None = None) -> None:
        if dataset.root.absolute() != self.out_dir:
            raise ValueError(f"dataset.root {dataset.root} is not the writer's out_dir {self.out_dir}")
        io.write_json(self.path / TRANSFORMS, dataset_to_json(dataset, self.out_dir))
        if report is not None:
            io.write_json(self.path / "report.json", report)
        load_dataset(self.path)  # never rename an invalid folder into place
        self._committed = True

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None and not self._committed:
            self.abort()
            raise RuntimeError("DatasetWriter left without commit(); nothing was written")
        return super().__exit__(exc_type, exc, tb)


def derive(source: Dataset, out_root: Path, frames: Iterable[Frame] | None = None,
           stage: dict[str, Any] | None = None) -> Dataset:
    """A dataset rooted at ``out_root`` that reuses ``source``'s files, optionally with new
    frames, and with ``stage`` appended to the provenance."""
    return Dataset(root=Path(out_root).absolute(), intrinsics=source.intrinsics,
                   frames=list(source.frames if frames is None else frames),
                   objects=list(source.objects),
                   provenance=[*source.provenance, *([stage] if stage else [])],
                   depth_unit_scale_factor=source.depth_unit_scale_factor, extra=dict(source.extra))
