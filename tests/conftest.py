"""Shared fixtures: tiny datasets made in numpy (no Blender) for tests of the format itself, and
renders made once a session with the real Blender (each test that uses one is marked ``blender``,
so ``make test-fast`` leaves it out)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from objnerf import io
from objnerf.dataset import Dataset, DatasetWriter, Frame, Intrinsics, SceneObject
from objnerf.geometry import look_at

REPO = Path(__file__).resolve().parent.parent
WIDTH, HEIGHT = 8, 6


def write_tiny_dataset(out_dir: Path, n_frames: int = 3) -> Path:
    """Two boxes (ids 1 and 2), ``n_frames`` views of 8 x 6 pixels; the last view is a test view."""
    rng = np.random.default_rng(0)
    intrinsics = Intrinsics(fl_x=10.0, fl_y=10.0, cx=WIDTH / 2, cy=HEIGHT / 2, w=WIDTH, h=HEIGHT)
    objects = [
        SceneObject(1, "cup", aabb=np.array([[-0.2, -0.2, 0.0], [0.2, 0.2, 0.3]]),
                    aabb_tight=np.array([[-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]])),
        SceneObject(2, "book", aabb=np.array([[0.3, -0.2, 0.0], [0.7, 0.2, 0.1]]),
                    aabb_tight=np.array([[0.35, -0.15, 0.0], [0.65, 0.15, 0.05]])),
    ]
    with DatasetWriter(out_dir) as writer:
        frames = []
        for index in range(n_frames):
            stem = f"{index:04d}"
            io.write_rgb(writer.staged(f"images/{stem}.png"), rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8))
            io.write_depth(writer.staged(f"depth/{stem}.npy"), rng.uniform(0.5, 1.0, (HEIGHT, WIDTH)).astype(np.float32))
            ids = np.zeros((HEIGHT, WIDTH), np.uint16)
            ids[1:3, 1:3] = 1
            ids[3:5, 5:7] = 2
            io.write_instances(writer.staged(f"instances/{stem}.png"), ids)
            angle = 2 * np.pi * index / n_frames
            pose = look_at(np.array([np.cos(angle), np.sin(angle), 0.5]), np.zeros(3))
            frames.append(Frame(image_path=writer.final(f"images/{stem}.png"),
                                depth_path=writer.final(f"depth/{stem}.npy"),
                                instance_path=writer.final(f"instances/{stem}.png"),
                                gt_instance_path=writer.final(f"instances/{stem}.png"),
                                transform_matrix=pose, gt_transform_matrix=pose,
                                split="test" if index == n_frames - 1 else "train"))
        writer.commit(Dataset(root=writer.out_dir, intrinsics=intrinsics, frames=frames, objects=objects,
                              provenance=[{"stage": "test", "config": {}, "seed": 0}]))
    return Path(out_dir)


@pytest.fixture
def tiny_dataset(tmp_path: Path) -> Path:
    return write_tiny_dataset(tmp_path / "tiny")


def run_stage(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``python -m objnerf.<stage> key=value ...`` as a user would."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd or REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def render_once(tmp_path_factory, name: str, *overrides: str) -> Path:
    out = tmp_path_factory.mktemp("render") / name
    result = run_stage("objnerf.render", f"out_dir={out}", *overrides)
    assert result.returncode == 0, result.stderr
    return out


# a field small enough to train in seconds on the tiny renders below
SMALL_TRAIN = ["train.rays_per_step=1024", "train.field.levels=8", "train.field.log2_table_size=14",
               "train.field.finest_resolution=256", "train.samples_per_diagonal=128", "train.occupancy_resolution=16"]
TINY_RENDER = ["render.width=80", "render.height=60", "render.samples=1", "render.texture_size=64"]


@pytest.fixture(scope="session")
def diorama(tmp_path_factory) -> Path:
    """The four objects from the constrained path: 3 training and 1 test view of 80 x 60."""
    return render_once(tmp_path_factory, "diorama", "scene=diorama", "cameras=constrained",
                       "cameras.n_train=3", "cameras.n_test=1", *TINY_RENDER)


@pytest.fixture(scope="session")
def diorama_sequence(tmp_path_factory) -> Path:
    """Enough of the constrained path for structure-from-motion: 30 views of 320 x 240."""
    return render_once(tmp_path_factory, "sequence", "scene=diorama", "cameras=constrained",
                       "cameras.n_train=30", "cameras.n_test=1", "render.width=320", "render.height=240",
                       "render.samples=4")


@pytest.fixture(scope="session")
def cup_close(tmp_path_factory) -> Path:
    """A few close views of the cup, small images: an object the test can overfit quickly."""
    return render_once(tmp_path_factory, "cup", "scene.object=cup", "cameras.radius=0.22", "cameras.n_train=8",
                       "cameras.n_test=2", "render.width=64", "render.height=48", "render.samples=2",
                       "render.texture_size=128")


class CountingRounds:
    """The fused extension, recording (marched, evaluated) samples of each early-termination
    pass in rounds (``density_in_rounds``)."""

    def __init__(self, extension):
        self.extension, self.calls = extension, []

    def __getattr__(self, name):
        return getattr(self.extension, name)

    def density_in_rounds(self, *args):
        result = self.extension.density_in_rounds(*args)
        self.calls.append((len(args[2]), int(result[3].sum())))
        return result


BLENDER_FIXTURES = {"diorama", "diorama_sequence", "cup_close", "amodal_diorama", "realistic_diorama"}


def pytest_collection_modifyitems(items):
    for item in items:
        if BLENDER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.blender)
