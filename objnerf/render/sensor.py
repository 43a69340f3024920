"""A real RGB camera's imperfections, applied to a perfect render (``render.realistic=true``).

Pure numpy, with OpenCV for the warps and the JPEG codec, so every step is tested without
Blender. :func:`capture` runs the chain on the scene-linear RGB that Cycles returns, in the
order light goes through a camera:

1. motion blur: the camera moves during the exposure (:func:`motion_blur`);
2. exposure error: auto-exposure misses by a random factor each frame (:func:`exposure_gain`);
3. vignetting: the lens darkens the image towards its corners (:func:`vignetting`);
4. sensor noise: photon shot noise, read noise, the analogue gain (:func:`sensor_noise`);
5. the sRGB encoding and 8-bit quantisation (:func:`linear_to_srgb8`);
6. optionally JPEG compression (:func:`jpeg_roundtrip`).

Only the colour image is degraded. Depth, instance maps and amodal truth stay ideal: they are
the ground truth the benchmark scores against (a depth sensor's own errors would be another
model). Not modelled: the Bayer mosaic and demosaicing, the ISP's denoising and sharpening,
rolling shutter, lens distortion and defocus, dark current, fixed-pattern noise.

The render stands for the camera's image scaled down to the render's size, so one render pixel
averages several sensor pixels' noise (:func:`pixel_binning`); blur is in render pixels.

Deterministic: every random draw comes from :func:`frame_rng` (the run's seed, the frame index).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from objnerf.dataset import Intrinsics

NOISE_STREAM, MOTION_STREAM = 0, 1  # independent random streams of one frame
FAR_DEPTH = 1e3  # metres: where a pixel without a surface is taken to be (only turns move it)


@dataclass(frozen=True)
class SensorModel:
    """The camera's figures: ``objnerf/conf/render/default.yaml`` (``render.sensor``) says where each
    default comes from."""

    exposure_ms: float  # shutter open time
    camera_speed: float  # m/s, the robot's mean speed along its trajectory
    blur_samples: int  # warped copies averaged over one exposure
    exposure_sigma_stops: float  # spread of the auto-exposure's error
    vignetting: float  # 0: none, 1: the full cos^4 law
    full_well: float  # electrons
    read_noise: float  # electrons, standard deviation
    analog_gain: float  # full-scale output is full_well / analog_gain electrons
    jpeg_quality: int  # 0: no JPEG; 1..100: cv2's quality
    native_width: int  # the sensor's pixels: a smaller render is its image scaled down
    native_height: int


# ----------------------------------------------------------------------------- randomness


def frame_rng(seed: int, index: int, stream: int = NOISE_STREAM) -> np.random.Generator:
    """The random numbers of frame ``index`` of a run seeded ``seed``: the same three numbers
    give the same draws, on every machine (numpy's PCG64 seeded by a SeedSequence)."""
    return np.random.default_rng([seed, index, stream])


# ----------------------------------------------------------------------------- camera motion


def rotation_matrix(rotvec) -> np.ndarray:
    """Rodrigues' formula: R = I + sin(t) K + (1 - cos(t)) K^2, with t = |r| and K the
    cross-product matrix of the unit axis r / t.

    >>> np.round(rotation_matrix([0.0, 0.0, np.pi / 2]) @ [1.0, 0.0, 0.0], 6).tolist()
    [0.0, 1.0, 0.0]
    """
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec)
    if angle < 1e-15:
        return np.eye(3)
    x, y, z = rotvec / angle
    cross = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1.0 - np.cos(angle)) * cross @ cross


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """The inverse of :func:`rotation_matrix` for turns below 180 degrees: t = arccos((tr R - 1) / 2)
    and r = t / (2 sin t) (R32 - R23, R13 - R31, R21 - R12).

    >>> np.round(rotation_vector(rotation_matrix([0.1, -0.2, 0.3])), 12).tolist()
    [0.1, -0.2, 0.3]
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    angle = np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))
    skew = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return skew * 0.5 / np.sinc(angle / np.pi)  # t / sin(t), also as t -> 0


@dataclass(frozen=True)
class CameraMotion:
    """How the camera moves during one exposure, in its own frame: from the start of the
    exposure to its end it turns by the rotation vector ``rotation`` (radians) and moves by
    ``translation`` (metres), at a constant rate."""

    rotation: np.ndarray
    translation: np.ndarray

    def pose_at(self, fraction: float) -> np.ndarray:
        """The camera at ``fraction`` of the exposure from its middle (-1/2: the start, +1/2:
        the end) relative to the camera at mid-exposure: T(a) = [R(a r), a t]."""
        pose = np.eye(4)
        pose[:3, :3] = rotation_matrix(fraction * np.asarray(self.rotation))
        pose[:3, 3] = fraction * np.asarray(self.translation)
        return pose


def step_motion(c2w_from: np.ndarray, c2w_to: np.ndarray) -> CameraMotion:
    """The motion from one camera to another in the first camera's frame:
    D = c2w_from^-1 c2w_to, as (rotation vector of D's turn, D's translation)."""
    step = np.linalg.inv(c2w_from) @ c2w_to
    return CameraMotion(rotation=rotation_vector(step[:3, :3]), translation=step[:3, 3].copy())


def trajectory_motions(poses: np.ndarray, exposure_s: float, speed: float) -> list[CameraMotion]:
    """Each view's motion during its exposure along an ordered trajectory that the camera
    travels at ``speed`` m/s on average, taking equal time between views:
    dt = L / (speed (n - 1)), L the path length through the view centres. View i moves as on its
    step to view i + 1 (the last view: as on its step from the view before), scaled by
    exposure_s / dt. One view, or a camera that never moves, gives no motion.

    >>> poses = np.stack([np.eye(4)] * 3); poses[:, 0, 3] = [0.0, 0.1, 0.2]
    >>> [m.translation[0] for m in trajectory_motions(poses, exposure_s=0.01, speed=1.0)]
    [0.01, 0.01, 0.01]
    """
    poses = np.asarray(poses, dtype=np.float64)
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()) if len(poses) > 1 else 0.0
    if length == 0.0 or speed == 0.0:
        return [CameraMotion(np.zeros(3), np.zeros(3)) for _ in poses]
    scale = exposure_s * speed * (len(poses) - 1) / length  # exposure_s / dt
    motions = []
    for index in range(len(poses)):
        ahead = min(index + 1, len(poses) - 1)  # the last view steps from the one before
        step = step_motion(poses[ahead - 1], poses[ahead])
        motions.append(CameraMotion(scale * step.rotation, scale * step.translation))
    return motions


def random_motion(rng: np.random.Generator, translation_m: float, rotation_rad: float) -> CameraMotion:
    """A motion of the given sizes: a translation of length ``translation_m`` in a uniformly
    random direction, a turn by ``rotation_rad`` about a uniformly random axis (each direction a
    normalised 3-D standard normal draw)."""
    direction, axis = rng.standard_normal((2, 3))
    return CameraMotion(rotation=rotation_rad * axis / np.linalg.norm(axis),
                        translation=translation_m * direction / np.linalg.norm(direction))


def typical_size(motions: list[CameraMotion]) -> tuple[float, float]:
    """The median translation (metres) and turn (radians) of ``motions`` over an exposure."""
    return (float(np.median([np.linalg.norm(m.translation) for m in motions])),
            float(np.median([np.linalg.norm(m.rotation) for m in motions])))


# ----------------------------------------------------------------------------- motion blur


def exposure_maps(depth: np.ndarray, intrinsics: Intrinsics, motion: CameraMotion,
                  fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel's surface point is seen at ``fraction`` of the exposure: the pixel
    centre (u + 1/2, v + 1/2) at z-depth z back-projects to the camera-frame point
    X = z ((u + 1/2 - cx) / fx, -(v + 1/2 - cy) / fy, -1) (OpenGL axes), which the camera at
    T(a) = [R, t] sees at X' = R^T (X - t), that is at pixel
    (cx + fx X'x / -X'z, cy - fy X'y / -X'z) (``geometry.project``). Returned as cv2.remap
    maps (pixel centres at integers: minus 1/2). Pixels without a surface (depth 0) are taken
    as far away, where only the camera's turn moves them."""
    intr = intrinsics
    height, width = depth.shape
    z = np.where(depth > 0, depth, FAR_DEPTH).astype(np.float64)
    x = ((np.arange(width) + 0.5 - intr.cx) / intr.fl_x)[None, :] * z
    y = -((np.arange(height) + 0.5 - intr.cy) / intr.fl_y)[:, None] * z
    pose = motion.pose_at(fraction)
    rotation, (tx, ty, tz) = pose[:3, :3], pose[:3, 3]
    # R^T (X - t), one component at a time (much faster than H x W x 3 matrix products)
    moved = [rotation[0, i] * (x - tx) + rotation[1, i] * (y - ty) + rotation[2, i] * (-z - tz) for i in range(3)]
    ahead = -moved[2]
    map_x = intr.cx + intr.fl_x * moved[0] / ahead - 0.5
    map_y = intr.cy - intr.fl_y * moved[1] / ahead - 0.5
    return map_x.astype(np.float32), map_y.astype(np.float32)


def blur_fractions(samples: int) -> np.ndarray:
    """The instants a_k of the averaged copies, evenly across the exposure.

    >>> blur_fractions(5).tolist()
    [-0.5, -0.25, 0.0, 0.25, 0.5]
    """
    return np.linspace(-0.5, 0.5, samples) if samples > 1 else np.zeros(1)


def motion_blur(linear: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics,
                motion: CameraMotion | None, samples: int) -> np.ndarray:
    """The exposure as the mean of ``samples`` views along the motion:
    B(x) = (1/n) sum_k I(x'_k(x)), x'_k the :func:`exposure_maps` at a_k (:func:`blur_fractions`).
    The copies warp the mid-exposure image with its depth, which holds for blur of a few pixels
    (what the surfaces hide from each other during the exposure is ignored). ``None``: no blur."""
    if motion is None:
        return linear.copy()
    image = np.ascontiguousarray(linear, dtype=np.float32)
    total = np.zeros_like(image)
    for fraction in blur_fractions(samples):
        map_x, map_y = exposure_maps(depth, intrinsics, motion, fraction)
        total += cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return total / len(blur_fractions(samples))


def blur_length_px(depth: np.ndarray, intrinsics: Intrinsics, motion: CameraMotion | None) -> float:
    """The median distance in pixels that a surface point travels during the exposure."""
    if motion is None:
        return 0.0
    start, end = exposure_maps(depth, intrinsics, motion, -0.5), exposure_maps(depth, intrinsics, motion, 0.5)
    return float(np.median(np.hypot(end[0] - start[0], end[1] - start[1])))


# ----------------------------------------------------------------------------- exposure, lens, sensor


def exposure_gain(rng: np.random.Generator, sigma_stops: float) -> float:
    """The auto-exposure's error of one frame: g = 2^e with e ~ N(0, sigma_stops^2) stops."""
    return float(2.0 ** (sigma_stops * rng.standard_normal()))


def vignetting(intrinsics: Intrinsics, strength: float) -> np.ndarray:
    """The lens' falloff V = 1 - s (1 - cos^4 t), t the angle between a pixel centre's ray and
    the optical axis: cos^2 t = 1 / (1 + ((u + 1/2 - cx) / fx)^2 + ((v + 1/2 - cy) / fy)^2).
    s = 1 is a simple lens' natural cos^4 law; less is what lens-shading correction leaves.

    >>> v = vignetting(Intrinsics(fl_x=2.0, fl_y=2.0, cx=1.5, cy=1.5, w=3, h=3), strength=1.0)
    >>> float(v[1, 1]), round(float(v[1, 0]), 4)
    (1.0, 0.64)
    """
    intr = intrinsics
    v, u = np.mgrid[0:intr.h, 0:intr.w]
    cos2 = 1.0 / (1.0 + ((u + 0.5 - intr.cx) / intr.fl_x) ** 2 + ((v + 0.5 - intr.cy) / intr.fl_y) ** 2)
    return (1.0 - strength * (1.0 - cos2**2)).astype(np.float32)


def pixel_binning(width: int, height: int, native_width: int, native_height: int) -> float:
    """How many sensor pixels one pixel of a ``width`` x ``height`` image averages when the camera
    scales its largest crop of that aspect down to that size: b = max(1, s)^2 with
    s = min(native_width / width, native_height / height). (An image larger than the sensor is
    interpolated: its pixels have one sensor pixel's noise.)

    >>> pixel_binning(640, 480, 1920, 1080)  # a 1440 x 1080 crop scaled by 2.25
    5.0625
    """
    scale = min(native_width / width, native_height / height)
    return max(1.0, scale) ** 2


def sensor_noise(linear: np.ndarray, rng: np.random.Generator, full_well: float, read_noise: float,
                 analog_gain: float) -> np.ndarray:
    """The sensor's reading of the linear signal x (1.0: full-scale output). At analogue gain G
    full scale is FWC / G electrons, so a pixel collects n ~ Poisson(x FWC / G) electrons (at most
    FWC: the well is full) and reads y = (n + N(0, sigma_r^2)) G / FWC. Hence E[y] = x below
    saturation and Var[y] = (x FWC / G + sigma_r^2) (G / FWC)^2. Every pixel and channel draws
    independently (no Bayer mosaic). An image pixel that averages b sensor pixels
    (:func:`pixel_binning`) is one pixel of b FWC electrons and sqrt(b) sigma_r read noise."""
    electrons_per_unit = full_well / analog_gain
    expected = np.clip(np.asarray(linear, dtype=np.float64), 0.0, None) * electrons_per_unit
    electrons = np.minimum(rng.poisson(expected), full_well)
    read = electrons + read_noise * rng.standard_normal(expected.shape)
    return read / electrons_per_unit  # float64


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Scene-linear RGB to 8-bit sRGB: clip to [0, 1], the standard piecewise transfer function
    (12.92 x below 0.0031308, else 1.055 x^(1/2.4) - 0.055), round to 1/255.

    >>> linear_to_srgb8(np.array([0.0, 0.18, 1.0, 2.0])).tolist()
    [0, 118, 255, 255]
    """
    x = np.clip(linear, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """The 8-bit RGB image after JPEG encoding at ``quality`` (OpenCV's 1..100) and decoding;
    quality 0 returns it unchanged."""
    if quality == 0:
        return rgb
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV could not JPEG-encode the image")
    return cv2.cvtColor(cv2.imdecode(encoded, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- the whole camera


def capture(linear: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, motion: CameraMotion | None,
            sensor: SensorModel, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """The 8-bit sRGB image a real camera takes of the scene-linear render ``linear`` (steps 1
    to 6 of the module docstring), and what was drawn for it (the exposure gain, the median
    blur length in pixels). The render is the camera's image scaled to the render's size, so
    its pixels average several sensor pixels' noise (:func:`pixel_binning`)."""
    blurred = motion_blur(linear, depth, intrinsics, motion, sensor.blur_samples)
    gain = exposure_gain(rng, sensor.exposure_sigma_stops)
    exposed = blurred * gain * vignetting(intrinsics, sensor.vignetting)[..., None]
    binning = pixel_binning(intrinsics.w, intrinsics.h, sensor.native_width, sensor.native_height)
    read = sensor_noise(exposed, rng, binning * sensor.full_well, np.sqrt(binning) * sensor.read_noise, sensor.analog_gain)
    rgb = jpeg_roundtrip(linear_to_srgb8(read), sensor.jpeg_quality)
    return rgb, {"exposure_gain": gain, "blur_px": blur_length_px(depth, intrinsics, motion)}
