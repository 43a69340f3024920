"""``python -m objnerf.render``: render a procedural tabletop scene into a dataset folder.

    python -m objnerf.render out_dir=D scene=single scene.object=cup cameras=hemisphere \\
        cameras.radius=0.6 cameras.n_train=100 cameras.n_test=50 \\
        render.width=640 render.height=480 render.samples=16 seed=0

Writes CONTRACT.md's dataset folder: RGB, z-depth, instance ids, exact poses, object boxes,
ground-truth meshes, and ``report.json`` (seconds per frame, SIFT keypoints per frame).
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
from objnerf.cli import plain, stage_main
from objnerf.dataset import Dataset, DatasetWriter, Frame, SceneObject
from objnerf.errors import ConfigError
from objnerf.mesh import TriMesh, write_ply
from objnerf.render import shapes
from objnerf.render.cameras import RIGS, intrinsics_for
from objnerf.render.textures import make_texture

LOOSE_BOX_GROWTH = 0.3  # the loose aabb is the tight one grown by 30 % of its size on each side
LOOSE_BOX_MARGIN = 0.01  # ... and by at least 1 cm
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


def loose_box(tight: np.ndarray) -> np.ndarray:
    grow = np.maximum(LOOSE_BOX_GROWTH * (tight[1] - tight[0]), LOOSE_BOX_MARGIN)
    return np.stack([tight[0] - grow, tight[1] + grow])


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

    with DatasetWriter(cfg.out_dir) as writer:
        from objnerf.render.blender import BlenderScene, Surface

        texture_size = cfg.render.texture_size
        surfaces = {name: Surface(mesh, shapes.OBJECT_IDS[name],
                                  make_texture(texture_size, TEXTURE_SEEDS[name], name), TEXTURE_TILE_METRES[name])
                    for name, mesh in objects.items()}
        surfaces.update({name: Surface(mesh, 0, make_texture(ROOM_TEXTURE_SCALE * texture_size, TEXTURE_SEEDS[name], name),
                                       TEXTURE_TILE_METRES[name], camera_only=name != "table")
                         for name, mesh in shapes.room().items()})
        scene = BlenderScene(surfaces, intrinsics, cfg.render.samples, cfg.render.threads)
        scene_objects = []
        for name, mesh in objects.items():
            write_ply(writer.staged(f"meshes/{name}.ply"), mesh)
            tight = mesh.bounds()
            scene_objects.append(SceneObject(id=shapes.OBJECT_IDS[name], name=name, aabb=loose_box(tight), aabb_tight=tight))

        views = [("train", pose) for pose in rig.train] + [("test", pose) for pose in rig.test]
        frames, seconds, keypoints = [], [], []
        for index, (split, pose) in enumerate(tqdm(views, desc="render", unit="frame", dynamic_ncols=True)):
            start = time.perf_counter()
            rgb, depth, ids = scene.render(pose, sample_seed=cfg.seed * 100_003 + index)
            seconds.append(time.perf_counter() - start)
            keypoints.append(sift_keypoint_count(rgb))
            stem = f"{index:04d}"
            io.write_rgb(writer.staged(f"images/{stem}.png"), rgb)
            io.write_depth(writer.staged(f"depth/{stem}.npy"), depth)
            io.write_instances(writer.staged(f"instances/{stem}.png"), ids)
            frames.append(Frame(image_path=writer.final(f"images/{stem}.png"),
                                depth_path=writer.final(f"depth/{stem}.npy"),
                                instance_path=writer.final(f"instances/{stem}.png"),
                                gt_instance_path=writer.final(f"instances/{stem}.png"),
                                transform_matrix=pose, gt_transform_matrix=pose, split=split))
        scene.close()
        dataset = Dataset(root=writer.out_dir, intrinsics=intrinsics, frames=frames, objects=scene_objects,
                          provenance=[{"stage": "render", "config": plain(cfg), "seed": cfg.seed}],
                          extra={"trajectory_ordered": rig.ordered})
        report = {
            "stage": "render", "n_frames": len(frames), "width": intrinsics.w, "height": intrinsics.h,
            "samples": cfg.render.samples,
            "seconds_per_frame": seconds, "median_seconds_per_frame": float(np.median(seconds)),
            "sift_keypoints_per_frame": keypoints, "mean_sift_keypoints": float(np.mean(keypoints)),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_implementation()} {platform.python_version()}",
        }
        writer.commit(dataset, report)
    return writer.out_dir


@stage_main("render")
def main(cfg: DictConfig) -> None:
    out = render_dataset(cfg)
    report = io.read_json(out / "report.json")
    print(f"wrote {out}: {report['n_frames']} frames, median {report['median_seconds_per_frame']:.2f} s/frame, "
          f"mean {report['mean_sift_keypoints']:.0f} SIFT keypoints/frame")


if __name__ == "__main__":
    main()
