"""``python -m objnerf.export``: a dataset folder in other tools' formats.

    python -m objnerf.export format=colmap|nerfstudio in_dir=D out_dir=E

Either format gets what training sees (``transform_matrix``, ``instance_path``) beside images,
depth as 16-bit millimetre PNGs (0 = unknown) and instance maps named like the images:

- ``colmap``: ``E/images/``, a COLMAP model in ``E/sparse/0`` written by COLMAP's own writer
  (``pycolmap.Reconstruction.write``: one pinhole camera, poses as ``cam_from_world`` in
  OpenCV axes, 3D points sampled from the depth maps with empty tracks), ``E/depth/``,
  ``E/instances/``, ``E/objects.json`` and ``E/test.txt`` (the held-out images);
- ``nerfstudio``: ``E/transforms.json`` as ``ns-process-data`` writes it (OPENCV intrinsics,
  OpenGL camera-to-world, ``depth_file_path``, ``ply_file_path`` with the same points,
  ``train_filenames`` / ``val_filenames`` / ``test_filenames`` for the split), with the same
  folders beside it.

Ingest reads either back: ``python -m objnerf.ingest format=colmap source=E instances=E/instances
depths=E/depth depth_scale=0.001 objects=E/objects.json test_list=E/test.txt``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from objnerf import io
from objnerf.cli import stage_main
from objnerf.dataset import Dataset, load_dataset
from objnerf.errors import ConfigError
from objnerf.geometry import pixel_rays
from objnerf.ingest.capture import OPENCV_TO_OPENGL

FORMATS = ("colmap", "nerfstudio")
MARKER = "objects.json"  # every export writes it; a folder holding it may be replaced
DEPTH_SCALE = 0.001  # the exported depth PNGs hold millimetres


def depth_millimetres(depth: np.ndarray) -> np.ndarray:
    """Metres as 16-bit millimetres, rounded, 0 kept as unknown.

    >>> depth_millimetres(np.array([[0.0, 0.6004, 70.0]], np.float32)).tolist()
    [[0, 600, 65535]]
    """
    return np.clip(np.round(depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def sampled_points(dataset: Dataset, per_view: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """World points and colours from ``per_view`` depth pixels of each training view."""
    rng = np.random.default_rng(seed)
    k = dataset.intrinsics
    xyz, rgb = [], []
    for frame in dataset.split("train"):
        if frame.depth_path is None:
            continue
        depth = io.read_depth(frame.depth_path) * dataset.depth_unit_scale_factor
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(v), size=min(per_view, len(v)), replace=False)
        origins, directions = pixel_rays(frame.transform_matrix, k.fl_x, k.fl_y, k.cx, k.cy, u[pick], v[pick])
        xyz.append(origins + depth[v[pick], u[pick], None] * directions)
        rgb.append(io.read_rgb(frame.image_path)[v[pick], u[pick]])
    if not xyz:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return np.concatenate(xyz), np.concatenate(rgb)


def write_common(dataset: Dataset, out: Path) -> None:
    """Images, millimetre depth PNGs, instance maps and ``objects.json``, named like the images."""
    for frame in tqdm(dataset.frames, desc="export", unit="frame", dynamic_ncols=True):
        (out / "images").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(frame.image_path, out / "images" / f"{frame.name}.png")
        io.write_instances(out / "instances" / f"{frame.name}.png", io.read_instances(frame.instance_path))
        if frame.depth_path is not None:
            depth = io.read_depth(frame.depth_path) * dataset.depth_unit_scale_factor
            io.write_instances(out / "depth" / f"{frame.name}.png", depth_millimetres(depth))
    io.write_json(out / MARKER, {str(o.id): o.name for o in dataset.objects})


def export_colmap(dataset: Dataset, out: Path, points_per_view: int) -> None:
    import pycolmap

    k = dataset.intrinsics
    model = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=k.w, height=k.h, params=[k.fl_x, k.fl_y, k.cx, k.cy])
    camera.camera_id = 1
    model.add_camera_with_trivial_rig(camera)
    for image_id, frame in enumerate(dataset.frames, start=1):
        cam_from_world = np.linalg.inv(np.asarray(frame.transform_matrix) @ OPENCV_TO_OPENGL)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])
        model.add_image_with_trivial_frame(pycolmap.Image(name=f"{frame.name}.png", camera_id=1, image_id=image_id), pose)
    xyz, rgb = sampled_points(dataset, points_per_view)
    for point, colour in zip(xyz, rgb):
        model.add_point3D(point, pycolmap.Track(), colour)
    (out / "sparse" / "0").mkdir(parents=True)
    model.write(str(out / "sparse" / "0"))
    (out / "test.txt").write_text("".join(f"{frame.name}.png\n" for frame in dataset.split("test")))


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """An ASCII point cloud with colours, the layout ``ns-process-data`` writes."""
    header = ["ply", "format ascii 1.0", f"element vertex {len(xyz)}", "property float x", "property float y",
              "property float z", "property uint8 red", "property uint8 green", "property uint8 blue", "end_header"]
    rows = [f"{x:.6f} {y:.6f} {z:.6f} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(xyz, rgb)]
    path.write_text("\n".join(header + rows) + "\n")


def export_nerfstudio(dataset: Dataset, out: Path, points_per_view: int) -> None:
    k = dataset.intrinsics
    has_depth = all(frame.depth_path is not None for frame in dataset.frames)
    frames = [{"file_path": f"images/{frame.name}.png", "transform_matrix": np.asarray(frame.transform_matrix).tolist(),
               **({"depth_file_path": f"depth/{frame.name}.png"} if has_depth else {})} for frame in dataset.frames]
    xyz, rgb = sampled_points(dataset, points_per_view)
    split = {name: [f"images/{f.name}.png" for f in dataset.split(part)]
             for name, part in (("train_filenames", "train"), ("val_filenames", "test"), ("test_filenames", "test"))}
    meta = {"camera_model": "OPENCV", "fl_x": k.fl_x, "fl_y": k.fl_y, "cx": k.cx, "cy": k.cy, "w": k.w, "h": k.h,
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames, **split}
    if len(xyz):
        write_points_ply(out / "sparse_pc.ply", xyz, rgb)
        meta["ply_file_path"] = "sparse_pc.ply"
    io.write_json(out / "transforms.json", meta)


def export(cfg: DictConfig) -> Path:
    if cfg.format not in FORMATS:
        raise ConfigError("format", f"unknown format {cfg.format!r}; allowed: {', '.join(FORMATS)}")
    if cfg.points_per_view < 0:
        raise ConfigError("points_per_view", f"must be >= 0, got {cfg.points_per_view}")
    if Path(cfg.in_dir).absolute() == Path(cfg.out_dir).absolute():
        raise ConfigError("out_dir", "must differ from in_dir")
    dataset = load_dataset(cfg.in_dir)
    with io.StagedDir(cfg.out_dir, marker=MARKER) as staging:
        write_common(dataset, staging.path)
        (export_colmap if cfg.format == "colmap" else export_nerfstudio)(dataset, staging.path, cfg.points_per_view)
    return staging.out_dir


@stage_main("export")
def main(cfg: DictConfig) -> None:
    print(f"wrote {export(cfg)} ({cfg.format})")


if __name__ == "__main__":
    main()
