"""Camera rigs: where the training and test views are, as camera-to-world matrices.

Pure numpy (no Blender), so the rigs are tested and reused without rendering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from objnerf.dataset import Intrinsics
from objnerf.errors import ConfigError
from objnerf.geometry import look_at

# The R2 sequence (Roberts 2018): the 2-D low-discrepancy sequence from the plastic number.
# Its first n points are evenly spread for every n, which makes view counts nested.
PLASTIC = 1.32471795724474602596
R2_STEP = np.array([1.0 / PLASTIC, 1.0 / PLASTIC**2])


@dataclass
class Rig:
    train: np.ndarray  # n_train x 4 x 4 camera-to-world
    test: np.ndarray  # n_test x 4 x 4
    ordered: bool  # True: the training views are a trajectory in order (sequential matching)


def intrinsics_for(width: int, height: int, fov_x_deg: float) -> Intrinsics:
    """Square pixels, principal point at the image centre, horizontal field of view ``fov_x``."""
    focal = 0.5 * width / np.tan(0.5 * np.deg2rad(fov_x_deg))
    return Intrinsics(fl_x=float(focal), fl_y=float(focal), cx=width / 2, cy=height / 2, w=width, h=height)


def r2_points(count: int, offset: np.ndarray) -> np.ndarray:
    """``count`` points of the R2 sequence in [0, 1)^2, shifted by ``offset`` (mod 1).

    >>> r2_points(2, np.zeros(2)).round(3).tolist()
    [[0.755, 0.57], [0.51, 0.14]]
    """
    index = np.arange(1, count + 1)[:, None]
    return np.mod(offset + index * R2_STEP, 1.0)


def hemisphere_positions(unit: np.ndarray, radius: float, min_elevation_deg: float,
                         max_elevation_deg: float) -> np.ndarray:
    """Map points of [0,1)^2 to the spherical band between two elevations, preserving area
    (z uniform in [sin e_min, sin e_max], azimuth uniform), so even in the square is even there."""
    z_low, z_high = np.sin(np.deg2rad([min_elevation_deg, max_elevation_deg]))
    z = z_low + unit[:, 0] * (z_high - z_low)
    azimuth = 2 * np.pi * unit[:, 1]
    ring = np.sqrt(1 - z**2)
    return radius * np.stack([ring * np.cos(azimuth), ring * np.sin(azimuth), z], axis=1)


def hemisphere_rig(cfg, centre: np.ndarray, seed: int) -> Rig:
    """Training view ``i`` is point ``i`` of one R2 sequence and test views come from a second,
    independently shifted one, so training views never repeat as test views."""
    check_counts(cfg)
    if not 0 <= cfg.min_elevation_deg < cfg.max_elevation_deg <= 90:
        raise ConfigError("cameras.min_elevation_deg", f"need 0 <= min_elevation_deg < max_elevation_deg <= 90, got {cfg.min_elevation_deg} and {cfg.max_elevation_deg}")
    rng = np.random.default_rng(seed)
    train_offset, test_offset = rng.random(2), rng.random(2)
    poses = []
    for count, offset in ((cfg.n_train, train_offset), (cfg.n_test, test_offset)):
        positions = hemisphere_positions(r2_points(count, offset), cfg.radius, cfg.min_elevation_deg, cfg.max_elevation_deg)
        poses.append(np.stack([look_at(centre + p, centre) for p in positions]) if count else np.zeros((0, 4, 4)))
    return Rig(train=poses[0], test=poses[1], ordered=False)


def constrained_rig(cfg, centre: np.ndarray, seed: int) -> Rig:
    """A smooth sweep in front of the scene (on its -y side), like a robot arm's camera: the
    azimuth runs across ``azimuth_range_deg``, the height waves between ``height_min`` and
    ``height_max`` and the look-at point wanders by ``look_jitter``. Test views are drawn at
    random from the same azimuth, height and distance ranges."""
    check_counts(cfg)
    if not 0 < cfg.height_min < cfg.height_max:
        raise ConfigError("cameras.height_min", f"need 0 < height_min < height_max, got {cfg.height_min} and {cfg.height_max}")
    if not 0 < cfg.azimuth_range_deg < 180:
        raise ConfigError("cameras.azimuth_range_deg", f"must be in (0, 180), got {cfg.azimuth_range_deg}")
    if cfg.distance <= 0.3:
        raise ConfigError("cameras.distance", f"must be > 0.3 m to keep the camera off the objects, got {cfg.distance}")
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, size=5)
    half_range = np.deg2rad(cfg.azimuth_range_deg) / 2

    def pose(s: np.ndarray, wave: np.ndarray, distance_scale: np.ndarray, jitter: np.ndarray) -> np.ndarray:
        azimuth = -half_range + 2 * half_range * s
        height = cfg.height_min + (cfg.height_max - cfg.height_min) * wave
        distance = cfg.distance * distance_scale
        eyes = centre + np.stack([distance * np.sin(azimuth), -distance * np.cos(azimuth), height - centre[2]], axis=1)
        return np.stack([look_at(eye, centre + j) for eye, j in zip(eyes, jitter)])

    s = np.linspace(0.0, 1.0, cfg.n_train)
    train = pose(s, 0.5 + 0.5 * np.sin(2 * np.pi * 1.5 * s + phases[0]),
                 1 + 0.08 * np.sin(2 * np.pi * 2 * s + phases[1]),
                 cfg.look_jitter * np.stack([np.sin(2 * np.pi * 3 * s + phases[2]), np.sin(2 * np.pi * 2.5 * s + phases[3]),
                                             0.5 * np.sin(2 * np.pi * 2 * s + phases[4])], axis=1))
    n = cfg.n_test
    test = pose(rng.random(n), rng.random(n), 1 + 0.08 * rng.uniform(-1, 1, n),
                cfg.look_jitter * rng.uniform(-1, 1, (n, 3))) if n else np.zeros((0, 4, 4))
    return Rig(train=train, test=test, ordered=True)


def check_counts(cfg) -> None:
    if cfg.n_train < 1:
        raise ConfigError("cameras.n_train", f"must be at least 1, got {cfg.n_train}")
    if cfg.n_test < 0:
        raise ConfigError("cameras.n_test", f"must be at least 0, got {cfg.n_test}")
    if not 10 <= cfg.fov_x_deg <= 120:
        raise ConfigError("cameras.fov_x_deg", f"must be between 10 and 120 degrees, got {cfg.fov_x_deg}")


RIGS = {"hemisphere": hemisphere_rig, "constrained": constrained_rig}
