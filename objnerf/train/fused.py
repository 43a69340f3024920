"""The fused CPU kernels: the hash encoding (``csrc/hashgrid.cpp``; its backward can take the
tables' Adam step, ``csrc/adam.h``), the ray marcher
(``csrc/marching.cpp``), the field's MLPs on AMX tiles (``csrc/mlp.cpp``, where the CPU has them)
or in float32 with AVX-512 or AVX2 (``csrc/mlp_f32.cpp``; ``objnerf/train/mlp.py`` uses both), early
termination's density pass in rounds (``csrc/termination.cpp``), volume compositing
(``csrc/compositing.cpp``) and the surface metrics'
point-to-mesh distance (``csrc/distance.cpp``), compiled once with ``torch.utils.cpp_extension`` and cached in ``build/torch_extensions/KEY``
(``make`` builds them at install time; a missing build is compiled on first use, a few
minutes, always by the environment's own ninja: :func:`environment_ninja_first`). ``KEY`` hashes what the binary depends on: the CPU's instruction
set (the build uses ``-march=native``), the compiler, the flags, torch and the sources. So on a
cluster of mixed nodes each kind of CPU gets its own build, and no node loads one made for
instructions it lacks.

:class:`HashGridFused` has the same parameters and outputs as
:class:`~objnerf.train.encoding.HashGridReference` and is used automatically for float32 CPU
tensors; ``render.march_rays`` uses the marcher the same way, ``surface.distance_to_mesh`` the
distance. On CUDA, or if the extension cannot be built, the plain PyTorch (and numpy)
references run instead.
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

from objnerf.train.encoding import HashGridConfig, HashGridReference
from objnerf.train.optim import BackwardStep

SOURCES = [Path(__file__).resolve().parent / "csrc" / name for name in ("hashgrid.cpp", "marching.cpp", "distance.cpp", "mlp.cpp", "mlp_f32.cpp", "termination.cpp", "compositing.cpp", "subnormals.cpp", "module.cpp")]
HEADERS = [Path(__file__).resolve().parent / "csrc" / name for name in ("mlp_common.h", "packed.h", "adam.h")]  # in the build key, not compiled alone
# OBJNERF_BUILD_DIR moves the builds (say, to node-local disk on a cluster)
BUILDS = Path(os.environ.get("OBJNERF_BUILD_DIR", Path(__file__).resolve().parents[2] / "build" / "torch_extensions"))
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


@functools.cache
def extension():
    """The compiled module, or None (with one warning) when it cannot be built here."""
    global build_error
    from torch.utils.cpp_extension import load

    folder = build_dir()
    folder.mkdir(parents=True, exist_ok=True)
    try:
        with environment_ninja_first():
            return load(name="objnerf_fused", sources=[str(s) for s in SOURCES], build_directory=str(folder),
                        extra_cflags=CFLAGS, extra_ldflags=LDFLAGS, verbose=False)
    except Exception as err:  # a missing compiler must not stop training: the reference still works
        build_error = f"{type(err).__name__}: {str(err).strip().splitlines()[-1] if str(err).strip() else err}"
        warnings.warn(f"fused kernels unavailable, using the plain PyTorch references ({build_error})")
        return None


def available() -> bool:
    return extension() is not None


def flush_subnormals_in_every_thread() -> list[bool]:
    """Flush subnormal floats to zero in every OpenMP thread (``csrc/subnormals.cpp``): what
    ``torch.set_flush_denormal(True)`` does in the calling thread only. Returns which threads
    had it already (a worker made before the call had not: Adam then took 18.6 ms instead of 8.5
    a late step)."""
    return list(extension().flush_subnormals_everywhere(True))


class Precomputed:
    """Encoded features computed earlier (without grad) for exactly these points: the early
    termination pass encodes every sample, and the training pass reuses the rows it keeps
    instead of encoding them again. Not a tensor argument, so autograd treats the features as
    this function's own output."""

    def __init__(self, features: torch.Tensor):
        self.features = features


class _HashGridFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, tables, resolutions, dense, precomputed, table_step):
        points = points.contiguous()
        ctx.save_for_backward(points, tables)
        ctx.resolutions, ctx.dense, ctx.table_step = resolutions, dense, table_step
        if precomputed is not None:
            return precomputed.features
        return extension().forward(points, tables, resolutions, dense)

    @staticmethod
    def backward(ctx, grad_out):
        points, tables = ctx.saved_tensors
        want_points = ctx.needs_input_grad[0]
        if ctx.table_step is None or not ctx.needs_input_grad[1]:
            grad_tables, grad_points = extension().backward(grad_out, points, tables, ctx.resolutions, ctx.dense,
                                                            want_points)
        else:  # the tables are stepped here and have no gradient
            grad_tables = None
            grad_points = ctx.table_step.run(grad_out, points, tables, ctx.resolutions, ctx.dense, want_points)
        return (grad_points if want_points else None), grad_tables, None, None, None, None


class TableStepInBackward:
    """The tables' Adam step taken by the encoding's backward (``extension().backward_adam``):
    each level's gradient is scattered into a scratch table that stays in cache and stepped at
    once, instead of the whole 67 MB gradient going to memory for the optimiser to read back
    (``csrc/hashgrid.cpp``, ``TableStep``; ``docs/performance.md``, seventeenth round)."""

    def __init__(self, step: BackwardStep, live_rows: list[int]):
        self.step, self.live_rows = step, live_rows

    def run(self, grad_out, points, tables, resolutions, dense, want_points) -> torch.Tensor:
        adam = self.step.begin()
        grad_points, tails = extension().backward_adam(grad_out, points, tables, resolutions, dense, want_points, True,
                                                       adam["exp_avg"], adam["exp_avg_sq"], self.live_rows, adam["lr"],
                                                       adam["beta1"], adam["beta2"], adam["eps"], adam["step"])
        # each level's last live values past a whole group of 8: torch's kernel, which rounds
        # them as its own scalar loop does (csrc/adam.h)
        views = []
        for level, rows in enumerate(self.live_rows):
            values = rows * tables.shape[2]
            first = values - values % 8
            if first < values:
                views.append((tables[level].view(-1)[first:values], tails[level, :values - first],
                              adam["exp_avg"][level].view(-1)[first:values], adam["exp_avg_sq"][level].view(-1)[first:values]))
        self.step.step_views(views)
        return grad_points


class HashGridFused(HashGridReference):
    """The reference's parameters, computed by the fused kernel where it applies."""

    def __init__(self, config: HashGridConfig):
        super().__init__(config)
        self.dense = [config.level_is_dense(r) for r in self.resolutions]
        self.enabled = True  # False: compute with the reference (the bench compares both on one field)
        self.table_step: TableStepInBackward | None = None

    def take_step_in_backward(self, step: BackwardStep) -> None:
        """Have the fused backward take the tables' optimiser step (``step``:
        ``optim.Adam.hand_over(tables)``); it then leaves ``tables.grad`` empty. On the plain
        path (``enabled`` False, CUDA) the tables get their gradient as before."""
        rows = [block.stop for _, block in self.live_blocks()]
        self.table_step = TableStepInBackward(step, rows)

    def forward(self, points: torch.Tensor, precomputed: Precomputed | None = None) -> torch.Tensor:
        """``precomputed``: this encoding's output at ``points``, made earlier without grad."""
        if not self.enabled or points.device.type != "cpu" or points.dtype != torch.float32 or self.tables.dtype != torch.float32:
            return super().forward(points)
        if precomputed is not None and precomputed.features.shape != (len(points), self.output_dim):
            raise ValueError("precomputed features do not match the points")
        return _HashGridFunction.apply(points, self.tables, self.resolutions, self.dense, precomputed, self.table_step)


class _CompositingFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigmas, colours, deltas, t_mid, ray_indices, n_rays):
        sigmas, colours, deltas, t_mid, ray_indices = (x.contiguous() for x in (sigmas, colours, deltas, t_mid, ray_indices))
        colour, opacity, depth, final, surface, weights = extension().composite_forward(sigmas, colours, deltas, t_mid,
                                                                                         ray_indices, n_rays)
        ctx.save_for_backward(sigmas, colours, deltas, t_mid, ray_indices, weights, opacity, final)
        return colour, opacity, depth, final, surface

    @staticmethod
    def backward(ctx, grad_colour, grad_opacity, grad_depth, grad_final, grad_surface):
        grads = [g.contiguous() for g in (grad_colour, grad_opacity, grad_depth, grad_final, grad_surface)]
        grad_sigmas, grad_colours = extension().composite_backward(*grads, *ctx.saved_tensors)
        return grad_sigmas, grad_colours, None, None, None, None


def composite(sigmas: torch.Tensor, colours: torch.Tensor, deltas: torch.Tensor, t_mid: torch.Tensor,
              ray_indices: torch.Tensor, n_rays: int) -> tuple[torch.Tensor, ...]:
    """:func:`objnerf.train.render.composite_reference` in one C++ pass a ray
    (``csrc/compositing.cpp``), forward and backward; the gradient reaches ``sigmas`` and
    ``colours`` only (the sample positions along the rays are not learnt)."""
    return _CompositingFunction.apply(sigmas, colours, deltas, t_mid, ray_indices, n_rays)


def build() -> None:
    """``python -m objnerf.train.fused``: compile the extension now (the Makefile does this)."""
    if not available():
        sys.exit("fused kernels: build failed (the plain PyTorch references will be used)")
    print(f"fused kernels built in {build_dir()}")


if __name__ == "__main__":
    os.environ.setdefault("MAX_JOBS", "2")
    build()
