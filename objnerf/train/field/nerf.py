"""The object's radiance field, as in Instant-NGP: hash encoding -> density MLP -> colour MLP.

- density MLP: one hidden layer of 64, 16 outputs; ``sigma = exp(out[0] + c)`` (Instant-NGP's
  truncated exponential), the other 15 are geometry features for the colour MLP. ``c`` sets the
  density's unit (:func:`raw_density_offset`): 0 per metre (ours), or Instant-NGP's per unit of
  the field's box;
- colour MLP: the 15 features and the view direction in real spherical harmonics up to degree 3
  (16 values), two hidden layers of 64, sigmoid RGB;
- no biases in either MLP, as in tiny-cuda-nn's fully fused MLP; with the fused kernels both
  run in float32 through the fused AVX-512 or AVX2 kernel (``objnerf/train/field/mlp.py``).
  bfloat16 on AMX tiles, as tiny-cuda-nn runs half precision, is there but opt-in only
  (:meth:`ObjectField.use_kernels`): no machine of ours has AMX to test it.

Positions are world metres; the field normalises them into the object's loose box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from objnerf import kernels as compiled  # "kernels" is also the config choice below
from objnerf.errors import ConfigError
from objnerf.train.field.cpu import best_float32_kernel
from objnerf.train.field.encoding import HashGridConfig, HashGridFused, HashGridReference, Precomputed
from objnerf.train.field.mlp import BiasFreeMLP, MLPActivations, as_rows


class TruncExp(torch.autograd.Function):
    """``exp`` whose gradient is clamped at ``exp(15)``, so a large raw density cannot blow up
    training (Instant-NGP, ``trunc_exp``)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return grad * torch.exp(torch.clamp(x, max=15.0))


def spherical_harmonics_deg3(directions: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics of unit directions (N x 3), degrees 0 to 3: N x 16."""
    x, y, z = directions.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814),
        -0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x,
        1.0925484305920792 * x * y, -1.0925484305920792 * y * z, 0.94617469575755997 * zz - 0.31539156525252005,
        -1.0925484305920792 * x * z, 0.54627421529603959 * (xx - yy),
        0.59004358992664352 * y * (-3.0 * xx + yy), 2.8906114426405538 * x * y * z,
        0.45704579946446572 * y * (1.0 - 5.0 * zz), 0.3731763325901154 * z * (5.0 * zz - 3.0),
        0.45704579946446572 * x * (1.0 - 5.0 * zz), 1.4453057213202769 * z * (xx - yy),
        0.59004358992664352 * x * (-xx + 3.0 * yy),
    ], dim=-1)


DENSITY_UNITS = ("metre", "box")


def raw_density_offset(aabb: torch.Tensor, density_unit: str) -> float:
    """``c`` in ``sigma = exp(raw + c)``, sigma per metre, for the density's unit.

    ``metre`` (ours): ``c = 0``, ``exp(raw)`` is sigma per metre. ``box`` (Instant-NGP's):
    Instant-NGP's field lives in a unit cube and its ``exp(raw)`` is sigma per unit of that cube;
    here the field's cube is the object's loose box, whose side is taken as its mean side ``L``
    (metres): ``exp(raw)`` per ``L`` metres is ``exp(raw) / L`` per metre, ``c = -ln L``. The same
    raw output then starts ``1 / L`` times as dense (docs/train.md: the unit decides whether the
    paper's method trains a dark object or a black fog).

    >>> round(raw_density_offset(torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.3, 0.1]]), "box"), 4)  # L = 0.2 m
    1.6094
    >>> raw_density_offset(torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.3, 0.1]]), "metre")
    0.0
    """
    if density_unit == "metre":
        return 0.0
    if density_unit == "box":
        return -math.log(float((aabb[1] - aabb[0]).double().mean()))
    raise ValueError(f"unknown density_unit {density_unit!r}; allowed: {', '.join(DENSITY_UNITS)}")


KERNELS = ("auto", "fused", "reference")


def fused_kernels_here(kernels: str) -> bool:
    """Whether to use the fused CPU kernels (hash encoding, ray marcher, compositing; with them,
    the fused float32 MLP). ``auto``: when they build here; ``fused``: required; ``reference``:
    never, plain float32 PyTorch throughout. The fused ones fall back to the reference by
    themselves on CUDA tensors."""
    if kernels not in KERNELS:
        raise ValueError(f"unknown kernels {kernels!r}; allowed: {', '.join(KERNELS)}")
    if kernels == "reference":
        return False
    if compiled.available():
        return True
    if kernels == "fused":
        raise ConfigError("train.kernels", f"fused was asked for, but the fused kernels could not be built here ({compiled.build_error}); "
                          "kernels=auto falls back to plain PyTorch")
    return False


def make_encoding(config: HashGridConfig, kernels: str = "auto") -> nn.Module:
    """The hash encoding to train with (see :func:`fused_kernels_here`)."""
    if fused_kernels_here(kernels):
        return HashGridFused(config)
    return HashGridReference(config)


class ObjectField(nn.Module):
    def __init__(self, aabb: torch.Tensor, grid: HashGridConfig, kernels: str = "auto", hidden: int = 64,
                 density_unit: str = "metre"):
        super().__init__()
        self.register_buffer("aabb", aabb.float().clone())
        self.raw_density_offset = raw_density_offset(self.aabb, density_unit)
        self.fused = fused_kernels_here(kernels)  # rendering marches with the fused kernel too
        self.encoding = make_encoding(grid, "fused" if self.fused else "reference")
        # no biases, as in tiny-cuda-nn's fully fused MLP (also 20 % faster here: addmm copies the
        # bias into every output row before the product); float32 through the fastest fused
        # float32 kernel built (AVX-512, else AVX2). bfloat16 (AMX) is opt-in only (use_kernels):
        # no machine of ours has AMX, so it has never run under our tests
        float32_kernel = best_float32_kernel() if self.fused else "plain"
        self.density_net = BiasFreeMLP([self.encoding.output_dim, hidden, 16], torch.float32, float32_kernel=float32_kernel)
        self.colour_net = BiasFreeMLP([15 + 16, hidden, hidden, 3], torch.float32, float32_kernel=float32_kernel)

    def use_kernels(self, fused: bool, mlp_dtype: torch.dtype | None = None) -> None:
        """Switch a field built with the fused kernels between them (``fused``; MLPs in
        ``mlp_dtype``, default float32; bfloat16 is opt-in, untested here); float32 ones through the fastest fused float32
        kernel built) and the plain float32 reference, keeping its
        parameters: the bench times both on one trained field."""
        if fused and not hasattr(self.encoding, "enabled"):
            raise ValueError("this field was built without the fused kernels")
        self.fused = fused
        if hasattr(self.encoding, "enabled"):
            self.encoding.enabled = fused
        if mlp_dtype is None:
            mlp_dtype = torch.float32
        for network in (self.density_net, self.colour_net):
            network.compute_dtype = mlp_dtype if fused else torch.float32
            network.float32_kernel = best_float32_kernel() if fused else "plain"

    def rounds_here(self, x: torch.Tensor) -> bool:
        """Whether early termination can evaluate in rounds inside one C++ call
        (``termination.terminate_early_in_rounds``): the fused encoding and a fused density MLP (AMX,
        AVX-512 or AVX2), for CPU tensors."""
        return (self.fused and getattr(self.encoding, "enabled", False) and self.encoding.tables.dtype == torch.float32
                and self.density_net.fused_kernel(x) is not None)

    @property
    def mlp_dtype(self) -> torch.dtype:
        """The dtype the MLPs compute in where the field now lives (bfloat16 runs on the CPU only)."""
        return self.density_net.compute_dtype if self.aabb.device.type == "cpu" else torch.float32

    def normalise(self, positions: torch.Tensor) -> torch.Tensor:
        """World metres -> the unit cube of the loose box (clamped onto it)."""
        return ((positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])).clamp(0.0, 1.0)

    def encode(self, positions: torch.Tensor, reuse: "DensityPass | None" = None) -> torch.Tensor:
        return self.encoding(self.normalise(positions), reuse.encoding if reuse is not None else None)

    def geometry(self, positions: torch.Tensor, reuse: "DensityPass | None" = None) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.density_net(self.encode(positions, reuse), reuse=reuse.density_net if reuse is not None else None)
        return TruncExp.apply(self.raw_density(out)), out[:, 1:]

    def raw_density(self, out: torch.Tensor) -> torch.Tensor:
        """The density MLP's first output in the density's unit: ``out[:, 0] + c``."""
        return out[:, 0] + self.raw_density_offset if self.raw_density_offset else out[:, 0]

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        return self.geometry(positions)[0]

    @torch.no_grad()
    def density_pass(self, positions: torch.Tensor) -> tuple[torch.Tensor, "DensityPass"]:
        """``sigma`` at ``positions`` without grad, and what was computed for it, to be passed
        back as ``reuse`` (after :meth:`DensityPass.subset`)."""
        encoded = self.encode(positions)
        kept = self.density_net.forward_keeping(encoded)
        out = kept.output if kept is not None else self.density_net(encoded)
        return torch.exp(self.raw_density(out)), DensityPass(Precomputed(encoded), kept)

    def forward(self, positions: torch.Tensor, directions: torch.Tensor, reuse: "DensityPass | None" = None,
                ray_indices: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``sigma`` (N) and ``rgb`` (N x 3) at world ``positions`` seen along unit ``directions``
        (N x 3; or, with ``ray_indices``, R x 3, one per ray, and position ``i`` lies on ray
        ``ray_indices[i]``: the direction is then encoded once per ray). ``reuse``: the
        :meth:`density_pass` of these very positions (fused kernels: the encoding and the
        density MLP are not computed again; gradients are the same)."""
        sigma, features = self.geometry(positions, reuse)
        view = spherical_harmonics_deg3(directions)
        if ray_indices is not None:
            view = view.index_select(0, ray_indices)
        rgb = torch.sigmoid(self.colour_net(features, view))
        return sigma, rgb


@dataclass
class DensityPass:
    """What a no-grad density pass computed, row by row: the encoding, and the density MLP's
    activations (None on the plain float32 path, which computes them again)."""

    encoding: Precomputed
    density_net: MLPActivations | None

    def subset(self, keep: torch.Tensor) -> "DensityPass":
        """The rows ``keep`` selects (a mask over the rows, or their indices)."""
        if keep.dtype == torch.bool and bool(keep.all()):  # early in training nothing is dropped: skip the copies
            return self
        keep = as_rows(keep)
        return DensityPass(Precomputed(self.encoding.features.index_select(0, keep)),
                           self.density_net.subset(keep) if self.density_net is not None else None)
