"""The fused kernels' build and load (``objnerf/kernels``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from tests.conftest import REPO


def test_the_kernels_build_with_the_ninja_the_environment_pins(tmp_path: Path):
    """torch's build runs the first ``ninja`` on ``PATH``; a system ninja of another version
    (this machine's /usr/bin has 1.11) discards the other's build log and rebuilds every kernel,
    so the build puts the environment's own first: the one ``environment.lock`` pins, whatever
    ``PATH`` the process was started with (``make`` runs the environment's Python without it)."""
    import re
    import shutil

    from objnerf import kernels

    environment_bin = tmp_path / "env-bin"
    environment_bin.mkdir()
    assert kernels.path_with_environment_ninja_first(f"/usr/bin{os.pathsep}{environment_bin}", environment_bin) == (
        f"/usr/bin{os.pathsep}{environment_bin}")  # no ninja there: unchanged
    (environment_bin / "ninja").write_text("")
    assert kernels.path_with_environment_ninja_first(f"/usr/bin{os.pathsep}{environment_bin}", environment_bin) == (
        f"{environment_bin}{os.pathsep}/usr/bin")
    pinned = re.search(r"^ninja==(\S+)$", (REPO / "environment.lock").read_text(), re.MULTILINE).group(1)
    before = os.environ["PATH"]
    try:
        os.environ["PATH"] = os.defpath  # as make starts it: the environment's folder not on it
        with kernels.environment_ninja_first():
            ninja = shutil.which("ninja")
            version = subprocess.run([ninja, "--version"], capture_output=True, text=True, timeout=60).stdout
        assert os.environ["PATH"] == os.defpath
    finally:
        os.environ["PATH"] = before
    assert Path(ninja).parent == Path(sys.executable).parent and version.startswith(pinned), (ninja, version, pinned)


def test_a_completed_build_is_loaded_directly(tmp_path: Path):
    """A build folder's module is loaded without torch's build check only once a load through it
    has succeeded there (its mark written); no mark, no library, or a damaged one: None, and
    torch's build runs as before. A process that loaded the kernels here imports no
    ``torch.utils.cpp_extension``."""
    import shutil

    from objnerf import kernels

    assert kernels.available(), kernels.build_error
    built = kernels.build_dir()
    assert (built / kernels.LOADED_MARK).is_file()  # written by the first load through torch's build here
    folder = tmp_path / "KEY"
    folder.mkdir()
    shutil.copy(built / f"{kernels.MODULE}.so", folder)
    assert kernels.load_built(folder) is None  # no mark yet
    (folder / kernels.LOADED_MARK).touch()
    module = kernels.load_built(folder)
    assert module is not None and module.march.__doc__ == kernels.extension().march.__doc__
    damaged = tmp_path / "DAMAGED"  # another folder: the copy above is mapped into this process now
    damaged.mkdir()
    (damaged / kernels.LOADED_MARK).touch()
    assert kernels.load_built(damaged) is None  # marked, but no library
    (damaged / f"{kernels.MODULE}.so").write_bytes(b"not a library")
    assert kernels.load_built(damaged) is None
    probe = ("import sys, torch; from objnerf import kernels; assert kernels.available(); "
             "print('torch.utils.cpp_extension' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stdout + out.stderr


def test_subnormals_are_flushed_in_every_thread():
    """torch.set_flush_denormal flags the calling thread only; ours flags every OpenMP thread, so
    a parallel product that makes subnormals gives exact zeros in every element (checked on the
    bits: a thread that flushes also reads subnormals as zero, so float comparisons would not
    tell)."""
    from objnerf import kernels

    ext = kernels.extension()
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        ext.flush_subnormals_everywhere(False)
        torch.set_flush_denormal(True)
        assert ext.flush_subnormals_everywhere(False) == [True, False]  # the main thread only
        tiny = torch.full((1 << 20,), 3e-39)  # parallel ops split it between the two threads

        def subnormal_bits(values: torch.Tensor) -> int:
            bits = values.view(torch.int32) & 0x7FFFFFFF
            return int(((bits > 0) & (bits < 0x00800000)).sum())

        torch.set_flush_denormal(False)
        assert subnormal_bits(tiny * 0.5) == 1 << 20  # nothing flushed anywhere
        assert kernels.flush_subnormals_in_every_thread() == [False, False]
        assert subnormal_bits(tiny * 0.5) == 0
        assert ext.flush_subnormals_everywhere(True) == [True, True]
    finally:
        ext.flush_subnormals_everywhere(False)
        torch.set_num_threads(threads)
