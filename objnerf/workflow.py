"""The study as data: experiments (``objnerf/conf/experiment``) and profiles (``objnerf/conf/profile``) expanded
into the datasets and training runs they need, and the stage arguments of each.

The Snakefile asks this module what to build; the report asks it what was built. Neither
repeats an axis: they live in ``objnerf/conf/`` only.

Paths (under the results folder):

- ``datasets/{scene}/render``: one render per scene and camera rig, e.g. ``single-cup-r0.6``
  or ``diorama-constrained``, with as many training views as the largest view count any run of
  the profile uses (smaller counts are prefixes);
- ``datasets/{scene}/poses_{poses}``: ``ideal``, ``noise-t{metres}-r{degrees}-s{seed}`` or
  ``sfm``; ``datasets/{scene}/poses_{poses}__masks_{masks}``: ``ideal``,
  ``noise-{iou}-s{seed}`` or ``segmenter``;
- ``runs/{scene}/poses_{poses}__masks_{masks}/{split}/{object}_v{views}_d{depth}_x{extr}_s{seed}``,
  with ``_robust`` appended for the mask-robust training mode (``train.robust_masks``), then
  ``_paper`` or ``_ours``: the method (:data:`METHODS`).
"""

from __future__ import annotations

import argparse
import itertools
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from objnerf.cli import CONF_DIR as CONF
from objnerf.config import flatten


@dataclass
class ExperimentAxes:
    n_views: list[int] = MISSING
    depth: list[bool] = MISSING
    seed: list[int] = field(default_factory=lambda: [0])
    radius: list[float] = field(default_factory=lambda: [0.6])
    target_iou: list[float] = field(default_factory=lambda: [1.0])
    sigma_t_cm: list[float] = field(default_factory=lambda: [0.0])
    sigma_r_deg: list[float] = field(default_factory=lambda: [0.0])
    extrinsics: list[bool] = field(default_factory=lambda: [False])
    robust: list[bool] = field(default_factory=lambda: [False])  # train.robust_masks (ours: never with method=paper)
    method: list[str] = field(default_factory=lambda: ["ours"])  # METHODS


@dataclass
class Experiment:
    name: str = MISSING
    scene: str = MISSING  # single | diorama
    cameras: str = MISSING  # hemisphere | constrained
    objects: list[str] = MISSING
    poses: list[str] = MISSING  # ideal | noise | sfm
    masks: list[str] = MISSING  # ideal | noise | segmenter
    eval_split: str = MISSING
    axes: ExperimentAxes = field(default_factory=ExperimentAxes)
    render: Optional[dict[str, Any]] = None  # render.* overrides for this experiment's scenes


@dataclass
class Profile:
    name: str = MISSING
    render: dict[str, Any] = field(default_factory=dict)
    n_test: int = MISSING
    train: dict[str, Any] = field(default_factory=dict)
    eval: dict[str, Any] = field(default_factory=dict)
    experiments: dict[str, Any] = field(default_factory=dict)
    only: Optional[list[str]] = None  # run just these experiments (default: all of objnerf/conf/experiment)
    methods: Optional[list[str]] = None  # every experiment runs these methods (profile=paper: [paper])


# paper: the paper's method exactly (objnerf/conf/train/paper.yaml: its loss, nothing of ours);
# ours: the project's default training, with what we add beyond the paper
METHODS = ("paper", "ours")
METHOD_TRAIN_CONFIG = {"paper": ["train=paper"], "ours": []}


def profiles() -> list[str]:
    return sorted(p.stem for p in (CONF / "profile").glob("*.yaml"))


def profile_file(name: str) -> Path:
    """``objnerf/conf/profile/NAME.yaml``, or a user's own profile given as a path to a YAML file."""
    if name.endswith((".yaml", ".yml")):
        path = Path(name)
        if not path.is_file():
            raise ValueError(f"profile={name!r}: no such file")
        return path
    if name not in profiles():
        raise ValueError(f"profile={name!r} is unknown; allowed: {', '.join(profiles())}, or a path to a profile YAML")
    return CONF / "profile" / f"{name}.yaml"


def load_profile(name: str) -> tuple[Profile, dict[str, Experiment]]:
    """The profile and its experiments (each experiment's YAML with the profile's overrides
    merged over it); unknown keys fail here, before any job runs."""
    try:
        profile: Profile = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Profile),
                                                               OmegaConf.load(profile_file(name))))
    except OmegaConfBaseException as err:
        raise ValueError(f"profile {name}: {' '.join(str(err).split())}") from None
    experiments = {}
    for path in sorted((CONF / "experiment").glob("*.yaml")):
        merged = OmegaConf.merge(OmegaConf.structured(Experiment), OmegaConf.load(path),
                                 profile.experiments.get(path.stem, {}))
        experiments[path.stem] = OmegaConf.to_object(merged)
    unknown = (set(profile.experiments) | set(profile.only or [])) - set(experiments)
    if unknown:
        raise ValueError(f"profile {name}: unknown experiments {sorted(unknown)}; known: {sorted(experiments)}")
    if profile.only is not None:
        experiments = {key: value for key, value in experiments.items() if key in profile.only}
    for experiment in experiments.values():
        if profile.methods is not None:
            experiment.axes.method = list(profile.methods)
        unknown = set(experiment.axes.method) - set(METHODS)
        if unknown or not experiment.axes.method:
            raise ValueError(f"profile {name}: experiment {experiment.name}: method must be among {', '.join(METHODS)}, "
                             f"got {experiment.axes.method}")
    return profile, experiments


@dataclass(frozen=True)
class Run:
    experiment: str
    scene: str
    poses: str
    masks: str
    split: str
    object: str
    n_views: int
    depth: bool
    extrinsics: bool
    seed: int
    robust: bool
    method: str  # METHODS
    axes: tuple  # (name, value) pairs of this run's position on its experiment's axes

    @property
    def dataset(self) -> str:
        return f"datasets/{self.scene}/poses_{self.poses}__masks_{self.masks}"

    @property
    def run_dir(self) -> str:
        return (f"runs/{self.scene}/poses_{self.poses}__masks_{self.masks}/{self.split}/"
                f"{self.object}_v{self.n_views}_d{int(self.depth)}_x{int(self.extrinsics)}_s{self.seed}"
                + ("_robust" if self.robust else "") + f"_{self.method}")


def _number(value: float) -> str:
    return f"{value:g}"


def expand(experiment: Experiment) -> list[Run]:
    """Every training run of an experiment: the product of its axes, except that the pose
    experiment varies translation and rotation noise separately (the paper's two panels), and that
    the mask-robust mode, ours, is never combined with the paper's method."""
    axes = experiment.axes
    if experiment.scene == "single":
        scenes = [(f"single-{obj}-r{_number(r)}", obj, {"radius": r}) for obj in experiment.objects for r in axes.radius]
    else:
        scenes = [("diorama-constrained", obj, {}) for obj in experiment.objects]
    pose_settings: list[tuple[str, str, dict]] = []
    for kind in experiment.poses:
        if kind == "noise":
            settings = [(t, 0.0) for t in axes.sigma_t_cm] + [(0.0, r) for r in axes.sigma_r_deg if r != 0]
            for sigma_t_cm, sigma_r in dict.fromkeys(settings):
                for seed in axes.seed:
                    pose_settings.append((f"noise-t{_number(sigma_t_cm / 100)}-r{_number(sigma_r)}-s{seed}", kind,
                                          {"sigma_t_cm": sigma_t_cm, "sigma_r_deg": sigma_r}))
        else:
            pose_settings.append((kind, kind, {}))
    mask_settings: list[tuple[str, str, dict]] = []
    for kind in experiment.masks:
        if kind == "noise":
            for iou in axes.target_iou:
                name = "ideal" if iou >= 1.0 else None
                for seed in axes.seed:
                    mask_settings.append((name or f"noise-{_number(iou)}-s{seed}", kind, {"target_iou": iou}))
        else:
            mask_settings.append((kind, kind, {}))
    runs = []
    for (scene, obj, scene_axes), (poses, pose_kind, pose_axes), (masks, mask_kind, mask_axes), n_views, depth, extr, seed, \
            robust, method in itertools.product(scenes, pose_settings, mask_settings, axes.n_views, axes.depth, axes.extrinsics,
                                                axes.seed, axes.robust, axes.method):
        if robust and method == "paper":
            continue
        values = {"poses_kind": pose_kind, "masks_kind": mask_kind, **scene_axes, **pose_axes, **mask_axes}
        runs.append(Run(experiment.name, scene, poses, masks, experiment.eval_split, obj, n_views, depth, extr, seed,
                        robust, method, tuple(sorted(values.items()))))
    return list(dict.fromkeys(runs))


def all_runs(experiments: dict[str, Experiment]) -> list[Run]:
    return [run for experiment in experiments.values() for run in expand(experiment)]


@dataclass(frozen=True)
class TrainBatch:
    """Training runs of one dataset and split that one process trains (:mod:`objnerf.train.batch`)."""

    runs: tuple[Run, ...]

    @property
    def dataset(self) -> str:
        return self.runs[0].dataset

    @property
    def name(self) -> str:
        """Its log's and benchmark file's path: the first run's, with ``+K`` for the K runs after it
        (:func:`objnerf.job_resources.runs_in_benchmark` reads it back)."""
        first = self.runs[0]
        more = f"+{len(self.runs) - 1}" if len(self.runs) > 1 else ""
        return f"{first.scene}/{first.poses}__{first.masks}/{first.split}/{Path(first.run_dir).name}{more}"


def train_batches(runs: list[Run], size: int) -> list[TrainBatch]:
    """The runs (each run folder once) in batches of at most ``size`` runs of one dataset and split,
    each dataset's runs split as evenly as that allows (14 runs at 4: 3, 4, 3 and 4).

    >>> profile, experiments = load_profile("smoke")
    >>> [len(b.runs) for b in train_batches(all_runs(experiments), 4) if b.dataset.endswith("cup-r0.6/poses_ideal__masks_ideal")]
    [3, 4, 3, 4]
    """
    if size < 1:
        raise ValueError(f"train_batch must be at least 1, got {size}")
    groups: dict[tuple[str, str], dict[str, Run]] = {}
    for run in runs:
        groups.setdefault((run.dataset, run.split), {}).setdefault(run.run_dir, run)
    batches = []
    for key in sorted(groups):
        group = [groups[key][run_dir] for run_dir in sorted(groups[key])]
        count = -(-len(group) // size)  # ceil
        bounds = [len(group) * i // count for i in range(count + 1)]
        batches += [TrainBatch(tuple(group[start:end])) for start, end in zip(bounds, bounds[1:])]
    return batches


# ----------------------------------------------------------------------------- stage arguments


def _overrides(prefix: str, values: dict) -> list[str]:
    """Hydra ``key=value`` arguments for a (nested) block of a profile (a null as Hydra's ``null``)."""
    return [f"{key}={'null' if value is None else value}" for key, value in flatten(values, prefix).items()]


def render_args(scene: str, profile: Profile, experiments: dict[str, Experiment]) -> list[str]:
    runs = [r for r in all_runs(experiments) if r.scene == scene]
    if not runs:
        raise ValueError(f"no run of profile {profile.name} uses scene {scene!r}")
    n_train = max(r.n_views for r in runs)
    render = dict(profile.render)
    for experiment in experiments.values():
        if any(r.experiment == experiment.name for r in runs) and experiment.render:
            render.update(experiment.render)
    match = re.fullmatch(r"single-(?P<object>\w+)-r(?P<radius>[\d.]+)", scene)
    if match:
        cameras = ["scene=single", f"scene.object={match['object']}", "cameras=hemisphere", f"cameras.radius={match['radius']}"]
    elif scene == "diorama-constrained":
        cameras = ["scene=diorama", "cameras=constrained"]
    else:
        raise ValueError(f"unknown scene id {scene!r}")
    return [*cameras, f"cameras.n_train={n_train}", f"cameras.n_test={profile.n_test}", *_overrides("render.", render)]


def poses_args(poses: str, threads: int = 0) -> list[str]:
    """``threads``: what the job may use (structure-from-motion is the only threaded kind; 0: all)."""
    match = re.fullmatch(r"noise-t(?P<t>[\d.e-]+)-r(?P<r>[\d.e-]+)-s(?P<seed>\d+)", poses)
    if match:
        return ["poses=noise", f"poses.sigma_t={match['t']}", f"poses.sigma_r_deg={match['r']}", f"seed={match['seed']}"]
    if poses == "sfm":
        return ["poses=sfm", f"poses.threads={threads}"]
    if poses == "ideal":
        return ["poses=ideal"]
    raise ValueError(f"unknown poses id {poses!r}")


def masks_args(masks: str) -> list[str]:
    match = re.fullmatch(r"noise-(?P<iou>[\d.]+)-s(?P<seed>\d+)", masks)
    if match:
        return ["masks=noise", f"masks.target_iou={match['iou']}", f"seed={match['seed']}"]
    if masks in ("ideal", "segmenter"):
        return [f"masks={masks}"]
    raise ValueError(f"unknown masks id {masks!r}")


RUN_NAME = re.compile(r"(?P<object>\w+?)_v(?P<views>\d+)_d(?P<depth>[01])_x(?P<extr>[01])_s(?P<seed>\d+)(?P<robust>_robust)?"
                      r"_(?P<method>paper|ours)")


def train_args(split: str, run_name: str, profile: Profile, threads: int = 0) -> list[str]:
    match = RUN_NAME.fullmatch(run_name)
    if not match:
        raise ValueError(f"unknown run name {run_name!r}")
    return [*METHOD_TRAIN_CONFIG[match["method"]],
            f"object={match['object']}", f"train.n_views={match['views']}", f"train.depth={bool(int(match['depth']))}",
            f"train.optimize_extrinsics={bool(int(match['extr']))}", f"seed={match['seed']}", f"eval.split={split}",
            f"train.robust_masks={match['robust'] is not None}",
            f"train.threads={threads}", *_overrides("train.", profile.train), *_overrides("eval.", profile.eval)]


def check_stage_configs(profile: Profile, experiments: dict[str, Experiment]) -> None:
    """Compose every stage's config the profile will ask for, now: an unknown or mistyped key in
    the profile (``train: {stpes: 5}``) fails before any job runs, naming the key, instead of
    when the first training job starts after hours of rendering."""
    from hydra.errors import HydraException

    from objnerf.cli import compose

    runs = all_runs(experiments)
    stages = [("render", ["out_dir=x", *render_args(scene, profile, experiments)]) for scene in dict.fromkeys(r.scene for r in runs)]
    stages += [("poses", ["in_dir=x", "out_dir=y", *poses_args(p)]) for p in dict.fromkeys(r.poses for r in runs)]
    stages += [("masks", ["in_dir=x", "out_dir=y", *masks_args(m)]) for m in dict.fromkeys(r.masks for r in runs)]
    stages += [("train", ["data=x", "out_dir=y", *train_args(run.split, Path(run.run_dir).name, profile)])
               for run in {(r.split, r.method): r for r in runs}.values()]
    for stage, args in stages:
        try:
            compose(stage, args)
        except (HydraException, OmegaConfBaseException) as err:
            message = " ".join(str(err).split()).split(" To append")[0]
            raise ValueError(f"profile {profile.name}: the {stage} stage rejects its config: {message}") from None


# ----------------------------------------------------------------------------- a user's own scene


@dataclass(frozen=True)
class UserScene:
    """``snakemake user_scene --config scene=PATH format=colmap|nerfstudio|blender instances=DIR|alpha ...``:
    a capture to ingest, train one NeRF per object of, and report on (``results/user/NAME/``)."""

    name: str
    source: str
    format: str
    instances: str
    depths: Optional[str] = None
    depth_scale: Optional[float] = None
    objects: Optional[str] = None
    background: Optional[str] = None  # instances=alpha: "R,G,B" in 0..1, or "random"
    drop_missing: bool = False
    train: tuple[str, ...] = ()  # extra train-stage overrides, e.g. ("train.steps=500",)

    @property
    def folder(self) -> str:
        return f"user/{self.name}"


def user_scene(config: dict) -> UserScene:
    """The user's scene from the workflow config, or a ValueError saying what is missing."""
    missing = [key for key in ("scene", "format", "instances") if not config.get(key)]
    if missing:
        raise ValueError(f"user_scene needs --config {' '.join(f'{k}=...' for k in missing)} "
                         "(scene=PATH format=colmap|nerfstudio|blender instances=DIR|alpha [depths=DIR depth_scale=0.001] "
                         "[objects=FILE.json] [background=R,G,B|random] [drop_missing=true])")
    source = Path(config["scene"]).absolute()
    name = config.get("name") or source.name
    if not re.fullmatch(r"[A-Za-z0-9._\-]+", name):
        raise ValueError(f"name={name!r}: a scene name may hold letters, digits, '.', '_' and '-' only (give --config name=...)")
    absolute = lambda key: None if not config.get(key) else str(Path(config[key]).absolute())
    instances = "alpha" if config["instances"] == "alpha" else absolute("instances")
    return UserScene(name=name, source=str(source), format=config["format"], instances=instances,
                     depths=absolute("depths"), depth_scale=config.get("depth_scale"), objects=absolute("objects"),
                     background=None if config.get("background") in (None, "") else str(config["background"]),
                     drop_missing=bool(config.get("drop_missing", False)),
                     train=tuple(config.get("train_overrides", "").split()))


def ingest_args(scene: UserScene) -> list[str]:
    args = [f"format={scene.format}", f"source={scene.source}", f"instances={scene.instances}"]
    args += [f"{key}={getattr(scene, key)}" for key in ("depths", "depth_scale", "objects") if getattr(scene, key) is not None]
    if scene.background is not None:  # "R,G,B" on the workflow's command line, a list to Hydra
        args.append("background=random" if scene.background == "random" else f"background=[{scene.background}]")
    if scene.drop_missing:
        args.append("drop_missing=true")
    return args


def user_train_args(scene: UserScene, has_depth: bool, threads: int = 0) -> list[str]:
    """One object's run on the ingested scene: scored on its held-out frames, with the depth loss
    exactly when the capture has depth; the user's overrides last, so they win."""
    return ["eval.split=test", f"train.depth={has_depth}", f"train.threads={threads}", *scene.train]


def main(argv: list[str] | None = None) -> int:
    """``python -m objnerf.workflow job-args PROFILE SPLIT RUN``: the overrides the workflow trains
    the run RUN of PROFILE with (one thread), to time or debug that one run by hand outside
    Snakemake with ``python -m objnerf.train``, e.g.::

        python -m objnerf.train data=results/datasets/single-cup-r1.1/poses_ideal__masks_ideal \\
            out_dir=OUT $(python -m objnerf.workflow job-args study test cup_v100_d1_x0_s0_paper)

    RUN is a run folder's name (``OBJECT_vVIEWS_dDEPTH_xEXTRINSICS_sSEED[_robust]_METHOD``).
    """
    parser = argparse.ArgumentParser(prog="python -m objnerf.workflow", description="The study's jobs, for use by hand.")
    commands = parser.add_subparsers(dest="command", required=True)
    job = commands.add_parser("job-args", help="the overrides of one training run of a profile")
    job.add_argument("profile", help="a profile of objnerf/conf/profile, or a path to a profile YAML")
    job.add_argument("split", choices=["test", "train"], help="the split the run is scored on")
    job.add_argument("run", help="a run folder's name, e.g. cup_v100_d1_x0_s0_paper")
    args = parser.parse_args(argv)
    try:
        profile, _ = load_profile(args.profile)
        print(" ".join(train_args(args.split, args.run, profile, threads=1)))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
