"""The fused C++ CPU kernels (``csrc/``): their build and load. The ground floor of the package:
nothing here imports the rest of objnerf.

The sources are the hash encoding (``csrc/hashgrid.cpp``; its backward can take the tables' Adam
step, ``csrc/adam.h``), the ray marcher (``csrc/marching.cpp``), the field's MLPs on AMX tiles
(``csrc/mlp.cpp``) or in float32 with AVX-512 or AVX2 (``csrc/mlp_f32.cpp``), early termination's
density pass in rounds (``csrc/termination.cpp``), volume compositing (``csrc/compositing.cpp``)
and the surface metrics' point-to-mesh distance (``csrc/distance.cpp``); beside them, the probes
of the machine's FMA peak and copy bandwidth that the bench measures against (``csrc/probes.h``).
They are compiled once
with ``torch.utils.cpp_extension`` and cached in ``build/torch_extensions/KEY`` of a source
checkout (else ``~/.cache/objnerf/torch_extensions/KEY``; ``OBJNERF_BUILD_DIR`` moves it).
``make`` builds them at install time (``python -m objnerf.kernels``); a missing build is compiled
on first use, a few minutes, always by the environment's own ninja
(:func:`environment_ninja_first`). ``KEY`` hashes what the binary depends on: the CPU's
instruction set (the build uses ``-march=native``), the compiler, the flags, torch and the
sources. So on a cluster of mixed nodes each kind of CPU gets its own build, and no node loads
one made for instructions it lacks; and once a build has loaded, later processes load it
directly (:func:`load_built`).

The autograd wrappers live beside the plain PyTorch twin each kernel is tested against:
:class:`objnerf.train.field.encoding.HashGridFused`, :mod:`objnerf.train.field.mlp`,
:func:`objnerf.train.volrend.composite`, :mod:`objnerf.train.sampling`, and
:func:`objnerf.evaluation.surface.distance_to_mesh`. On CUDA, or if the extension cannot be
built, the references run instead.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
import subprocess
import sys
import warnings
from pathlib import Path

import torch

CSRC = Path(__file__).resolve().parent / "csrc"
SOURCES = [CSRC / name for name in ("hashgrid.cpp", "marching.cpp", "distance.cpp", "mlp.cpp", "mlp_f32.cpp", "termination.cpp", "compositing.cpp", "subnormals.cpp", "probes.cpp", "module.cpp")]
HEADERS = [CSRC / name for name in ("mlp_common.h", "packed.h", "adam.h", "probes.h")]  # in the build key, not compiled alone


def default_build_root() -> Path:
    """``build/torch_extensions`` of the source checkout this package runs from, else (an
    installed wheel) the user's cache."""
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "pyproject.toml").is_file():
        return checkout / "build" / "torch_extensions"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "objnerf" / "torch_extensions"


# OBJNERF_BUILD_DIR moves the builds (say, to node-local disk on a cluster)
BUILDS = Path(os.environ.get("OBJNERF_BUILD_DIR", default_build_root()))

# -ffp-contract=off: the marcher must round exactly as its PyTorch reference does
CFLAGS = ["-O3", "-march=native", "-fopenmp", "-ffp-contract=off"]

LDFLAGS = ["-fopenmp"]

build_error: str | None = None  # why the last build failed, for the one-line error of kernels=fused


def cpu_features() -> str:
    """The CPU's model and instruction-set flags (Linux ``/proc/cpuinfo``; elsewhere the platform's
    own description)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return f"{platform.machine()} {platform.processor()}"
    wanted = [line.split(":", 1)[1].strip() for line in lines if line.startswith(("flags", "model name", "Features"))]
    return " | ".join(dict.fromkeys(wanted))  # each distinct line once (one per core otherwise)


def compiler_version() -> str:
    compiler = os.environ.get("CXX", "c++")
    try:
        return subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout.splitlines()[0]
    except (OSError, IndexError, subprocess.SubprocessError):
        return f"{compiler}: not found"


@functools.cache
def build_key() -> str:
    """A short hash of everything the compiled kernels depend on (module docstring)."""
    parts = [cpu_features(), compiler_version(), " ".join(CFLAGS + LDFLAGS), torch.__version__,
             *(source.read_text() for source in SOURCES + HEADERS)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:12]


def build_dir() -> Path:
    return BUILDS / build_key()


def path_with_environment_ninja_first(path: str, environment_bin: Path) -> str:
    """``PATH`` with ``environment_bin`` (where this Python's environment installs its scripts)
    first, if that folder holds a ``ninja``; else ``path`` unchanged.

    torch's build runs the first ``ninja`` on ``PATH``. Two of them keep build logs each
    discards from the other (ninja 1.11's v5 log, 1.13's v7), so processes that found different
    ones (a shell with the environment activated, ``make`` without) rebuilt every kernel in
    turn, four minutes each time. The environment's own, which ``environment.lock`` pins, now
    builds in every process.

    >>> path_with_environment_ninja_first("/usr/bin:/bin", Path("/nonexistent/bin"))
    '/usr/bin:/bin'
    """
    if not (environment_bin / "ninja").is_file():
        return path
    return os.pathsep.join([str(environment_bin), *(entry for entry in path.split(os.pathsep) if entry != str(environment_bin))])


@contextlib.contextmanager
def environment_ninja_first():
    """:func:`path_with_environment_ninja_first` in ``os.environ`` while the block runs."""
    before = os.environ.get("PATH")
    os.environ["PATH"] = path_with_environment_ninja_first(before or os.defpath, Path(sys.executable).parent)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("PATH", None)
        else:
            os.environ["PATH"] = before


MODULE = "objnerf_fused"
# written into a build's folder once a load through torch's build has succeeded there: the
# folder's KEY pins sources, flags, compiler, torch and CPU, so its module is then loaded directly
LOADED_MARK = "loaded"


def load_built(folder: Path):
    """The module a completed build left in ``folder`` (its :data:`LOADED_MARK` written), or None.

    Skips importing ``torch.utils.cpp_extension`` and running ninja to find it up to date: about
    0.15 s of every process that uses the kernels (a workflow job, a test's subprocess)."""
    import importlib.util

    library = folder / f"{MODULE}.so"
    if not (folder / LOADED_MARK).is_file() or not library.is_file():
        return None
    spec = importlib.util.spec_from_file_location(MODULE, library)
    try:
        module = importlib.util.module_from_spec(spec)  # the dlopen
        spec.loader.exec_module(module)
    except ImportError:  # a damaged library: torch's build below checks and rebuilds it
        return None
    return module


@functools.cache
def extension():
    """The compiled module, or None (with one warning) when it cannot be built here."""
    global build_error
    folder = build_dir()
    module = load_built(folder)
    if module is not None:
        return module
    from torch.utils.cpp_extension import load

    folder.mkdir(parents=True, exist_ok=True)
    try:
        with environment_ninja_first():
            module = load(name=MODULE, sources=[str(s) for s in SOURCES], build_directory=str(folder),
                          extra_cflags=CFLAGS, extra_ldflags=LDFLAGS, verbose=False)
    except Exception as err:  # a missing compiler must not stop training: the reference still works
        build_error = f"{type(err).__name__}: {str(err).strip().splitlines()[-1] if str(err).strip() else err}"
        warnings.warn(f"fused kernels unavailable, using the plain PyTorch references ({build_error})")
        return None
    (folder / LOADED_MARK).touch()
    return module


def available() -> bool:
    return extension() is not None


def flush_subnormals_in_every_thread() -> list[bool]:
    """Flush subnormal floats to zero in every OpenMP thread (``csrc/subnormals.cpp``): what
    ``torch.set_flush_denormal(True)`` does in the calling thread only. Returns which threads
    had it already (a worker made before the call had not: Adam then took 18.6 ms instead of 8.5
    a late step)."""
    return list(extension().flush_subnormals_everywhere(True))


def build() -> None:
    """``python -m objnerf.kernels``: compile the extension now (the Makefile does this)."""
    if not available():
        sys.exit("fused kernels: build failed (the plain PyTorch references will be used)")
    print(f"fused kernels built in {build_dir()}")
