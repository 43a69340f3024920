"""``python -m objnerf.render``: render a procedural tabletop scene into a dataset folder.

    python -m objnerf.render out_dir=D scene=single scene.object=cup cameras=hemisphere \\
        cameras.radius=0.6 cameras.n_train=100 cameras.n_test=50 \\
        render.width=640 render.height=480 render.samples=16 seed=0

Writes docs/interface.md's dataset folder: RGB, z-depth, instance ids, exact poses, object boxes,
ground-truth meshes, amodal truth (each object alone) in the test views of a scene of several
objects, and ``report.json`` (seconds per frame, SIFT keypoints per frame, the sensor model).
With ``render.realistic=true`` the colour images go through a real camera's imperfections
(``objnerf/render/sensor.py``); everything else stays ideal.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from objnerf import io
from objnerf.cli import stage_main
from objnerf.config import plain
from objnerf.dataset import AmodalTruth, Dataset, DatasetWriter, Frame, SceneObject
from objnerf.errors import ConfigError
from objnerf.geometry import loose_box
from objnerf.mesh import TriMesh, write_ply
from objnerf.render import sensor, shapes
from objnerf.render.cameras import RIGS, Rig, intrinsics_for
from objnerf.render.textures import make_texture

CAMERA_CLEARANCE = 0.05  # metres between the cameras' sphere and the objects' bounding sphere

TEXTURE_SEEDS = {"cup": 11, "laptop": 12, "book": 13, "bluebell": 14, "table": 21, "floor": 22, "walls": 23}
# Each texture spans the whole surface it covers (a tile at least the object's or the room's
# size), because a pattern that repeats within a view gives SIFT matches that agree with a wrong
# geometry (seen here: structure-from-motion on 14 low-resolution views collapsed with a 0.6 m
# table tile and recovered with one tile per table). The room's textures get more texels.
TEXTURE_TILE_METRES = {"cup": 0.12, "laptop": 0.35, "book": 0.26, "bluebell": 0.3,
                       "table": 1.7, "floor": 5.0, "walls": 5.0}
ROOM_TEXTURE_SCALE = 2  # room textures have this many times render.texture_size texels a side


def object_names(scene_cfg) -> list[str]:
    allowed = ", ".join(shapes.OBJECT_BUILDERS)
    if scene_cfg.kind == "single":
        if scene_cfg.object not in shapes.OBJECT_BUILDERS:
            raise ConfigError("scene.object", f"unknown object {scene_cfg.object!r}; allowed: {allowed}")
        return [scene_cfg.object]
    names = list(scene_cfg.objects)
    unknown = [name for name in names if name not in shapes.OBJECT_BUILDERS]
    if unknown or not names or len(set(names)) != len(names):
        raise ConfigError("scene.objects", f"must be distinct names from {allowed}, got {names}")
    return names


def check_render_settings(render_cfg) -> None:
    for key in ("width", "height", "samples"):
        if render_cfg[key] < 1:
            raise ConfigError(f"render.{key}", f"must be at least 1, got {render_cfg[key]}")
    if render_cfg.threads < 0:
        raise ConfigError("render.threads", f"must be 0 (every core) or more, got {render_cfg.threads}")
    if render_cfg.texture_size < 16:
        raise ConfigError("render.texture_size", f"must be at least 16, got {render_cfg.texture_size}")
    check_sensor_settings(render_cfg.sensor)


def check_sensor_settings(sensor_cfg) -> None:
    """Checked whether or not ``render.realistic`` is on, so a bad value never waits for the
    first realistic run."""
    at_least = {"exposure_ms": 0.0, "camera_speed": 0.0, "exposure_sigma_stops": 0.0, "read_noise": 0.0}
    for key, low in at_least.items():
        if not sensor_cfg[key] >= low:
            raise ConfigError(f"render.sensor.{key}", f"must be {low} or more, got {sensor_cfg[key]}")
    for key in ("full_well", "analog_gain"):
        if not sensor_cfg[key] > 0:
            raise ConfigError(f"render.sensor.{key}", f"must be more than 0, got {sensor_cfg[key]}")
    for key in ("blur_samples", "native_width", "native_height"):
        if sensor_cfg[key] < 1:
            raise ConfigError(f"render.sensor.{key}", f"must be at least 1, got {sensor_cfg[key]}")
    if not 0 <= sensor_cfg.vignetting <= 1:
        raise ConfigError("render.sensor.vignetting", f"must be in [0, 1] (1: the full cos^4 law), got {sensor_cfg.vignetting}")
    if not 0 <= sensor_cfg.jpeg_quality <= 100:
        raise ConfigError("render.sensor.jpeg_quality", f"must be 0 (no JPEG) to 100, got {sensor_cfg.jpeg_quality}")


def scene_centre(meshes: dict[str, TriMesh]) -> tuple[np.ndarray, float]:
    """The point the cameras circle (the centre of the objects' joint box) and the radius of the
    sphere about it that holds every object."""
    bounds = np.stack([mesh.bounds() for mesh in meshes.values()])
    centre = 0.5 * (bounds[:, 0].min(axis=0) + bounds[:, 1].max(axis=0))
    reach = max(np.linalg.norm(mesh.vertices - centre, axis=1).max() for mesh in meshes.values())
    return centre, float(reach)


def sift_keypoint_count(rgb: np.ndarray) -> int:
    import cv2

    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return len(cv2.SIFT_create().detect(grey, None))


def blender_scene(objects: dict[str, TriMesh], intrinsics, render_cfg):
    """The Blender scene of ``objects`` (textured, with their instance ids) in the room."""
    from objnerf.render.blender import BlenderScene, Surface

    texture_size = render_cfg.texture_size
    surfaces = {name: Surface(mesh, shapes.OBJECT_IDS[name],
                              make_texture(texture_size, TEXTURE_SEEDS[name], name), TEXTURE_TILE_METRES[name])
                for name, mesh in objects.items()}
    surfaces.update({name: Surface(mesh, 0, make_texture(ROOM_TEXTURE_SCALE * texture_size, TEXTURE_SEEDS[name], name),
                                   TEXTURE_TILE_METRES[name], camera_only=name != "table")
                     for name, mesh in shapes.room().items()})
    return BlenderScene(surfaces, intrinsics, render_cfg.samples, render_cfg.threads)


def view_motions(rig: Rig, model: sensor.SensorModel, seed: int) -> tuple[list, str]:
    """Each view's camera motion during its exposure (train views first, then test views), and
    how it was chosen. Training views of an ordered trajectory move along it; test views, which
    are no part of it, move as much as a typical training view but in a random direction (drawn
    from the view's own seeded stream). Unordered rigs have no trajectory to move along: no blur."""
    if not rig.ordered:
        return [None] * (len(rig.train) + len(rig.test)), "none: the rig is not a trajectory"
    train = sensor.trajectory_motions(rig.train, model.exposure_ms / 1000, model.camera_speed)
    translation, rotation = sensor.typical_size(train)
    test = [sensor.random_motion(sensor.frame_rng(seed, len(rig.train) + i, sensor.MOTION_STREAM), translation, rotation)
            for i in range(len(rig.test))]
    return [*train, *test], "train: along the trajectory; test: the median training motion in a random direction"


def write_amodal(writer: DatasetWriter, stem: str, truths: dict) -> dict[int, AmodalTruth]:
    """Stage each object's silhouette and depth alone as ``amodal/STEM_ID.png`` / ``.npy``."""
    written = {}
    for object_id, (mask, depth) in truths.items():
        name = f"amodal/{stem}_{object_id}"
        io.write_mask(writer.staged(f"{name}.png"), mask)
        io.write_depth(writer.staged(f"{name}.npy"), depth)
        written[object_id] = AmodalTruth(mask_path=writer.final(f"{name}.png"), depth_path=writer.final(f"{name}.npy"))
    return written


def render_dataset(cfg: DictConfig) -> Path:
    names = object_names(cfg.scene)
    check_render_settings(cfg.render)
    if cfg.cameras.kind not in RIGS:
        raise ConfigError("cameras", f"unknown rig {cfg.cameras.kind!r}; allowed: {', '.join(RIGS)}")
    objects = shapes.scene_objects(cfg.scene.kind, names)
    centre, reach = scene_centre(objects)
    if cfg.cameras.kind == "hemisphere" and cfg.cameras.radius <= reach + CAMERA_CLEARANCE:
        raise ConfigError("cameras.radius", f"{cfg.cameras.radius} m puts cameras inside or against the scene "
                          f"(its objects reach {reach:.3f} m from the centre); use more than {reach + CAMERA_CLEARANCE:.2f}")
    if cfg.cameras.kind == "hemisphere" and cfg.cameras.radius >= shapes.ROOM_HALF - 0.1:
        raise ConfigError("cameras.radius", f"{cfg.cameras.radius} m puts cameras outside the room; use less than {shapes.ROOM_HALF - 0.1}")
    rig = RIGS[cfg.cameras.kind](cfg.cameras, centre, cfg.seed)
    intrinsics = intrinsics_for(cfg.render.width, cfg.render.height, cfg.cameras.fov_x_deg)
    model = sensor.SensorModel(**cfg.render.sensor)
    motions, motion_rule = view_motions(rig, model, cfg.seed) if cfg.render.realistic else (None, None)
    # Amodal truth is what evaluation needs where objects can hide each other: test views of a
    # scene of several objects.
    amodal_ids = [shapes.OBJECT_IDS[name] for name in objects] if len(objects) > 1 else []

    with DatasetWriter(cfg.out_dir) as writer:
        scene = blender_scene(objects, intrinsics, cfg.render)
        scene_objects = []
        for name, mesh in objects.items():
            write_ply(writer.staged(f"meshes/{name}.ply"), mesh)
            tight = mesh.bounds()
            scene_objects.append(SceneObject(id=shapes.OBJECT_IDS[name], name=name, aabb=loose_box(tight), aabb_tight=tight,
                                             mesh_path=writer.final(f"meshes/{name}.ply")))

        views = [("train", pose) for pose in rig.train] + [("test", pose) for pose in rig.test]
        frames, seconds, keypoints, amodal_seconds, captures = [], [], [], [], []
        for index, (split, pose) in enumerate(tqdm(views, desc="render", unit="frame", dynamic_ncols=True)):
            start = time.perf_counter()
            linear, depth, ids = scene.render(pose, sample_seed=cfg.seed * 100_003 + index)
            seconds.append(time.perf_counter() - start)
            if cfg.render.realistic:
                start = time.perf_counter()
                rgb, drawn = sensor.capture(linear, depth, intrinsics, motions[index], model, sensor.frame_rng(cfg.seed, index))
                captures.append({**drawn, "seconds": time.perf_counter() - start})
            else:
                rgb = sensor.linear_to_srgb8(linear)
            keypoints.append(sift_keypoint_count(rgb))
            stem = f"{index:04d}"
            io.write_rgb(writer.staged(f"images/{stem}.png"), rgb)
            io.write_depth(writer.staged(f"depth/{stem}.npy"), depth)
            io.write_instances(writer.staged(f"instances/{stem}.png"), ids)
            amodal = {}
            if split == "test" and amodal_ids:
                start = time.perf_counter()
                amodal = write_amodal(writer, stem, scene.render_alone(pose, amodal_ids))
                amodal_seconds.append(time.perf_counter() - start)
            frames.append(Frame(image_path=writer.final(f"images/{stem}.png"),
                                depth_path=writer.final(f"depth/{stem}.npy"),
                                instance_path=writer.final(f"instances/{stem}.png"),
                                gt_instance_path=writer.final(f"instances/{stem}.png"),
                                transform_matrix=pose, gt_transform_matrix=pose, split=split, gt_amodal=amodal))
        scene.close()
        dataset = Dataset(root=writer.out_dir, intrinsics=intrinsics, frames=frames, objects=scene_objects,
                          provenance=[{"stage": "render", "config": plain(cfg), "seed": cfg.seed}],
                          extra={"trajectory_ordered": rig.ordered})
        report = {
            "stage": "render", "n_frames": len(frames), "width": intrinsics.w, "height": intrinsics.h,
            "samples": cfg.render.samples,
            "seconds_per_frame": seconds, "median_seconds_per_frame": float(np.median(seconds)),
            "sift_keypoints_per_frame": keypoints, "mean_sift_keypoints": float(np.mean(keypoints)),
            "amodal_seconds_per_test_frame": amodal_seconds,
            "median_amodal_seconds_per_test_frame": float(np.median(amodal_seconds)) if amodal_seconds else None,
            "sensor": sensor_report(cfg, motion_rule, captures),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_implementation()} {platform.python_version()}",
        }
        writer.commit(dataset, report)
    return writer.out_dir


def sensor_report(cfg: DictConfig, motion_rule: str | None, captures: list[dict]) -> dict:
    """What report.json says of the camera: ideal, or the sensor model's settings and draws."""
    if not cfg.render.realistic:
        return {"realistic": False}
    return {"realistic": True, "settings": plain(cfg.render.sensor), "motion_blur": motion_rule,
            "exposure_gain_per_frame": [c["exposure_gain"] for c in captures],
            "blur_px_per_frame": [c["blur_px"] for c in captures],
            "seconds_per_frame": [c["seconds"] for c in captures],
            "ideal": "depth, instance maps and amodal truth"}


@stage_main("render")
def main(cfg: DictConfig) -> None:
    out = render_dataset(cfg)
    report = io.read_json(out / "report.json")
    extra = ""
    if report["amodal_seconds_per_test_frame"]:
        extra += f", amodal truth {report['median_amodal_seconds_per_test_frame']:.2f} s/test frame"
    if report["sensor"]["realistic"]:
        extra += f", camera model {np.median(report['sensor']['seconds_per_frame']):.2f} s/frame"
    print(f"wrote {out}: {report['n_frames']} frames, median {report['median_seconds_per_frame']:.2f} s/frame, "
          f"mean {report['mean_sift_keypoints']:.0f} SIFT keypoints/frame{extra}")
