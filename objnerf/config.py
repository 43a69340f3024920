"""Structured configs: the type of every key a stage accepts.

The values live in ``objnerf/conf/`` (one YAML per option of a group); the dataclasses here only say
which keys exist and what type each has, so that ``cameras.raduis=1`` or ``train.steps=abc``
fails before any work starts. Each ``objnerf/conf/GROUP/OPTION.yaml`` starts with
``defaults: [OPTION_schema, _self_]`` to pick its schema from :func:`register`.

Range checks (``n_train >= 1``, ``0 < target_iou <= 1``) are done by the stages, which know what
a value means, and fail with :class:`~objnerf.errors.ConfigError` naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

# ----------------------------------------------------------------------------- scene


@dataclass
class SingleScene:
    """One object centred on the table (baseline, instance-noise and pose-noise experiments)."""

    kind: str = "single"
    object: str = MISSING


@dataclass
class DioramaScene:
    """All four objects on one table, close enough to occlude each other (Table II)."""

    kind: str = "diorama"
    objects: list[str] = MISSING


# ----------------------------------------------------------------------------- cameras


@dataclass
class HemisphereCameras:
    """Views spread evenly over the upper hemisphere around the scene centre.

    Training view ``i`` does not depend on ``n_train``, so a smaller view count is a prefix of a
    larger one and a sweep over view counts renders once."""

    kind: str = "hemisphere"
    radius: float = MISSING
    n_train: int = MISSING
    n_test: int = MISSING
    min_elevation_deg: float = MISSING
    max_elevation_deg: float = MISSING
    fov_x_deg: float = MISSING


@dataclass
class ConstrainedCameras:
    """A smooth robot-like path in front of the scene, limited in height and angle."""

    kind: str = "constrained"
    n_train: int = MISSING
    n_test: int = MISSING
    distance: float = MISSING
    azimuth_range_deg: float = MISSING
    height_min: float = MISSING
    height_max: float = MISSING
    look_jitter: float = MISSING
    fov_x_deg: float = MISSING


# ----------------------------------------------------------------------------- render


@dataclass
class SensorSettings:
    """A real RGB camera's imperfections (``objnerf/render/sensor.py``), used when
    ``render.realistic``; ``objnerf/conf/render/default.yaml`` gives each value's source."""

    exposure_ms: float = MISSING
    camera_speed: float = MISSING  # m/s along the trajectory
    blur_samples: int = MISSING
    exposure_sigma_stops: float = MISSING
    vignetting: float = MISSING  # 0: none, 1: the full cos^4 law
    full_well: float = MISSING  # electrons
    read_noise: float = MISSING  # electrons
    analog_gain: float = MISSING
    jpeg_quality: int = MISSING  # 0: off
    native_width: int = MISSING  # the sensor's pixels (a smaller render averages several)
    native_height: int = MISSING


@dataclass
class RenderSettings:
    width: int = MISSING
    height: int = MISSING
    samples: int = MISSING
    threads: int = MISSING  # 0: all cores
    texture_size: int = MISSING
    realistic: bool = MISSING  # false: perfect images; true: through the sensor model
    sensor: SensorSettings = field(default_factory=SensorSettings)


# ----------------------------------------------------------------------------- poses


@dataclass
class IdealPoses:
    kind: str = "ideal"


@dataclass
class NoisePoses:
    """The paper's pose noise: eta ~ N(0, sigma_t^2 I) on the camera centre, and a turn about a
    uniformly random axis through the centre by theta ~ N(0, sigma_r^2)."""

    kind: str = "noise"
    sigma_t: float = MISSING  # metres
    sigma_r_deg: float = MISSING  # degrees


@dataclass
class SfmPoses:
    """Poses estimated by structure-from-motion (pycolmap), aligned to the world by a similarity."""

    kind: str = "sfm"
    features: str = MISSING  # sift | orb
    matcher: str = MISSING  # auto | sequential | exhaustive
    max_features: int = MISSING  # SIFT's keypoints per image
    sequential_overlap: int = MISSING
    threads: int = MISSING
    orb_features: int = MISSING  # ORB's keypoints per image, spread over the grid
    orb_cell_px: int = MISSING  # side of a grid cell, pixels
    orb_fast_threshold: int = MISSING  # FAST's intensity threshold for candidate corners
    orb_ratio: float = MISSING  # Lowe's ratio test on Hamming distances
    guided_matching: bool = MISSING  # SIFT: rematch along the verified epipolar geometry
    verify_max_error_px: float = MISSING  # geometric verification's RANSAC threshold
    init_min_tri_angle_deg: float = MISSING
    mapping_attempts: int = MISSING  # models tried until one passes the quality check
    # the quality check (objnerf/poses/quality.py), without the truth
    min_registered_fraction: float = MISSING
    max_reprojection_error_px: float = MISSING
    min_mean_track_length: float = MISSING
    max_step_ratio: float = MISSING  # ordered trajectories: largest step per frame / median
    max_detour_ratio: float = MISSING  # ordered: a camera off where its neighbours put it / median step
    # localising each test image in the model
    test_match_images: int = MISSING  # training images each test image is matched with (0: all)
    test_max_error_px: float = MISSING
    test_min_inliers: int = MISSING
    test_min_inlier_ratio: float = MISSING


# ----------------------------------------------------------------------------- masks


@dataclass
class IdealMasks:
    kind: str = "ideal"


@dataclass
class NoiseMasks:
    """The paper's generator: circular patches on the boundary until IoU ~ target."""

    kind: str = "noise"
    target_iou: float = MISSING
    tolerance: float = MISSING
    min_pixels: int = MISSING


@dataclass
class SegmenterMasks:
    """A real segmenter on the RGB image, standing in for MaskRCNN."""

    kind: str = "segmenter"
    method: str = MISSING  # grabcut
    iterations: int = MISSING
    use_depth: bool = MISSING


@dataclass
class FileMasks:
    """Instance PNGs made elsewhere, one per frame, named as the dataset's frames."""

    kind: str = "files"
    dir: str = MISSING


# ----------------------------------------------------------------------------- train / eval


@dataclass
class HashGrid:
    """Multiresolution hash encoding; defaults are the paper's Table I."""

    levels: int = MISSING
    log2_table_size: int = MISSING
    features_per_level: int = MISSING
    base_resolution: int = MISSING
    finest_resolution: int = MISSING


@dataclass
class RobustMasks:
    method: str = MISSING  # agreement | trimmed
    warmup_fraction: float = MISSING
    empty_opacity: float = MISSING
    solid_opacity: float = MISSING
    inlier_quantile: float = MISSING


@dataclass
class TrainSettings:
    steps: int = MISSING
    rays_per_step: int = MISSING  # fixed batch; with samples_per_step, the first step's batch
    samples_per_step: Optional[int] = MISSING  # null: fixed rays_per_step; N: Instant-NGP's adaptive batch
    max_rays_per_step: int = MISSING
    positive_fraction: Optional[float] = MISSING  # null: uniform draw (the paper); f: stratified, ours
    robust_masks: bool = MISSING  # ours: ignore rays whose mask the field confidently disputes
    robust: RobustMasks = field(default_factory=RobustMasks)
    n_views: Optional[int] = MISSING  # null: every training view; else the first n_views
    depth: bool = MISSING
    rgb_loss: str = MISSING  # norm: the paper's ||e_rgb||_2 per ray; huber: Instant-NGP's per-channel Huber
    depth_weight: float = MISSING
    surface_colour_weight: float = MISSING  # ours; 0 = the paper's loss
    positive_opacity_weight: float = MISSING  # ours; 0 = the paper's loss
    optimize_extrinsics: bool = MISSING
    lr: float = MISSING
    extrinsics_lr_start: float = MISSING
    extrinsics_lr_end: float = MISSING
    lr_end_fraction: float = MISSING
    lr_start_factor: float = MISSING  # ours: the first steps' learning rate is this times lr ...
    lr_start_steps: int = MISSING     # ... falling exponentially to the schedule's by this step
    adam_betas: list[float] = MISSING
    adam_eps: float = MISSING
    extrinsics_adam_betas: list[float] = MISSING
    extrinsics_adam_eps: float = MISSING
    depth_max_transmittance: float = MISSING
    samples_per_diagonal: int = MISSING
    coarse_samples_per_diagonal: Optional[int] = MISSING  # ours: the first steps march at most this many; null: off
    coarse_march_steps: int = MISSING                     # ... for this many steps
    medium_samples_per_diagonal: Optional[int] = MISSING  # ours: then at most this many; null: off
    medium_march_steps: int = MISSING                     # ... until this step
    early_stop_transmittance: float = MISSING
    occupancy_resolution: int = MISSING
    occupancy_update_every: int = MISSING
    occupancy_update_every_step_until: int = MISSING
    occupancy_refresh_all_until: int = MISSING  # from this step on, refreshes evaluate ...
    occupancy_refresh_unoccupied_share: float = MISSING  # ... every occupied cell and this share of the others
    occupancy_decay: float = MISSING
    occupancy_threshold: float = MISSING
    mlp_width: int = MISSING
    density_unit: str = MISSING  # metre: sigma per metre (ours); box: per unit of the field's box (Instant-NGP's)
    checkpoint_every: int = MISSING
    device: str = MISSING  # auto | cpu | cuda
    kernels: str = MISSING  # auto | fused | reference
    threads: int = MISSING  # 0: every core
    field: HashGrid = field(default_factory=HashGrid)


@dataclass
class MeshSettings:
    resolution: int = MISSING
    level_opacity: float = MISSING
    outer_only: bool = MISSING  # the outer surface: the field's unseen inside filled
    closing_opacity: float = MISSING
    skirt_steps: float = MISSING  # the soft edge left as it is, in marching steps from the outside
    max_faces: Optional[int] = MISSING
    samples: int = MISSING
    visibility_tolerance_m: float = MISSING


@dataclass
class EvalSettings:
    split: str = MISSING  # test | train
    test_poses: str = MISSING  # estimated | ground_truth
    amodal: bool = MISSING  # score against gt_amodal where a frame has it
    occluded: str = MISSING  # leave_out | score: another object's pixels in front, without amodal truth
    max_views: Optional[int] = MISSING
    previews: int = MISSING
    opacity_threshold: float = MISSING
    mesh: MeshSettings = field(default_factory=MeshSettings)


# ----------------------------------------------------------------------------- stage apps


@dataclass
class RenderApp:
    out_dir: str = MISSING
    seed: int = 0
    scene: Any = MISSING
    cameras: Any = MISSING
    render: RenderSettings = field(default_factory=RenderSettings)


@dataclass
class PosesApp:
    in_dir: str = MISSING
    out_dir: str = MISSING
    seed: int = 0
    poses: Any = MISSING


@dataclass
class MasksApp:
    in_dir: str = MISSING
    out_dir: str = MISSING
    seed: int = 0
    masks: Any = MISSING


@dataclass
class TrainApp:
    data: str = MISSING
    object: str = MISSING
    out_dir: str = MISSING
    seed: int = 0
    train: TrainSettings = field(default_factory=TrainSettings)
    eval: EvalSettings = field(default_factory=EvalSettings)


@dataclass
class BenchApp:
    out: str = MISSING
    quick: bool = False
    ttq_width: int = MISSING
    ttq_height: int = MISSING
    budget_s: float = MISSING
    check_every_s: float = MISSING


@dataclass
class ReportApp:
    step: str = MISSING  # aggregate | figures | user
    study: str = MISSING  # the workflow profile (objnerf/conf/profile/NAME.yaml) whose runs to report
    results: str = MISSING
    allow_mixed: bool = False  # pool runs of different commits or compute records (else the report refuses)


@dataclass
class IngestApp:
    """``python -m objnerf.ingest``: a COLMAP or nerfstudio capture as a dataset folder."""

    format: str = MISSING  # nerfstudio | colmap | blender
    source: str = MISSING
    out_dir: str = MISSING
    instances: str = MISSING  # folder of instance-id PNGs named like the images, or alpha
    background: Any = MISSING  # instances=alpha: [R, G, B] in 0..1, or random
    drop_missing: bool = MISSING  # drop frames with a missing file, and list them
    depths: Optional[str] = None  # folder of depth images named like the images
    depth_scale: Optional[float] = None  # depth-file value to metres
    objects: Optional[str] = None  # JSON {"1": "ball", ...} or {"1": {"name": "ball", "aabb": [[...], [...]]}}
    test_every: int = MISSING
    test_list: Optional[str] = None  # text file of held-out image names, one a line
    metric: bool = MISSING  # rescale the world to the depth maps when they disagree
    seed: int = 0


@dataclass
class ExportApp:
    """``python -m objnerf.export``: a dataset folder as a COLMAP model or nerfstudio capture."""

    format: str = MISSING  # colmap | nerfstudio
    in_dir: str = MISSING
    out_dir: str = MISSING
    points_per_view: int = MISSING


GROUP_OPTIONS: dict[str, dict[str, type]] = {
    "scene": {"single": SingleScene, "diorama": DioramaScene},
    "cameras": {"hemisphere": HemisphereCameras, "constrained": ConstrainedCameras},
    "render": {"default": RenderSettings},
    "poses": {"ideal": IdealPoses, "noise": NoisePoses, "sfm": SfmPoses},
    "masks": {"ideal": IdealMasks, "noise": NoiseMasks, "segmenter": SegmenterMasks, "files": FileMasks},
    "train": {"default": TrainSettings, "paper": TrainSettings},
    "eval": {"default": EvalSettings},
}

APPS: dict[str, type] = {"render": RenderApp, "poses": PosesApp, "masks": MasksApp,
                         "train": TrainApp, "bench": BenchApp, "report": ReportApp,
                         "ingest": IngestApp, "export": ExportApp}


def register() -> None:
    """Put every schema in Hydra's ConfigStore (``<option>_schema`` in its group, and
    ``<app>_schema`` at the top)."""
    store = ConfigStore.instance()
    for group, options in GROUP_OPTIONS.items():
        for option, schema in options.items():
            store.store(group=group, name=f"{option}_schema", node=schema)
    for app, schema in APPS.items():
        store.store(name=f"{app}_schema", node=schema)


def plain(cfg: DictConfig) -> dict[str, Any]:
    """A resolved config as plain containers (for JSON provenance and metrics)."""
    return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)  # type: ignore[return-value]


def settings(cfg: DictConfig) -> SimpleNamespace:
    """A resolved config as nested read-by-attribute namespaces, for loops that read it every
    step: an attribute of a ``DictConfig`` costs about 9 us (validation and interpolation on each
    read), a namespace's about 0.05.

    >>> settings(OmegaConf.create({"steps": 2, "robust": {"method": "trimmed"}})).robust.method
    'trimmed'
    """
    def wrap(value):
        if isinstance(value, dict):
            return SimpleNamespace(**{key: wrap(item) for key, item in value.items()})
        return value

    return wrap(plain(cfg))


def flatten(config: dict, prefix: str = "") -> dict:
    """Nested config containers as one level of dotted keys.

    >>> flatten({"train": {"steps": 2, "field": {"levels": 16}}})
    {'train.steps': 2, 'train.field.levels': 16}
    """
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat
