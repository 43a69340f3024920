"""A real segmenter on the RGB image, standing in for the paper's MaskRCNN (whose pretrained
weights cannot be downloaded here): OpenCV's GrabCut, initialised from each object's loose box
projected into the image.

GrabCut models foreground and background colours with Gaussian mixtures and cuts a graph
between them, so its errors are the real kind: it bleeds into background of similar colour,
leaves holes, and misses thin parts. With ``use_depth``, two cues from the depth map mark sure
background first: pixels whose back-projected point falls outside the object's loose box, and
pixels on the dominant horizontal plane of the view (the table top, found by RANSAC among planes
within 10 degrees of level), as a robot that knows gravity and its support surface would.
"""

from __future__ import annotations

import cv2
import numpy as np

from objnerf.dataset import Frame, Intrinsics, SceneObject
from objnerf.geometry import pixel_rays, project

CROP_MARGIN = 0.25  # GrabCut runs on the projected box grown by this fraction a side
PLANE_DISTANCE = 0.004  # metres: points this close to the dominant plane count as on it


def projected_box(obj: SceneObject, c2w: np.ndarray, intrinsics: Intrinsics) -> tuple[int, int, int, int] | None:
    """The image rectangle ``(x0, y0, x1, y1)`` (exclusive end) covering the loose aabb's corners,
    clipped to the image; None when the box is behind the camera or off the image."""
    corners = np.array([[x, y, z] for x in obj.aabb[:, 0] for y in obj.aabb[:, 1] for z in obj.aabb[:, 2]])
    xy, z = project(corners, c2w, intrinsics.fl_x, intrinsics.fl_y, intrinsics.cx, intrinsics.cy)
    if np.any(z <= 0.01):
        return None
    x0, y0 = np.floor(xy.min(axis=0)).astype(int)
    x1, y1 = np.ceil(xy.max(axis=0)).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, intrinsics.w), min(y1, intrinsics.h)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def back_project_view(frame: Frame, depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """H x W x 3 world points of a depth map, with the frame's training pose."""
    v, u = np.mgrid[0:intrinsics.h, 0:intrinsics.w]
    origins, directions = pixel_rays(frame.transform_matrix, intrinsics.fl_x, intrinsics.fl_y,
                                     intrinsics.cx, intrinsics.cy, u, v)
    return origins + depth[..., None] * directions


def dominant_plane(points: np.ndarray, valid: np.ndarray, seed: int, trials: int = 300) -> np.ndarray:
    """Pixels on the near-horizontal plane that most valid points lie on (RANSAC over 3-point
    planes whose normal is within 10 degrees of world +Z)."""
    rng = np.random.default_rng(seed)
    candidates = points[valid]
    if len(candidates) < 3:
        return np.zeros(valid.shape, bool)
    probe = candidates[rng.choice(len(candidates), size=min(4000, len(candidates)), replace=False)]
    best_normal, best_offset, best_count = None, 0.0, -1
    for _ in range(trials):
        a, b, c = probe[rng.choice(len(probe), size=3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-12:
            continue
        normal /= norm
        if abs(normal[2]) < np.cos(np.deg2rad(10.0)):
            continue
        count = int((np.abs(probe @ normal - normal @ a) < PLANE_DISTANCE).sum())
        if count > best_count:
            best_normal, best_offset, best_count = normal, float(normal @ a), count
    if best_normal is None:
        return np.zeros(valid.shape, bool)
    return valid & (np.abs(points @ best_normal - best_offset) < PLANE_DISTANCE)


def grabcut_object(rgb: np.ndarray, box: tuple[int, int, int, int], iterations: int,
                   sure_background: np.ndarray | None, seed: int) -> np.ndarray:
    """GrabCut in a crop around ``box``; returns a full-size boolean foreground mask."""
    height, width = rgb.shape[:2]
    x0, y0, x1, y1 = box
    mx, my = int(CROP_MARGIN * (x1 - x0)) + 2, int(CROP_MARGIN * (y1 - y0)) + 2
    cx0, cy0, cx1, cy1 = max(0, x0 - mx), max(0, y0 - my), min(width, x1 + mx), min(height, y1 + my)
    crop = np.ascontiguousarray(rgb[cy0:cy1, cx0:cx1, ::-1])  # OpenCV wants BGR
    labels = np.full(crop.shape[:2], cv2.GC_BGD, np.uint8)
    labels[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0] = cv2.GC_PR_FGD
    if sure_background is not None:
        labels[sure_background[cy0:cy1, cx0:cx1]] = cv2.GC_BGD
    if not np.any(labels == cv2.GC_PR_FGD) or not np.any(labels == cv2.GC_BGD):
        return np.zeros((height, width), bool)
    cv2.setRNGSeed(seed)
    background_model, foreground_model = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(crop, labels, None, background_model, foreground_model, iterations, cv2.GC_INIT_WITH_MASK)
    mask = np.zeros((height, width), bool)
    mask[cy0:cy1, cx0:cx1] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    return mask


def segment_frame(rgb: np.ndarray, depth: np.ndarray | None, frame: Frame, objects: list[SceneObject],
                  intrinsics: Intrinsics, iterations: int, use_depth: bool, seed: int) -> np.ndarray:
    """An instance map for one frame. Where two objects' segments overlap, the object whose box
    centre is nearer the camera wins (it is the one in front)."""
    ids = np.zeros((intrinsics.h, intrinsics.w), np.uint16)
    camera = frame.transform_matrix[:3, 3]
    order = sorted(objects, key=lambda o: -np.linalg.norm(o.aabb.mean(axis=0) - camera))  # far to near
    points = on_plane = None
    if use_depth and depth is not None:
        points = back_project_view(frame, depth, intrinsics)
        on_plane = dominant_plane(points, depth > 0, seed)
    for obj in order:
        box = projected_box(obj, frame.transform_matrix, intrinsics)
        if box is None:
            continue
        background = None
        if points is not None:
            in_box = (depth > 0) & np.all((points >= obj.aabb[0]) & (points <= obj.aabb[1]), axis=-1)
            background = ~in_box | on_plane
        mask = grabcut_object(rgb, box, iterations, background, seed + obj.id)
        ids[mask] = obj.id  # nearer objects are painted later and win
    return ids
