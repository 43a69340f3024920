"""A non-editable install runs a stage: the configs and the kernels' sources are package data, and
nothing looks for them in the source tree."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.conftest import REPO, write_tiny_dataset


def checkout_copy(to: Path) -> Path:
    """The working tree's files as git sees them (tracked and new), without build outputs."""
    listed = subprocess.run(["git", "-C", str(REPO), "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                            capture_output=True, text=True, check=True).stdout.split("\0")
    for name in filter(None, listed):
        source = REPO / name
        if source.is_file():
            (to / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, to / name)
    return to


@pytest.mark.slow
def test_a_stage_runs_from_a_built_wheel(tmp_path: Path):
    source = checkout_copy(tmp_path / "source")
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(tmp_path / "dist"), str(source)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("objnerf-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"objnerf/conf/train.yaml", "objnerf/conf/train/default.yaml", "objnerf/conf/profile/paper.yaml",
            "objnerf/kernels/csrc/hashgrid.cpp", "objnerf/kernels/csrc/adam.h"} <= names

    site = tmp_path / "site"
    installed = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-compile", "-q", "--target",
                                str(site), str(wheel)], capture_output=True, text=True, timeout=300)
    assert installed.returncode == 0, installed.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"  # not the checkout: nothing may be found relative to it
    elsewhere.mkdir()
    env = dict(os.environ, PYTHONPATH=str(site))
    where = subprocess.run([sys.executable, "-c", "import objnerf.cli as c, objnerf.kernels as k; print(c.CONF_DIR); print(k.BUILDS)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, timeout=120)
    conf_dir, builds = where.stdout.split()
    assert Path(conf_dir) == site / "objnerf" / "conf", where.stdout
    assert not Path(builds).is_relative_to(site), "the kernels' builds go to the user's cache, not into site-packages"

    dataset = write_tiny_dataset(tmp_path / "data")
    run = subprocess.run([sys.executable, "-m", "objnerf.masks", f"in_dir={dataset}", f"out_dir={tmp_path / 'masks'}",
                          "masks=noise", "masks.target_iou=0.8", "seed=0"], cwd=elsewhere, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (tmp_path / "masks" / "transforms.json").is_file()
