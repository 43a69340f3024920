"""An analytic tabletop, ray-cast exactly in numpy and written in the dataset format.

It guards the trainer independently of Blender: a textured plane (the table, z = 0), a sphere
resting on it and an axis-aligned box (the "crate") standing on it, each shaded Lambertian with
piecewise-constant colour cells. Every pixel's colour, z-depth and instance id come from one
exact ray per pixel centre, so the data is 3D-consistent by construction. Test views also carry
each object's amodal truth (``gt_amodal``: the object cast alone).

    python -m tests.analytic_scene OUT_DIR [OBJECT ...]   # the default scene (60 + 8 views), or only OBJECTs
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from objnerf import io
from objnerf.dataset import AmodalTruth, Dataset, DatasetWriter, Frame, Intrinsics, SceneObject
from objnerf.geometry import look_at
from objnerf.mesh import TriMesh, write_ply

SPHERE_CENTRE = np.array([0.0, 0.0, 0.07])
SPHERE_RADIUS = 0.07
CRATE = np.array([[0.11, -0.05, 0.0], [0.19, 0.03, 0.09]])
LOOK_AT = np.array([0.05, 0.0, 0.05])
LIGHT = np.array([0.4, -0.3, 0.85]) / np.linalg.norm([0.4, -0.3, 0.85])
AMBIENT = 0.2
CRATE_ALBEDO = 0.6  # a dark crate: mean pixel colour about 0.3, where the paper's loss fails
SPHERE_ID, CRATE_ID = 1, 2


@dataclass(frozen=True)
class SceneSpec:
    n_train: int = 60
    n_test: int = 8
    width: int = 160
    height: int = 120
    fov_deg: float = 50.0
    radius: float = 0.6
    elevation_deg: tuple[float, float] = (9.0, 72.0)
    loose_growth: float = 0.3  # the loose box: the tight one grown by this fraction of its size
    objects: tuple[str, ...] = ("sphere", "crate")
    seed: int = 0


def cell_colour(cells: np.ndarray, salt: int) -> np.ndarray:
    """A reproducible colour in [0.1, 0.9]^3 for each integer cell (N x k), by hashing."""
    h = np.zeros(len(cells), np.uint64) + np.uint64(salt * 2654435761 % 2**32)
    for column in cells.T.astype(np.int64):
        h = (h ^ (column.astype(np.uint64) + np.uint64(0x9E3779B9))) * np.uint64(0x100000001B3)
        h ^= h >> np.uint64(29)
    channels = [((h >> np.uint64(8 * c)) & np.uint64(255)).astype(np.float64) / 255.0 for c in range(3)]
    return 0.1 + 0.8 * np.stack(channels, axis=-1)


def ray_plane(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origins[:, 2] / directions[:, 2]
    return np.where(t > 1e-9, t, np.inf)


def ray_sphere(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    offset = origins - SPHERE_CENTRE
    b = (offset * directions).sum(-1)
    c = (offset * offset).sum(-1) - SPHERE_RADIUS**2
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc > 0) & (t > 1e-9), t, np.inf)


def ray_box(origins: np.ndarray, directions: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance and the axis of the face entered (slab test)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (box[0] - origins) / directions
        t1 = (box[1] - origins) / directions
    near = np.minimum(t0, t1)
    t_near = near.max(-1)
    t_far = np.maximum(t0, t1).min(-1)
    hit = (t_far > t_near) & (t_near > 1e-9)
    return np.where(hit, t_near, np.inf), near.argmax(-1)


def shade(albedo: np.ndarray, normals: np.ndarray) -> np.ndarray:
    lambert = np.clip(normals @ LIGHT, 0.0, None)
    return albedo * (AMBIENT + (1.0 - AMBIENT) * lambert)[:, None]


def cast(origins: np.ndarray, directions: np.ndarray, objects: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour (N x 3), distance along the unit ray (N) and instance id (N) of each ray."""
    n = len(origins)
    t_plane = ray_plane(origins, directions)
    t_sphere = ray_sphere(origins, directions) if "sphere" in objects else np.full(n, np.inf)
    if "crate" in objects:
        t_crate, crate_axis = ray_box(origins, directions, CRATE)
    else:
        t_crate, crate_axis = np.full(n, np.inf), np.zeros(n, np.int64)
    t = np.minimum(np.minimum(t_plane, t_sphere), t_crate)
    points = origins + np.where(np.isfinite(t), t, 0.0)[:, None] * directions
    colour = np.zeros((n, 3))
    ids = np.zeros(n, np.uint16)

    plane = np.isfinite(t) & (t == t_plane)
    cells = np.floor(points[plane, :2] / 0.04)
    colour[plane] = shade(cell_colour(cells, 1), np.tile([0.0, 0.0, 1.0], (plane.sum(), 1)))

    sphere = np.isfinite(t) & (t == t_sphere) & ~plane
    normals = (points[sphere] - SPHERE_CENTRE) / SPHERE_RADIUS
    colour[sphere] = shade(cell_colour(np.floor(points[sphere] / 0.025), 2), normals)
    ids[sphere] = SPHERE_ID

    crate = np.isfinite(t) & (t == t_crate) & ~plane & ~sphere
    axis = crate_axis[crate]
    normals = np.zeros((crate.sum(), 3))
    normals[np.arange(len(axis)), axis] = -np.sign(directions[crate][np.arange(len(axis)), axis])
    # bands 1 to 3 cm wide, along height and around the box
    p = points[crate]
    band = np.floor(p[:, 2] / 0.015 + np.sin(p[:, 0] * 40.0) + np.cos(p[:, 1] * 30.0))
    colour[crate] = shade(CRATE_ALBEDO * cell_colour(np.stack([band, axis], -1), 3), normals)
    ids[crate] = CRATE_ID
    return colour, t, ids


def camera_poses(spec: SceneSpec, rng: np.random.Generator) -> list[np.ndarray]:
    n = spec.n_train + spec.n_test
    azimuth = np.deg2rad(np.arange(n) * 137.50776) + rng.uniform(0, 0.1, n)  # golden-angle spread
    low, high = np.deg2rad(spec.elevation_deg)
    elevation = low + (high - low) * rng.permutation(np.linspace(0.0, 1.0, n))
    eyes = LOOK_AT + spec.radius * np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                              np.sin(elevation)], -1)
    return [look_at(eye, LOOK_AT) for eye in eyes]


def loose_box(tight: np.ndarray, growth: float) -> np.ndarray:
    pad = 0.5 * growth * (tight[1] - tight[0])
    return np.stack([tight[0] - pad, tight[1] + pad])


def true_mesh(name: str) -> TriMesh:
    """The object's surface as a mesh, for the surface metrics: an icosphere five times
    subdivided (its faces lie within 0.002 cm of the sphere) or the crate's box."""
    import trimesh

    shape = (trimesh.creation.icosphere(subdivisions=5, radius=SPHERE_RADIUS).apply_translation(SPHERE_CENTRE)
             if name == "sphere" else trimesh.creation.box(bounds=CRATE))
    return TriMesh(np.asarray(shape.vertices, dtype=np.float64), np.asarray(shape.faces, dtype=np.int64))


def write_analytic_scene(out_dir: Path, spec: SceneSpec = SceneSpec()) -> Path:
    """Ray-cast the scene and write it as a dataset folder (docs/interface.md) at ``out_dir``."""
    rng = np.random.default_rng(spec.seed)
    focal = 0.5 * spec.width / np.tan(np.deg2rad(spec.fov_deg) / 2)
    intrinsics = Intrinsics(fl_x=focal, fl_y=focal, cx=spec.width / 2, cy=spec.height / 2, w=spec.width, h=spec.height)
    v, u = np.meshgrid(np.arange(spec.height) + 0.5, np.arange(spec.width) + 0.5, indexing="ij")
    camera_dirs = np.stack([(u - intrinsics.cx) / focal, -(v - intrinsics.cy) / focal, -np.ones_like(u)], -1).reshape(-1, 3)
    tight = {"sphere": np.stack([SPHERE_CENTRE - SPHERE_RADIUS, SPHERE_CENTRE + SPHERE_RADIUS]), "crate": CRATE}
    ids = {"sphere": SPHERE_ID, "crate": CRATE_ID}
    with DatasetWriter(out_dir) as writer:
        objects = []
        for name in spec.objects:
            write_ply(writer.staged(f"meshes/{name}.ply"), true_mesh(name))
            objects.append(SceneObject(ids[name], name, loose_box(tight[name], spec.loose_growth), tight[name],
                                       mesh_path=writer.final(f"meshes/{name}.ply")))
        frames = []
        for index, c2w in enumerate(camera_poses(spec, rng)):
            directions = camera_dirs @ c2w[:3, :3].T
            z_per_distance = 1.0 / np.linalg.norm(directions, axis=-1)
            directions = directions * z_per_distance[:, None]
            colour, distance, instance = cast(np.broadcast_to(c2w[:3, 3], directions.shape), directions, spec.objects)
            depth = np.where(np.isfinite(distance), distance * z_per_distance, 0.0)
            stem = f"{index:04d}"
            shape = (spec.height, spec.width)
            io.write_rgb(writer.staged(f"images/{stem}.png"), np.round(255 * colour.reshape(*shape, 3)).astype(np.uint8))
            io.write_depth(writer.staged(f"depth/{stem}.npy"), depth.reshape(shape).astype(np.float32))
            io.write_instances(writer.staged(f"instances/{stem}.png"), instance.reshape(shape))
            split = "train" if index < spec.n_train else "test"
            amodal = {}
            for obj in objects if split == "test" else []:  # each object alone, for evaluation
                _, alone_distance, alone_ids = cast(np.broadcast_to(c2w[:3, 3], directions.shape), directions, (obj.name,))
                covered = alone_ids == obj.id
                alone_depth = np.where(covered, alone_distance * z_per_distance, 0.0)
                io.write_mask(writer.staged(f"amodal/{stem}_{obj.id}.png"), covered.reshape(shape))
                io.write_depth(writer.staged(f"amodal/{stem}_{obj.id}.npy"), alone_depth.reshape(shape).astype(np.float32))
                amodal[obj.id] = AmodalTruth(writer.final(f"amodal/{stem}_{obj.id}.png"), writer.final(f"amodal/{stem}_{obj.id}.npy"))
            frames.append(Frame(image_path=writer.final(f"images/{stem}.png"), depth_path=writer.final(f"depth/{stem}.npy"),
                                instance_path=writer.final(f"instances/{stem}.png"),
                                gt_instance_path=writer.final(f"instances/{stem}.png"),
                                transform_matrix=c2w, gt_transform_matrix=c2w, split=split, gt_amodal=amodal))
        writer.commit(Dataset(root=writer.out_dir, intrinsics=intrinsics, frames=frames, objects=objects,
                              provenance=[{"stage": "analytic_scene", "config": {"seed": spec.seed}, "seed": spec.seed}]))
    return Path(out_dir)


def write_blender_capture(dataset_dir: Path, out_dir: Path, object_id: int = SPHERE_ID) -> Path:
    """The analytic dataset at ``dataset_dir`` in NeRF's Blender layout: ``transforms_train.json``,
    ``transforms_val.json`` (one frame) and ``transforms_test.json`` with ``camera_angle_x`` and
    OpenGL camera-to-world matrices, frames naming their images without the extension
    (``./train/r_0``), RGBA PNGs whose alpha is the object's mask."""
    import cv2

    from objnerf.dataset import load_dataset

    dataset = load_dataset(dataset_dir)
    k = dataset.intrinsics
    angle = 2.0 * np.arctan(k.w / (2.0 * k.fl_x))
    splits = {"train": dataset.split("train"), "val": dataset.split("test")[:1], "test": dataset.split("test")}
    for split, frames in splits.items():
        (out_dir / split).mkdir(parents=True, exist_ok=True)
        records = []
        for index, frame in enumerate(frames):
            alpha = np.where(io.read_instances(frame.instance_path) == object_id, 255, 0).astype(np.uint8)
            rgba = np.concatenate([io.read_rgb(frame.image_path), alpha[..., None]], axis=-1)
            cv2.imwrite(str(out_dir / split / f"r_{index}.png"), np.ascontiguousarray(rgba[:, :, [2, 1, 0, 3]]))
            records.append({"file_path": f"./{split}/r_{index}", "rotation": 0.0,
                            "transform_matrix": np.asarray(frame.transform_matrix).tolist()})
        (out_dir / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": angle, "frames": records}, indent=1))
    return out_dir


if __name__ == "__main__":
    names = tuple(sys.argv[2:]) or SceneSpec.objects
    write_analytic_scene(Path(sys.argv[1]), SceneSpec(objects=names))
