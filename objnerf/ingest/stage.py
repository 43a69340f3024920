"""``python -m objnerf.ingest``: a user's capture as a dataset folder (docs/interface.md).

    python -m objnerf.ingest format=nerfstudio|colmap source=PATH out_dir=D instances=DIR \\
        [depths=DIR depth_scale=0.001] [objects=FILE.json]

The given poses, masks and depth are the only truth, so the ``gt_*`` fields equal them. Frames
are sorted by name and every ``test_every``-th (0, 8, 16, ...) is held out as ``test``, unless
``test_list`` or the capture itself (nerfstudio's ``test_filenames``) names them. ``report.json``
says what was found: the scale check, each object's box and how many points gave it, the frames
that were resampled, the ids that were ignored.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from objnerf import io
from objnerf.cli import stage_main
from objnerf.config import plain
from objnerf.dataset import TRANSFORMS, Dataset, DatasetWriter, Frame, Intrinsics, SceneObject
from objnerf.errors import ConfigError, ObjnerfError
from objnerf.ingest import boxes, scale
from objnerf.ingest.cameras import is_target, pinhole_of, resample, resampling_maps
from objnerf.ingest.capture import Capture, CaptureFrame, read_blender, read_colmap, read_nerfstudio

FORMATS = {"nerfstudio": read_nerfstudio, "colmap": read_colmap, "blender": read_blender}
ALPHA = "alpha"  # instances=alpha: the image's alpha channel (above 0.5) is the mask of object 1
DEPTH_SUFFIXES = (".png", ".npy", ".tif", ".tiff")
ANALYSIS_SIDE = 320  # boxes and the scale check look at views no larger than this


def check_config(cfg: DictConfig) -> None:
    if cfg.format not in FORMATS:
        raise ConfigError("format", f"unknown format {cfg.format!r}; allowed: {', '.join(FORMATS)}")
    if not Path(cfg.source).exists():
        raise ConfigError("source", f"{cfg.source} does not exist")
    for key in ("instances", "depths"):
        if cfg[key] is not None and not (key == "instances" and cfg[key] == ALPHA) and not Path(cfg[key]).is_dir():
            raise ConfigError(key, f"{cfg[key]} is not a folder" + (" (or alpha: the images' alpha channel)" if key == "instances" else ""))
    background(cfg)
    if cfg.depths is not None and cfg.depth_scale is None:
        raise ConfigError("depth_scale", "depths= needs depth_scale= (metres per depth-file unit: 0.001 for "
                          "millimetre PNGs, 1.0 for float metres)")
    if cfg.depth_scale is not None and not cfg.depth_scale > 0:
        raise ConfigError("depth_scale", f"must be positive, got {cfg.depth_scale}")
    if cfg.test_every < 2:
        raise ConfigError("test_every", f"must be at least 2 (every n-th frame is held out), got {cfg.test_every}")
    for key in ("objects", "test_list"):
        if cfg[key] is not None and not Path(cfg[key]).is_file():
            raise ConfigError(key, f"{cfg[key]} is not a file")
    if Path(cfg.out_dir).absolute() == Path(cfg.source).absolute():
        raise ConfigError("out_dir", "must differ from source (the capture is never changed)")


def object_names(cfg: DictConfig) -> tuple[dict[int, str] | None, dict[int, np.ndarray]]:
    """``objects=FILE.json`` as ``{id: name}`` and the boxes it gives, checked; ``(None, {})``
    without it. An entry is a name, ``"1": "ball"``, or a name and a box in the capture's world,
    ``"1": {"name": "mug", "aabb": [[x0, y0, z0], [x1, y1, z1]]}``."""
    if cfg.objects is None:
        return None, {}
    raw = io.read_json(Path(cfg.objects))
    if not isinstance(raw, dict) or not raw:
        raise ObjnerfError(cfg.objects, 'must be a JSON object naming instance ids: {"1": "ball", ...}')
    names: dict[int, str] = {}
    given: dict[int, np.ndarray] = {}
    for key, entry in raw.items():
        name = entry.get("name") if isinstance(entry, dict) else entry
        if not str(key).isdigit() or not 1 <= int(key) <= 65535 or not isinstance(name, str) or not name:
            raise ObjnerfError(cfg.objects, f"entry {key!r}: {entry!r} must map an instance id (1..65535) to a non-empty "
                               'name, or to {"name": NAME, "aabb": [[x0, y0, z0], [x1, y1, z1]]}')
        if name in names.values():
            raise ObjnerfError(cfg.objects, f"name {name!r} is used twice")
        names[int(key)] = name
        if isinstance(entry, dict) and "aabb" in entry:
            box = np.asarray(entry["aabb"], dtype=np.float64) if _is_box(entry["aabb"]) else None
            if box is None or not np.all(np.isfinite(box)) or not np.all(box[1] > box[0]):
                raise ObjnerfError(cfg.objects, f"entry {key!r}: aabb must be [[x0, y0, z0], [x1, y1, z1]] with "
                                   f"every x1 > x0, got {entry['aabb']!r}")
            given[int(key)] = box
    return names, given


def _is_box(value) -> bool:
    return (isinstance(value, list) and len(value) == 2 and all(isinstance(c, list) and len(c) == 3 for c in value)
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for c in value for x in c))


def instance_file(cfg: DictConfig, frame: CaptureFrame) -> Path:
    path = Path(cfg.instances) / f"{frame.name}.png"
    if not path.is_file():
        raise ObjnerfError(frame.image_path, f"image has no mask: expected {path} (one instance-id PNG per image, named like it)")
    return path


def depth_file(cfg: DictConfig, frame: CaptureFrame) -> Path | None:
    if cfg.depths is None:
        return frame.depth_path
    for suffix in DEPTH_SUFFIXES:
        path = Path(cfg.depths) / f"{frame.name}{suffix}"
        if path.is_file():
            return path
    raise ObjnerfError(frame.image_path, f"image has no depth map in {cfg.depths} (expected {frame.name}.png or .npy)")


def background(cfg: DictConfig) -> np.ndarray | None:
    """``background=[R,G,B]`` (0..1) as a colour, or None for ``random`` (a uniform colour per
    pixel, seeded per frame, as Instant-NGP draws one per ray while it trains)."""
    if cfg.background == "random":
        return None
    values = list(cfg.background) if OmegaConf.is_list(cfg.background) or isinstance(cfg.background, list) else []
    ok = len(values) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) and 0 <= c <= 1 for c in values)
    if not ok:
        raise ConfigError("background", f"must be [R,G,B] in 0..1 (such as [0,0,0]) or random, got {cfg.background!r}")
    return np.array(values, dtype=np.float64)


def read_alpha_frame(cfg: DictConfig, path: Path, size: tuple[int, int], index: int) -> tuple[np.ndarray, np.ndarray]:
    """``instances=alpha``: an RGBA image's colour over the background, and its alpha (above 0.5)
    as the mask of object 1."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ObjnerfError(path, "cannot be read as an image")
    if image.ndim != 3 or image.shape[2] != 4:
        raise ObjnerfError(path, "instances=alpha needs RGBA images; this one has no alpha channel")
    if image.shape[:2] != size:
        raise ObjnerfError(path, f"image is {image.shape[1]}x{image.shape[0]}, its camera says {size[1]}x{size[0]}")
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    rgba = image[:, :, [2, 1, 0, 3]].astype(np.float64) / scale
    alpha = rgba[:, :, 3:]
    colour = background(cfg)
    behind = np.random.default_rng([cfg.seed, index]).random(rgba.shape[:2] + (3,)) if colour is None else colour
    rgb = np.round(255.0 * (rgba[:, :, :3] * alpha + behind * (1.0 - alpha))).astype(np.uint8)
    return rgb, (alpha[:, :, 0] > 0.5).astype(np.uint16)


def drop_incomplete_frames(cfg: DictConfig, capture: Capture) -> None:
    """``drop_missing=true``: frames without their mask or depth map leave the capture and join
    ``capture.dropped``; a capture left with no frame is an error."""
    kept = []
    for frame in capture.frames:
        try:
            if cfg.instances != ALPHA:
                instance_file(cfg, frame)
            depth = depth_file(cfg, frame)
            if depth is not None and not depth.is_file():
                raise ObjnerfError(depth, "not found")
            kept.append(frame)
        except ObjnerfError as missing:
            capture.dropped.append({"frame": frame.name, "missing": missing.what})
    if not kept:
        raise ObjnerfError(cfg.source, f"drop_missing=true dropped all {len(capture.frames)} frames (first: "
                           f"{capture.dropped[0]['frame']}: {capture.dropped[0]['missing']})")
    capture.frames = kept


def read_capture_image(path: Path, size: tuple[int, int]) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ObjnerfError(path, "cannot be read as an image")
    if image.shape[:2] != size:
        raise ObjnerfError(path, f"image is {image.shape[1]}x{image.shape[0]}, its camera says {size[1]}x{size[0]}")
    return np.ascontiguousarray(image[:, :, ::-1])


def read_capture_ids(path: Path, size: tuple[int, int]) -> np.ndarray:
    ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if ids is None:
        raise ObjnerfError(path, "cannot be read as an image")
    if ids.ndim != 2 or ids.dtype not in (np.uint8, np.uint16):
        raise ObjnerfError(path, f"mask must be a single-channel 8- or 16-bit PNG of instance ids, got {ids.dtype} with shape {ids.shape}")
    if ids.shape != size:
        raise ObjnerfError(path, f"mask is {ids.shape[1]}x{ids.shape[0]}, its image is {size[1]}x{size[0]}")
    return ids.astype(np.uint16)


def read_capture_depth(path: Path, size: tuple[int, int], depth_scale: float) -> np.ndarray:
    """A depth file in metres (float32), 0 where unknown."""
    if path.suffix == ".npy":
        depth = io.read_depth(path)
    else:
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise ObjnerfError(path, "cannot be read as a depth image")
        if depth.dtype == np.uint8:
            raise ObjnerfError(path, "8-bit depth cannot hold a useful range: use 16-bit PNG (e.g. millimetres) or float .npy")
    if depth.ndim != 2:
        raise ObjnerfError(path, f"depth must be single-channel, got shape {depth.shape}")
    if depth.shape != size:
        raise ObjnerfError(path, f"depth is {depth.shape[1]}x{depth.shape[0]}, its image is {size[1]}x{size[0]}")
    metres = depth.astype(np.float64) * depth_scale
    metres[~np.isfinite(metres) | (metres < 0)] = 0.0
    return metres.astype(np.float32)


def held_out(cfg: DictConfig, capture: Capture) -> tuple[set[str], str]:
    """The names of the test frames and the rule that chose them."""
    names = [frame.name for frame in capture.frames]
    if cfg.test_list is not None:
        listed = {Path(line.strip()).stem for line in Path(cfg.test_list).read_text().splitlines() if line.strip()}
        unknown = sorted(listed - set(names))
        if unknown:
            raise ObjnerfError(cfg.test_list, f"names {len(unknown)} images the capture does not have (first: {unknown[0]!r})")
        return listed, f"test_list {cfg.test_list}"
    if capture.test_names:
        return capture.test_names & set(names), "the capture's test_filenames"
    return {name for index, name in enumerate(names) if index % cfg.test_every == 0}, f"every {cfg.test_every}th frame from the first"


def analysis_view(intrinsics: Intrinsics, c2w: np.ndarray, ids: np.ndarray, depth: np.ndarray | None,
                  observed: np.ndarray | None) -> boxes.MaskedView:
    """A view at most :data:`ANALYSIS_SIDE` pixels on its longer side (nearest neighbour), so that
    a capture of many large images fits in memory while its boxes and scale are found."""
    factor = min(1.0, ANALYSIS_SIDE / max(intrinsics.w, intrinsics.h))
    w, h = max(1, round(intrinsics.w * factor)), max(1, round(intrinsics.h * factor))
    fx, fy = w / intrinsics.w, h / intrinsics.h
    small = Intrinsics(intrinsics.fl_x * fx, intrinsics.fl_y * fy, intrinsics.cx * fx, intrinsics.cy * fy, w, h)
    shrink = (lambda a: cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)) if factor < 1 else (lambda a: a)
    return boxes.MaskedView(small, c2w, shrink(ids), None if depth is None else shrink(depth), observed)


def write_frames(cfg: DictConfig, capture: Capture, target: Intrinsics, names: dict[int, str] | None,
                 depth_scale: float | None, writer: DatasetWriter) -> tuple[list[boxes.MaskedView], int, set[int]]:
    """Each frame's image, instance map and depth, checked, in the target camera, written into
    the staging folder; returns the small views the boxes and the scale are found from, how many
    frames were resampled, and every instance id the masks hold."""
    views, resampled, found_ids = [], 0, set()
    for index, frame in enumerate(tqdm(capture.frames, desc="ingest", unit="frame", dynamic_ncols=True)):
        size = (int(frame.camera.height), int(frame.camera.width))
        if cfg.instances == ALPHA:
            rgb, ids = read_alpha_frame(cfg, frame.image_path, size, index)
        else:
            rgb = read_capture_image(frame.image_path, size)
            ids = read_capture_ids(instance_file(cfg, frame), size)
        depth_path = depth_file(cfg, frame)
        depth = None if depth_path is None else read_capture_depth(depth_path, size, depth_scale)
        if not is_target(frame.camera, target):
            maps = resampling_maps(frame.camera, target)
            rgb, ids = resample(rgb, maps, nearest=False), resample(ids, maps, nearest=True)
            depth = None if depth is None else resample(depth, maps, nearest=True)
            resampled += 1
        found_ids.update(np.unique(ids).tolist())
        if names is not None:
            ids[~np.isin(ids, list(names))] = 0
        io.write_rgb(writer.staged(f"images/{frame.name}.png"), rgb)
        io.write_instances(writer.staged(f"instances/{frame.name}.png"), ids)
        if depth is not None:
            io.write_depth(writer.staged(f"depth/{frame.name}.npy"), depth)
        views.append(analysis_view(target, frame.c2w.copy(), ids, depth, frame.observed))
    return views, resampled, found_ids


def metric_world(cfg: DictConfig, views: list[boxes.MaskedView]) -> tuple[float, dict]:
    """Metres per capture unit (1 unless the depth says otherwise) and the scale report."""
    if not all(view.depth is not None for view in views):
        return 1.0, {"checked": False, "world_units": "capture (no depth to fix the scale)"}
    check = scale.metric_scale([scale.DepthView(v.intrinsics, v.c2w, v.depth) for v in views], cfg.seed)
    near_one = abs(check.scale - 1.0) <= 0.01
    rescale = cfg.metric and check.confirmed and not near_one
    units = "metres" if check.confirmed and (rescale or near_one) else \
        "unconfirmed: the depth maps agree with no scale of the poses"
    return (check.scale if rescale else 1.0), {
        "checked": True, "confirmed": check.confirmed, "metres_per_capture_unit": check.scale, "rescaled": rescale,
        "inlier_fraction": check.inlier_fraction, "inlier_fraction_unscaled": check.inlier_fraction_unscaled,
        "world_units": units}


def scene_objects(cfg: DictConfig, names: dict[int, str] | None, found_ids: set[int], train_views: list[boxes.MaskedView],
                  points: np.ndarray | None, given: dict[int, np.ndarray]) -> tuple[list[SceneObject], dict]:
    """The objects (named, or every id found) with their boxes, and what the boxes came from: the
    box ``objects.json`` gives (metres, used as the loose box as it is), else one found from the
    capture (:func:`objnerf.ingest.boxes.object_box`)."""
    if names is None:
        names = {i: f"object_{i}" for i in sorted(found_ids - {0})}
    missing = [f"{name!r} (id {i})" for i, name in names.items() if i not in found_ids]
    if missing:
        raise ObjnerfError(cfg.objects, f"{', '.join(missing)} appear in no mask")
    if not names:
        raise ObjnerfError(cfg.instances, "no mask holds any object id (0 is background)")
    objects, report = [], {}
    for object_id, name in tqdm(sorted(names.items()), desc="object boxes", unit="object", dynamic_ncols=True):
        if object_id in given:
            box = boxes.ObjectBox(tight=given[object_id], loose=given[object_id], candidates=0, kept=0, source="objects.json")
        else:
            box = boxes.object_box(train_views, object_id, name, points, cfg.seed)
        objects.append(SceneObject(id=object_id, name=name, aabb=box.loose, aabb_tight=box.tight))
        report[name] = {"id": object_id, "from": box.source, "candidate_points": box.candidates,
                        "kept_points": box.kept, "aabb_tight": box.tight.tolist(), "aabb": box.loose.tolist()}
    return objects, report


def ingest(cfg: DictConfig) -> Path:
    check_config(cfg)
    io.check_output_dir(Path(cfg.out_dir), TRANSFORMS)
    start = time.perf_counter()
    capture = FORMATS[cfg.format](Path(cfg.source), cfg.drop_missing)
    if cfg.drop_missing:
        drop_incomplete_frames(cfg, capture)
    names, given_boxes = object_names(cfg)
    depth_scale = cfg.depth_scale if cfg.depth_scale is not None else capture.depth_scale
    test_names, split_rule = held_out(cfg, capture)
    target = pinhole_of(capture.frames[0].camera)
    with DatasetWriter(cfg.out_dir) as writer:
        views, resampled, found_ids = write_frames(cfg, capture, target, names, depth_scale, writer)
        has_depth = all(view.depth is not None for view in views)
        metres_per_unit, scale_report = metric_world(cfg, views)
        for view in views:
            view.c2w[:3, 3] *= metres_per_unit
        points = None if capture.points is None else capture.points * metres_per_unit
        train_views = [view for view, frame in zip(views, capture.frames) if frame.name not in test_names]
        if not train_views or len(train_views) == len(views):
            raise ObjnerfError("test_every", f"{len(views) - len(train_views)} of {len(views)} frames held out: "
                               "a dataset needs training and test frames")
        given = {i: box * metres_per_unit for i, box in given_boxes.items()}  # the capture's units, as the poses
        objects, object_report = scene_objects(cfg, names, found_ids, train_views, points, given)

        frames = []
        for frame, view in zip(capture.frames, views):
            instances = writer.final(f"instances/{frame.name}.png")
            frames.append(Frame(image_path=writer.final(f"images/{frame.name}.png"),
                                depth_path=writer.final(f"depth/{frame.name}.npy") if has_depth else None,
                                instance_path=instances, gt_instance_path=instances,
                                transform_matrix=view.c2w, gt_transform_matrix=view.c2w,
                                split="test" if frame.name in test_names else "train"))
        dataset = Dataset(root=writer.out_dir, intrinsics=target, frames=frames, objects=objects,
                          provenance=[{"stage": "ingest", "config": plain(cfg), "seed": cfg.seed}],
                          extra={"world_units": scale_report["world_units"]})
        report = {"stage": "ingest", "format": cfg.format, "frames": len(frames),
                  "train_frames": len(train_views), "test_frames": len(frames) - len(train_views),
                  "held_out": split_rule, "resampled_frames": resampled, "depth": has_depth,
                  "depth_scale": depth_scale if has_depth else None, "scale": scale_report,
                  "objects": object_report, "capture": capture.notes, "dropped_frames": capture.dropped,
                  "ignored_ids": sorted(found_ids - {0} - {o.id for o in objects}),  # in masks, not named in objects=
                  "runtime_s": time.perf_counter() - start}
        writer.commit(dataset, report)
    return writer.out_dir


@stage_main("ingest")
def main(cfg: DictConfig) -> None:
    out = ingest(cfg)
    report = io.read_json(out / "report.json")
    boxes_found = ", ".join(f"{name} from " + (r["from"] if r["from"] == "objects.json" else f"{r['kept_points']} {r['from']}")
                            for name, r in report["objects"].items())
    units = report["scale"]["world_units"]
    if report["scale"].get("rescaled"):
        units += f" (rescaled by {report['scale']['metres_per_capture_unit']:.4g} to match the depth)"
    dropped = f"; dropped {len(report['dropped_frames'])} frames with missing files (report.json)" if report["dropped_frames"] else ""
    print(f"wrote {out}: {report['train_frames']} training and {report['test_frames']} test frames; "
          f"objects: {boxes_found}; world units: {units}{dropped}")

