"""The field's small MLPs: linear layers without biases and ReLU between them (tiny-cuda-nn's
fully fused MLP), with an explicit backward so that they can run in bfloat16 on CPUs with
Intel AMX, where a bfloat16 product of these shapes is 5 to 10 times faster than a float32 one.

For layers ``W_1 .. W_L`` (each ``out x in``) and input ``x``:

    h_0 = x,   z_l = h_{l-1} W_l^T,   h_l = relu(z_l),   output = z_L

and, with ``g_L = dLoss/d output``:

    dLoss/dW_l = g_l^T h_{l-1},   g_{l-1} = (g_l W_l) * [h_{l-1} > 0]   (l > 1; g_0 = g_1 W_1)

In bfloat16 the products accumulate in float32; what is rounded to bfloat16 is each layer's
input and weights, and each gradient flowing back into a layer (8 significant bits, as
tiny-cuda-nn's half precision rounds to 11). Master weights, gradients and the optimiser stay
float32. Two bfloat16 paths:

- ``amx`` (the default where it is built): the fused kernel ``csrc/mlp.cpp`` takes a block of
  128 rows through every layer on AMX tiles while it is in cache, and its backward computes the
  block's hidden layers again instead of keeping them (tiny-cuda-nn's fully fused MLP). The
  output and every gradient it returns are float32.
- ``onednn``: one oneDNN product per layer, the hidden layers kept for the backward; the output
  and the gradients are rounded to bfloat16 as well (its products write bfloat16).

In float32, on CPUs without AMX, ``float32_kernel="avx512"`` or ``"avx2"`` runs
``csrc/mlp_f32.cpp``: the same block-at-a-time design with AVX-512 or AVX2 products (the same
sums in the same order, so the same bits; the tests check it where both build), nothing rounded
beyond float32 (the sums run in another order than torch's, so the
last bits differ from the plain path's). A forward with grad keeps its hidden layers for the
backward there (float32 products cost more than reading them back; the same bits either way).

>>> torch.manual_seed(0) and None
>>> mlp = BiasFreeMLP([4, 8, 2], compute_dtype=torch.float64)
>>> x = torch.randn(3, 4)
>>> wide = torch.relu(x.double() @ mlp[0].weight.double().T) @ mlp[2].weight.double().T
>>> bool(torch.allclose(mlp(x).double(), wide, atol=1e-6))
True
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import nn

from objnerf import kernels
from objnerf.train.field.cpu import amx_mlp_here, float32_kernels_here, onednn_bfloat16_here

BFLOAT16_KERNELS = ("amx", "onednn")

FUSED_FLOAT32_KERNELS = ("avx512", "avx2")  # fastest first

FLOAT32_KERNELS = ("plain", *FUSED_FLOAT32_KERNELS)


def linear_relu(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``relu(x W^T)``; on the CPU in one oneDNN call, the ReLU applied to each output block
    while it is in cache (a separate ReLU pass over bfloat16 costs as much as the product)."""
    if x.device.type == "cpu" and x.dtype == torch.bfloat16 and onednn_bfloat16_here():
        return torch.ops.mkldnn._linear_pointwise(x, weight, None, "relu", [], "")
    return torch.relu_(x @ weight.T)


def padded_rows(n: int) -> int:
    """``n`` rounded up to a multiple of a sixteenth of its power of two (at most 6 % more).

    oneDNN builds a kernel for every new matrix shape (a few ms: a product of 190 k rows took 3
    ms with its shape seen before, 9 ms with a new one), and every training step has its own
    sample count; rounded, the shapes repeat. Padding rows are zero and change nothing: without
    biases a zero row stays zero through every layer and adds nothing to a weight gradient.

    >>> [padded_rows(n) for n in (0, 1, 100, 1000, 190000)]
    [0, 16, 112, 1024, 196608]
    """
    if n == 0:
        return 0
    granule = max(16, 1 << max(0, (n - 1).bit_length() - 4))
    return -(-n // granule) * granule


def _zero_padded(parts: list[torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
    """The column blocks ``parts`` (same rows) side by side in ``dtype``, with zero rows
    appended up to :func:`padded_rows`: one copy, whatever the parts' dtypes."""
    n = len(parts[0])
    out = parts[0].new_empty((padded_rows(n), sum(p.shape[1] for p in parts)), dtype=dtype)
    column = 0
    for part in parts:
        out[:n, column:column + part.shape[1]] = part
        column += part.shape[1]
    out[n:] = 0
    return out


def as_rows(keep: torch.Tensor) -> torch.Tensor:
    """Row indices from a mask or from indices: ``index_select`` with them is 3 to 4 times
    faster here than indexing with a mask (and its backward is an ``index_add``).

    >>> as_rows(torch.tensor([True, False, True])).tolist()
    [0, 2]
    """
    return keep.nonzero(as_tuple=True)[0] if keep.dtype == torch.bool else keep


def _padded_rows_of(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``x[rows]`` with zero rows appended up to :func:`padded_rows` (one ``index_select``,
    several times faster here than indexing with a mask)."""
    out = x.new_empty((padded_rows(len(rows)), x.shape[1]))
    torch.index_select(x, 0, rows, out=out[:len(rows)])
    out[len(rows):] = 0
    return out


@dataclass
class MLPActivations:
    """A forward pass kept for reuse: each layer's input ``h_0 .. h_{L-1}`` (compute dtype, zero
    rows padded to :func:`padded_rows`; none from the AMX kernel, whose backward computes them
    again) and the output (``n`` rows)."""

    hidden: list[torch.Tensor]
    output: torch.Tensor

    def subset(self, keep: torch.Tensor) -> "MLPActivations":
        """The rows ``keep`` selects (a mask over the ``n`` rows, or their indices)."""
        rows = as_rows(keep)
        return MLPActivations([_padded_rows_of(h, rows) for h in self.hidden], self.output.index_select(0, rows))


def forward_activations(inputs: list[torch.Tensor], weights: list[torch.Tensor],
                        compute_dtype: torch.dtype) -> MLPActivations:
    """The forward pass in ``compute_dtype`` (module docstring) of the input made of the column
    blocks ``inputs``, keeping every layer's input."""
    weights = [w.to(compute_dtype) for w in weights]
    hidden = [_zero_padded(inputs, compute_dtype)]
    for w in weights[:-1]:
        hidden.append(linear_relu(hidden[-1], w))
    out = (hidden[-1] @ weights[-1].T)[:len(inputs[0])]
    # float32 out of bfloat16 products: the output feeds exp and sigmoid
    return MLPActivations(hidden, out.to(torch.promote_types(inputs[0].dtype, torch.float32)))


def _side_by_side(inputs: list[torch.Tensor]) -> torch.Tensor:
    """The column blocks as one contiguous float32 matrix (the AMX kernel's input)."""
    x = torch.cat(inputs, dim=1) if len(inputs) > 1 else inputs[0]
    return x.float().contiguous()


def fused_forward(kernel: str, inputs: list[torch.Tensor], weights: list[torch.Tensor]) -> MLPActivations:
    """The forward pass through a fused kernel (``amx``: bfloat16 on AMX tiles, ``avx512`` or
    ``avx2``: float32): only the output is kept (its backward computes the hidden layers again)."""
    ext = kernels.extension()
    if kernel == "amx":
        return MLPActivations([], ext.mlp_forward(_side_by_side(inputs), [w.to(torch.bfloat16) for w in weights]))
    return MLPActivations([], ext.mlp_forward_f32(_side_by_side(inputs), [w.float().contiguous() for w in weights], kernel))


class _FusedMLPFunction(torch.autograd.Function):
    """Inputs: the kernel (``amx``, ``avx512`` or ``avx2``), ``reuse`` (this very forward, made earlier
    without grad), ``keep`` (whether a float32 forward keeps its hidden layers for the backward,
    which then reads them instead of computing them again: the same bits, fewer products; the
    caller sets it when a backward may follow), the number of input blocks, the blocks, the
    weights (float32 masters; the AMX kernel takes them in bfloat16)."""

    @staticmethod
    def forward(ctx, kernel, reuse, keep, n_inputs, *tensors):
        ext = kernels.extension()
        inputs = list(tensors[:n_inputs])
        x = _side_by_side(inputs)
        kept: list[torch.Tensor] = []
        if kernel == "amx":
            weights = [w.to(torch.bfloat16) for w in tensors[n_inputs:]]
            out = reuse.output if reuse is not None else ext.mlp_forward(x, weights)
        else:
            weights = [w.float().contiguous() for w in tensors[n_inputs:]]
            if reuse is not None:
                out = reuse.output
            elif keep:
                out, *kept = ext.mlp_forward_f32_keeping(x, weights, kernel)
            else:
                out = ext.mlp_forward_f32(x, weights, kernel)
        ctx.save_for_backward(x, *weights, *kept)
        ctx.kernel, ctx.n_weights = kernel, len(weights)
        ctx.input_blocks = [(t.shape[1], t.dtype) for t in inputs]
        return out

    @staticmethod
    def backward(ctx, grad_out):
        ext = kernels.extension()
        x, *rest = ctx.saved_tensors
        weights, kept = rest[:ctx.n_weights], rest[ctx.n_weights:]
        input_needs_grad = ctx.needs_input_grad[4:4 + len(ctx.input_blocks)]
        want_input_grad = any(input_needs_grad)
        if ctx.kernel == "amx":
            grad_x, *grad_weights = ext.mlp_backward(x, weights, grad_out.float().contiguous(), want_input_grad)
        else:
            # the input's gradient up to the last block that needs it: the colour MLP's features,
            # not its view directions after them
            ends = itertools.accumulate(width for width, _ in ctx.input_blocks)
            columns = max((end for end, needed in zip(ends, input_needs_grad) if needed), default=-1)
            grad_x, *grad_weights = ext.mlp_backward_f32(x, weights, grad_out.float().contiguous(), want_input_grad, ctx.kernel,
                                                         kept, columns)
        grad_inputs, column = [], 0
        for (width, dtype), needed in zip(ctx.input_blocks, input_needs_grad):
            grad_inputs.append(grad_x[:, column:column + width].to(dtype) if needed else None)
            column += width
        return (None, None, None, None, *grad_inputs, *grad_weights)


class _BiasFreeMLPFunction(torch.autograd.Function):
    """Inputs: ``compute_dtype``, ``reuse`` (this very forward, made earlier without grad: its
    values are used, not the inputs'), the number of input blocks, the blocks, the weights."""

    @staticmethod
    def forward(ctx, compute_dtype, reuse, n_inputs, *tensors):
        inputs = list(tensors[:n_inputs])
        weights = [w.to(compute_dtype) for w in tensors[n_inputs:]]  # once: the backward uses them too
        activations = reuse if reuse is not None else forward_activations(inputs, weights, compute_dtype)
        ctx.save_for_backward(*activations.hidden, *weights)
        ctx.n_layers, ctx.n_rows = len(weights), len(inputs[0])
        ctx.input_blocks = [(x.shape[1], x.dtype) for x in inputs]
        return activations.output

    @staticmethod
    def backward(ctx, grad_out):
        saved = ctx.saved_tensors
        hidden, weights = saved[:ctx.n_layers], saved[ctx.n_layers:]
        input_needs_grad = ctx.needs_input_grad[3:3 + len(ctx.input_blocks)]
        grad = _zero_padded([grad_out], weights[0].dtype)
        grad_weights = [None] * ctx.n_layers
        for layer in reversed(range(1, ctx.n_layers)):
            grad_weights[layer] = (grad.T @ hidden[layer]).float()  # the master weights are float32
            grad = torch.ops.aten.threshold_backward(grad @ weights[layer], hidden[layer], 0.0)  # ReLU: h > 0
        grad_weights[0] = (grad.T @ hidden[0]).float()
        grad_inputs, column = [], 0
        for (width, dtype), needed in zip(ctx.input_blocks, input_needs_grad):
            # only the blocks that need it: the colour MLP's view-direction block does not
            block = grad @ weights[0][:, column:column + width] if needed else None
            grad_inputs.append(block[:ctx.n_rows].to(dtype) if needed else None)
            column += width
        return (None, None, None, *grad_inputs, *grad_weights)


class BiasFreeMLP(nn.Sequential):
    """``Linear(no bias), ReLU, ..., Linear(no bias)`` over ``widths``, applied to the column
    blocks it is given side by side (``mlp(a, b)`` is ``mlp(torch.cat([a, b], 1))``).

    ``compute_dtype``: float32 runs the plain ``nn.Sequential`` (the reference), or with
    ``float32_kernel="avx512"`` or ``"avx2"`` that fused float32 kernel for CPU inputs; another dtype (bfloat16
    on AMX CPUs) runs, for CPU inputs, the fused AMX kernel when it is bfloat16 and
    ``bfloat16_kernel`` is ``amx`` (the default where the kernel is built), else
    :class:`_BiasFreeMLPFunction` in that dtype (the blocks copied once, straight into its padded
    compute-dtype input). Outputs are float32 (float64 for float64 inputs). The parameters are the
    same either way (``0.weight``, ``2.weight``, ...).
    """

    def __init__(self, widths: list[int], compute_dtype: torch.dtype = torch.float32, bfloat16_kernel: str | None = None,
                 float32_kernel: str = "plain"):
        layers: list[nn.Module] = []
        for i, (fan_in, fan_out) in enumerate(zip(widths[:-1], widths[1:])):
            if i:
                layers.append(nn.ReLU(inplace=True))
            layers.append(nn.Linear(fan_in, fan_out, bias=False))
        super().__init__(*layers)
        self.compute_dtype = compute_dtype
        if bfloat16_kernel is None:
            bfloat16_kernel = "amx" if compute_dtype == torch.bfloat16 and amx_mlp_here() else "onednn"
        if bfloat16_kernel not in BFLOAT16_KERNELS:
            raise ValueError(f"unknown bfloat16 kernel {bfloat16_kernel!r}; allowed: {', '.join(BFLOAT16_KERNELS)}")
        if bfloat16_kernel == "amx" and not amx_mlp_here():
            raise ValueError("the fused AMX MLP is not built here, or this CPU has no AMX tiles")
        self.bfloat16_kernel = bfloat16_kernel
        self.float32_kernel = float32_kernel

    @property
    def float32_kernel(self) -> str:
        return self._float32_kernel

    @float32_kernel.setter
    def float32_kernel(self, kernel: str) -> None:
        if kernel not in FLOAT32_KERNELS:
            raise ValueError(f"unknown float32 kernel {kernel!r}; allowed: {', '.join(FLOAT32_KERNELS)}")
        if kernel != "plain" and kernel not in float32_kernels_here():
            needs = {"avx512": "AVX-512", "avx2": "AVX2 and FMA"}[kernel]
            raise ValueError(f"the fused float32 MLP kernel {kernel!r} is not built here (it needs {needs})")
        self._float32_kernel = kernel

    def fused_kernel(self, x: torch.Tensor) -> str | None:
        """The fused kernel that runs for input ``x`` (``amx``, ``avx512``, ``avx2``), or None."""
        if x.device.type != "cpu":
            return None
        if self.compute_dtype == torch.float32:
            return self.float32_kernel if self.float32_kernel != "plain" and x.dtype == torch.float32 else None
        return "amx" if self.compute_dtype == torch.bfloat16 and self.bfloat16_kernel == "amx" else None

    def mixed_precision(self, x: torch.Tensor) -> bool:
        return self.compute_dtype != torch.float32 and x.device.type == "cpu"

    def on_amx(self, x: torch.Tensor) -> bool:
        return self.fused_kernel(x) == "amx"

    def weights(self) -> list[torch.Tensor]:
        return [m.weight for m in self if isinstance(m, nn.Linear)]

    @torch.no_grad()
    def forward_keeping(self, *inputs: torch.Tensor) -> MLPActivations | None:
        """The forward pass without grad, kept to be passed back as ``reuse`` on the same rows;
        None on the plain path, which recomputes instead."""
        kernel = self.fused_kernel(inputs[0])
        if kernel is not None:
            return fused_forward(kernel, list(inputs), self.weights())
        if not self.mixed_precision(inputs[0]):
            return None
        return forward_activations(list(inputs), self.weights(), self.compute_dtype)

    def forward(self, *inputs: torch.Tensor, reuse: MLPActivations | None = None) -> torch.Tensor:
        kernel = self.fused_kernel(inputs[0])
        if kernel is None and not self.mixed_precision(inputs[0]):
            return super().forward(torch.cat(inputs, dim=1) if len(inputs) > 1 else inputs[0])
        if reuse is not None and len(reuse.output) != len(inputs[0]):
            raise ValueError(f"reused activations have {len(reuse.output)} rows, the input {len(inputs[0])}")
        if kernel is not None:
            return _FusedMLPFunction.apply(kernel, reuse, torch.is_grad_enabled(), len(inputs), *inputs, *self.weights())
        return _BiasFreeMLPFunction.apply(self.compute_dtype, reuse, len(inputs), *inputs, *self.weights())
