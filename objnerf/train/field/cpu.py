"""What this CPU can run: the fused MLP kernels built here and the bfloat16 products it has.

Only what our tests run is chosen by default: the fused float32 MLPs (AVX2, or AVX-512 where the
CPU has it). The bfloat16 paths (AMX tiles, oneDNN) are opt-in: no machine of ours has AMX, so
they are never picked by themselves (:class:`objnerf.train.field.nerf.ObjectField`).
"""

from __future__ import annotations

import functools

import torch

from objnerf import kernels


def fast_bfloat16_here() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AMX tiles, through oneDNN)."""
    check = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return bool(check and check() and torch.backends.mkldnn.is_available())


@functools.cache
def amx_mlp_here() -> bool:
    """Whether the fused AMX MLP kernel (``csrc/mlp.cpp``) is built here and the CPU and OS allow
    its tiles."""
    return kernels.available() and bool(kernels.extension().mlp_amx())


@functools.cache
def float32_kernels_here() -> tuple[str, ...]:
    """The fused float32 MLP kernels (``csrc/mlp_f32.cpp``) built here, fastest first: ``avx512``
    on CPUs with AVX-512, ``avx2`` on those with AVX2 and FMA (nearly every x86-64 CPU since 2015)."""
    return tuple(kernels.extension().mlp_f32_kernels()) if kernels.available() else ()


def best_float32_kernel() -> str:
    """The fastest float32 MLP kernel here: a fused one where built, else ``plain``."""
    built = float32_kernels_here()
    return built[0] if built else "plain"


@functools.cache
def onednn_bfloat16_here() -> bool:
    """Whether oneDNN computes bfloat16 products on this CPU (it needs AVX-512 or newer bfloat16
    instructions; on an AVX2-only CPU such as AMD Zen 3 it cannot build the primitive, and torch's
    own product runs instead)."""
    return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
