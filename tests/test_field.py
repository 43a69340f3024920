"""The field (``objnerf/train/field/``): the hash encoding and the MLPs, fused and plain, against
slow loops and float64 autograd."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from objnerf.train.field.encoding import HashGridConfig, HashGridReference


def slow_hash_encoding(table: np.ndarray, config: HashGridConfig, point: np.ndarray) -> tuple[np.ndarray, list]:
    """One point, one loop per level and corner, in float64: the textbook definition. Returns the
    features and, for the gradient, (level, index, weight) of every corner used."""
    features, uses = [], []
    for level, resolution in enumerate(config.resolutions()):
        scaled = point * resolution
        cell = np.minimum(np.floor(scaled), resolution - 1).astype(np.int64)
        frac = scaled - cell
        value = np.zeros(config.features_per_level)
        for corner in itertools.product((0, 1), repeat=3):
            c = cell + np.array(corner)
            if (resolution + 1) ** 3 <= config.table_size:
                index = c[0] + (resolution + 1) * (c[1] + (resolution + 1) * c[2])
            else:
                index = ((c[0] * 1) ^ (c[1] * 2654435761) ^ (c[2] * 805459861)) % config.table_size
            weight = np.prod([frac[a] if corner[a] else 1 - frac[a] for a in range(3)])
            value += weight * table[level, index]
            uses.append((level, index, weight))
        features.append(value)
    return np.concatenate(features), uses


def test_hash_encoding_against_a_slow_loop():
    config = HashGridConfig(levels=6, log2_table_size=10, features_per_level=2, base_resolution=4, finest_resolution=64)
    dense = [config.level_is_dense(r) for r in config.resolutions()]
    assert any(dense) and not all(dense), "the test needs dense and hashed levels"
    encoding = HashGridReference(config).double()
    with torch.no_grad():
        encoding.tables.uniform_(-1, 1)
    rng = np.random.default_rng(2)
    points = np.concatenate([rng.random((40, 3)),
                             np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.25, 0.5, 0.75], [1.0, 0.0, 0.5]]),
                             np.array([[k / 16, 3 / 16, 1.0] for k in range(17)])])  # on cell boundaries
    ours = encoding(torch.from_numpy(points))
    upstream = torch.from_numpy(rng.normal(size=ours.shape))
    (ours * upstream).sum().backward()
    table = encoding.tables.detach().numpy()
    expected_grad = np.zeros_like(table)
    for p, point in enumerate(points):
        value, uses = slow_hash_encoding(table, config, point)
        np.testing.assert_allclose(ours[p].detach().numpy(), value, rtol=1e-12, atol=1e-14)
        f = config.features_per_level
        for level, index, weight in uses:
            expected_grad[level, index] += weight * upstream[p, level * f:(level + 1) * f].numpy()
    np.testing.assert_allclose(encoding.tables.grad.numpy(), expected_grad, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("features, random_points", [(2, 5000), (2, 3), (1, 700), (4, 700)])
def test_fused_encoding_matches_the_reference(features: int, random_points: int):
    """F = 2 runs the unrolled kernel, other F the generic one; 3 points is fewer than the
    kernel's prefetch distance."""
    from objnerf import kernels
    from objnerf.train.field import encoding

    assert kernels.available(), "the fused extension must build here (make builds it at install time)"
    config = HashGridConfig(levels=8, log2_table_size=12, features_per_level=features, base_resolution=4, finest_resolution=256)
    dense = [config.level_is_dense(r) for r in config.resolutions()]
    assert any(dense) and not all(dense)
    reference = HashGridReference(config)
    fast = encoding.HashGridFused(config)
    with torch.no_grad():
        reference.tables.uniform_(-1, 1)
        fast.tables.copy_(reference.tables)
    rng = np.random.default_rng(3)
    points = np.concatenate([rng.random((random_points, 3)), np.eye(3), np.ones((1, 3)), np.zeros((1, 3)),
                             np.array([[k / 64, (k % 7) / 8, 1.0] for k in range(65)])]).astype(np.float32)
    p_ref = torch.from_numpy(points).requires_grad_(True)
    p_fast = torch.from_numpy(points.copy()).requires_grad_(True)
    out_ref, out_fast = reference(p_ref), fast(p_fast)
    upstream = torch.from_numpy(rng.normal(size=out_ref.shape).astype(np.float32))
    (out_ref * upstream).sum().backward()
    (out_fast * upstream).sum().backward()

    def relative(a, b):
        return float(((a - b).norm() / b.norm()).detach())

    assert relative(out_fast, out_ref) <= 1e-5
    assert relative(fast.tables.grad, reference.tables.grad) <= 1e-5
    assert relative(p_fast.grad, p_ref.grad) <= 1e-5


@pytest.mark.parametrize("log2_table_size, random_points", [(12, 5000), (12, 3), (19, 2000)])
def test_vectorised_encoding_is_the_scalar_kernel_to_the_bit(log2_table_size: int, random_points: int):
    """The vector forward and backward (F = 2; with AVX-512 sixteen points in lanes, with AVX2
    only eight) give the scalar loops' results bit for bit: the same roundings in the same
    order. Points on cell boundaries, the box's faces and corners, -0.0, counts that are not
    multiples of 16 or 8 (the scalar tail), and
    the default 2^19 tables; the backward with and without the points' gradient. The tables'
    gradient is also checked against the plain PyTorch reference (the test above checks the
    points' gradient against it)."""
    from objnerf import kernels

    assert kernels.available(), "the fused extension must build here (make builds it at install time)"
    ext = kernels.extension()
    features = kernels.cpu_features().split()
    expected = "avx512" if "avx512f" in features else "avx2" if "avx2" in features else ""
    assert ext.vector_isa() == expected, "a build for this CPU holds the widest vector paths it has instructions for"
    config = HashGridConfig(levels=16 if log2_table_size == 19 else 8, log2_table_size=log2_table_size, features_per_level=2,
                            base_resolution=16 if log2_table_size == 19 else 4, finest_resolution=2048 if log2_table_size == 19 else 256)
    resolutions = config.resolutions()
    dense = [config.level_is_dense(r) for r in resolutions]
    assert any(dense) and not all(dense)
    reference = HashGridReference(config)
    with torch.no_grad():
        reference.tables.uniform_(-1, 1)
    rng = np.random.default_rng(4)
    points = np.concatenate([rng.random((random_points, 3)), np.eye(3), np.ones((1, 3)), np.zeros((1, 3)),
                             np.array([[k / 64, (k % 7) / 8, 1.0] for k in range(65)]),
                             np.array([[-0.0, 0.5, 1 - 1 / 4096]])]).astype(np.float32)
    points = torch.from_numpy(points)
    tables = reference.tables.detach().contiguous()
    vector = ext.forward(points, tables, resolutions, dense, vectorised=True)
    scalar = ext.forward(points, tables, resolutions, dense, vectorised=False)
    assert torch.equal(vector, scalar)
    upstream = torch.from_numpy(rng.normal(size=vector.shape).astype(np.float32))
    grad_vector = ext.backward(upstream, points, tables, resolutions, dense, False, vectorised=True)[0]
    grad_scalar = ext.backward(upstream, points, tables, resolutions, dense, False, vectorised=False)[0]
    assert torch.equal(grad_vector, grad_scalar)
    # with the points' gradient too (pose optimisation)
    both_vector = ext.backward(upstream, points, tables, resolutions, dense, True, vectorised=True)
    both_scalar = ext.backward(upstream, points, tables, resolutions, dense, True, vectorised=False)
    assert torch.equal(both_vector[0], grad_scalar) and torch.equal(both_vector[1], both_scalar[1])
    assert float(both_scalar[1].abs().max()) > 0
    (reference(points) * upstream).sum().backward()
    assert float((grad_vector - reference.tables.grad).norm() / reference.tables.grad.norm()) <= 1e-5


CPU_FEATURES_OF_FLOAT32_KERNEL = {"avx512": ("avx512f",), "avx2": ("avx2", "fma")}


def _mlp_outputs_and_grads(mlp, blocks, upstream):
    """Output, input-block gradients and weight gradients of ``mlp(*blocks)``."""
    mlp.zero_grad()
    blocks = [b.detach().clone().requires_grad_(True) for b in blocks]
    out = mlp(*blocks)
    (out * upstream).sum().backward()
    return [out.detach()] + [b.grad for b in blocks] + [p.grad.clone() for p in mlp.parameters()]


def _assert_matches_float64_autograd(mlp, tolerance: float) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """``mlp`` (widths 31-64-64-3) on a 5000-row input given as two column blocks against
    autograd's float64 gradients of the concatenated input, each output and gradient within
    ``tolerance`` relative; returns the input, the upstream gradient and what ``mlp`` gave."""
    from objnerf.train.field.mlp import BiasFreeMLP

    wide = BiasFreeMLP([31, 64, 64, 3]).double()
    wide.load_state_dict(mlp.state_dict())
    x, upstream = torch.randn(5000, 31), torch.randn(5000, 3)
    got = _mlp_outputs_and_grads(mlp, [x[:, :15], x[:, 15:]], upstream)
    expected = _mlp_outputs_and_grads(wide, [x.double()], upstream.double())
    expected[1:2] = [expected[1][:, :15], expected[1][:, 15:]]
    assert all(g.dtype == torch.float32 for g in got) and len(got) == len(expected)
    for g, e in zip(got, expected):
        assert float((g.double() - e).norm() / e.norm()) <= tolerance
    return x, upstream, got


def test_mlp_explicit_backward_in_float64_against_autograd():
    """The MLP's hand-written backward (``objnerf/train/field/mlp.py``), run in float64 on an input
    given as two column blocks: autograd's float64 gradients of the concatenated input (up to
    the float32 weights and outputs)."""
    from objnerf.train.field.mlp import BiasFreeMLP

    torch.manual_seed(0)
    mlp = BiasFreeMLP([31, 64, 64, 3], torch.float64)
    x, upstream, got = _assert_matches_float64_autograd(mlp, 1e-6)
    # a block without grad gets none, and the others are unchanged
    view = x[:, 15:].clone()
    features = x[:, :15].clone().requires_grad_(True)
    (mlp(features, view) * upstream).sum().backward()
    assert view.grad is None and torch.allclose(features.grad, got[1])


@pytest.mark.parametrize("kernel", ["amx", "onednn"])
def test_mlp_in_bfloat16_against_a_float64_emulation(kernel: str):
    """Each bfloat16 MLP path against the same equations in float64 with the same values rounded
    to bfloat16: each layer's input and weights and each gradient flowing into a layer; on the
    oneDNN path also the output and the weights' gradients, which its products write in
    bfloat16 (the AMX kernel returns them in float32, so it is held 50 times closer). Against
    exact float64 the gradients differ by a few percent: pre-activations within bfloat16 rounding
    of zero flip their ReLU."""
    from objnerf import kernels
    from objnerf.train.field.cpu import amx_mlp_here
    from objnerf.train.field.mlp import BiasFreeMLP

    # a build for this CPU holds the kernel exactly when the CPU has the tiles (Linux grants them)
    assert amx_mlp_here() == (kernels.available() and "amx_bf16" in kernels.cpu_features().split())
    if kernel == "amx" and not amx_mlp_here():
        with pytest.raises(ValueError, match="AMX"):
            BiasFreeMLP([31, 64, 64, 3], torch.bfloat16, bfloat16_kernel="amx")
        pytest.skip("this CPU has no AMX tiles: the AMX kernel's refusal was checked, its arithmetic was not run")

    def bf16(t):
        return t.to(torch.bfloat16).double()

    stored = bf16 if kernel == "onednn" else (lambda t: t)  # how outputs and weight gradients come back
    torch.manual_seed(0)
    mlp = BiasFreeMLP([31, 64, 64, 3], torch.bfloat16, bfloat16_kernel=kernel)
    x, upstream = torch.randn(5000, 31), torch.randn(5000, 3)
    got = _mlp_outputs_and_grads(mlp, [x[:, :15], x[:, 15:]], upstream)

    weights = [bf16(m.weight.detach()) for m in mlp if isinstance(m, torch.nn.Linear)]
    hidden = [bf16(x)]
    for w in weights[:-1]:
        hidden.append(bf16(torch.relu(hidden[-1] @ w.T)))
    out = stored(hidden[-1] @ weights[-1].T)
    grad, grad_weights = bf16(upstream), [None] * 3
    for layer in (2, 1, 0):
        grad_weights[layer] = stored(grad.T @ hidden[layer])
        grad = grad @ weights[layer]
        if layer:
            grad = bf16(grad) * (hidden[layer] > 0)
    grad = stored(grad)
    tolerance = 1e-3 if kernel == "onednn" else 2e-5
    for g, e in zip(got, [out, grad[:, :15], grad[:, 15:]] + grad_weights):
        assert float((g.double() - e).norm() / e.norm()) <= tolerance


@pytest.mark.parametrize("kernel", ["avx512", "avx2"])
def test_the_float32_mlp_kernel_against_float64(kernel: str):
    """Each fused float32 kernel (``csrc/mlp_f32.cpp``, AVX-512 or AVX2; the fused MLP where the
    CPU has no AMX) against autograd in float64: outputs and gradients within 1e-5 relative,
    through ``BiasFreeMLP`` on an input given as two column blocks and straight through the
    extension on widths that are not multiples of 16, a single row and row counts past a block of
    64; a NaN stays in its row. A kernel is built exactly where the CPU has its instructions (a
    clear error elsewhere), the fused field picks the fastest built, and where both are built they
    give the same bits."""
    from objnerf import kernels
    from objnerf.train.field.cpu import float32_kernels_here
    from objnerf.train.field.mlp import FUSED_FLOAT32_KERNELS, BiasFreeMLP
    from objnerf.train.field.nerf import ObjectField

    assert kernels.available(), "the fused extension must build here (make builds it at install time)"
    features = kernels.cpu_features().split()
    expected = tuple(k for k in FUSED_FLOAT32_KERNELS if all(f in features for f in CPU_FEATURES_OF_FLOAT32_KERNEL[k]))
    assert float32_kernels_here() == expected, "a build for this CPU holds exactly the kernels it has instructions for"
    if kernel not in float32_kernels_here():
        with pytest.raises(ValueError, match="not built here"):
            BiasFreeMLP([31, 64, 64, 3], float32_kernel=kernel)
        with pytest.raises(RuntimeError, match="not built here"):
            kernels.extension().mlp_forward_f32(torch.zeros(3, 4), [torch.zeros(4, 4)], kernel)
        pytest.skip(f"this CPU lacks {' and '.join(CPU_FEATURES_OF_FLOAT32_KERNEL[kernel])}: the {kernel} kernel's "
                    "refusal was checked, its arithmetic was not run")
    field = ObjectField(torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), HashGridConfig(levels=2, log2_table_size=8), kernels="fused")
    assert field.density_net.fused_kernel(torch.zeros(1, 4)) == float32_kernels_here()[0]  # bfloat16 (AMX) is opt-in
    ext = kernels.extension()
    torch.manual_seed(0)
    _assert_matches_float64_autograd(BiasFreeMLP([31, 64, 64, 3], float32_kernel=kernel), 1e-5)
    for widths, rows in [([5, 16, 7], 65), ([32, 64, 16], 1), ([17, 33, 64, 1], 300), ([64, 64], 128), ([31, 48, 3], 77)]:
        weights = [torch.randn(o, i) / i ** 0.5 for i, o in zip(widths[:-1], widths[1:])]
        x, upstream = torch.randn(rows, widths[0]), torch.randn(rows, widths[-1])
        leaf = x.double().requires_grad_(True)
        exact = [w.double().requires_grad_(True) for w in weights]
        h = leaf
        for w in exact[:-1]:
            h = torch.relu(h @ w.T)
        out = h @ exact[-1].T
        out.backward(upstream.double())
        grad_x, *grad_weights = ext.mlp_backward_f32(x, weights, upstream, True, kernel)
        without_x = ext.mlp_backward_f32(x, weights, upstream, False, kernel)
        assert without_x[0] is None and all(torch.equal(a, b) for a, b in zip(without_x[1:], grad_weights))
        got = [ext.mlp_forward_f32(x, weights, kernel), grad_x, *grad_weights]
        # the forward that keeps its hidden layers, and the backward that reads them: the same bits
        kept_out, *kept = ext.mlp_forward_f32_keeping(x, weights, kernel)
        assert len(kept) == len(weights) - 1 and all(len(h) == -(-rows // 8) * 8 for h in kept)
        h = x.double()
        for w, hidden in zip(weights[:-1], kept):  # each a layer's ReLU output, zero-padded
            h = torch.relu(h @ w.double().T)
            assert torch.allclose(hidden[:rows, :w.shape[0]].double(), h, atol=1e-5) and not hidden[rows:].any()
            assert not hidden[:, w.shape[0]:].any()
        from_kept = ext.mlp_backward_f32(x, weights, upstream, True, kernel, kept)
        assert torch.equal(kept_out, got[0]) and all(torch.equal(a, b) for a, b in zip(from_kept, got[1:])), (widths, rows)
        # the input's gradient in its first columns only (the colour MLP's features, not its view
        # directions): those columns' bits, and the same weight gradients
        for columns in sorted({1, (widths[0] + 1) // 2, 16 if widths[0] > 16 else widths[0]}):
            for hidden in ([], kept):
                part = ext.mlp_backward_f32(x, weights, upstream, True, kernel, hidden, columns)
                assert part[0].shape == (rows, columns) and torch.equal(part[0], grad_x[:, :columns]), (widths, columns)
                assert all(torch.equal(a, b) for a, b in zip(part[1:], grad_weights)), (widths, columns)
        for g, e in zip(got, [out.detach(), leaf.grad] + [w.grad for w in exact]):
            assert g.dtype == torch.float32 and g.shape == e.shape
            assert float((g.double() - e).norm() / e.norm()) <= 1e-5, (widths, rows)
        for other in float32_kernels_here():  # the same sums in the same order: the same bits
            again = [ext.mlp_forward_f32(x, weights, other), *ext.mlp_backward_f32(x, weights, upstream, True, other)]
            assert all(torch.equal(a, b) for a, b in zip(again, got)), (kernel, other, widths, rows)
    x = torch.randn(200, 32)
    x[130, 5] = float("nan")
    out = ext.mlp_forward_f32(x, [torch.randn(64, 32) / 6, torch.randn(16, 64) / 8], kernel)
    assert out[130].isnan().all() and not out[torch.arange(200) != 130].isnan().any()
    with pytest.raises(RuntimeError, match="widths must be 1 to 64"):
        ext.mlp_forward_f32(torch.zeros(3, 65), [torch.zeros(4, 65)], kernel)
    with pytest.raises(RuntimeError, match="takes 5 inputs"):
        ext.mlp_forward_f32(torch.zeros(3, 4), [torch.zeros(4, 5)], kernel)
    weights = [torch.randn(64, 32), torch.randn(16, 64)]
    _, kept = ext.mlp_forward_f32_keeping(torch.zeros(9, 32), weights, kernel)
    with pytest.raises(RuntimeError, match="forward_f32_keeping's for this x"):  # kept from 9 rows, not 20
        ext.mlp_backward_f32(torch.zeros(20, 32), weights, torch.zeros(20, 16), True, kernel, [kept])
    for columns in (0, 33):
        with pytest.raises(RuntimeError, match="input_grad_columns must be -1"):
            ext.mlp_backward_f32(torch.zeros(9, 32), weights, torch.zeros(9, 16), True, kernel, [], columns)


def test_the_amx_mlp_on_odd_shapes_and_row_counts():
    """The AMX kernel pads widths to 16 and rows to blocks of 128 itself: widths that are not
    multiples of 16, a single row, a row count one past a block, and the input's gradient left
    out, against a float64 emulation (as above)."""
    from objnerf import kernels
    from objnerf.train.field.cpu import amx_mlp_here

    if not amx_mlp_here():
        with pytest.raises(RuntimeError, match="AMX"):
            kernels.extension().mlp_forward(torch.zeros(1, 4), [torch.zeros(4, 4, dtype=torch.bfloat16)])
        pytest.skip("this CPU has no AMX tiles: the AMX kernel's refusal was checked, its arithmetic was not run")
    ext = kernels.extension()

    def bf16(t):
        return t.to(torch.bfloat16).double()

    torch.manual_seed(1)
    for widths, rows in [([5, 16, 7], 129), ([32, 64, 16], 1), ([17, 33, 64, 1], 300), ([64, 64], 128)]:
        weights = [torch.randn(o, i) / i ** 0.5 for i, o in zip(widths[:-1], widths[1:])]
        x, upstream = torch.randn(rows, widths[0]), torch.randn(rows, widths[-1])
        w = [bf16(m) for m in weights]
        hidden = [bf16(x)]
        for m in w[:-1]:
            hidden.append(bf16(torch.relu(hidden[-1] @ m.T)))
        grad, grad_weights = bf16(upstream), [None] * len(w)
        for layer in reversed(range(len(w))):
            grad_weights[layer] = grad.T @ hidden[layer]
            grad = grad @ w[layer]
            if layer:
                grad = bf16(grad) * (hidden[layer] > 0)
        bf = [m.to(torch.bfloat16) for m in weights]
        out = ext.mlp_forward(x, bf)
        grad_x, *got_weights = ext.mlp_backward(x, bf, upstream, True)
        without_x = ext.mlp_backward(x, bf, upstream, False)
        assert without_x[0] is None and all(torch.equal(a, b) for a, b in zip(without_x[1:], got_weights))
        for g, e in zip([out, grad_x, *got_weights], [hidden[-1] @ w[-1].T, grad, *grad_weights]):
            assert g.dtype == torch.float32 and g.shape == e.shape
            assert float((g.double() - e).norm() / e.norm()) <= 2e-5, (widths, rows)
    # a NaN carries through the ReLU to its row's output, as in torch, and touches no other row
    x = torch.randn(200, 32)
    x[130, 5] = float("nan")
    weights = [(torch.randn(64, 32) / 6).to(torch.bfloat16), (torch.randn(16, 64) / 8).to(torch.bfloat16)]
    out = ext.mlp_forward(x, weights)
    assert out[130].isnan().all() and not out[torch.arange(200) != 130].isnan().any()
    with pytest.raises(RuntimeError, match="widths must be 1 to 64"):
        ext.mlp_forward(torch.zeros(3, 65), [torch.zeros(4, 65, dtype=torch.bfloat16)])
    with pytest.raises(RuntimeError, match="takes 5 inputs"):
        ext.mlp_forward(torch.zeros(3, 4), [torch.zeros(4, 5, dtype=torch.bfloat16)])


def test_the_density_unit_against_its_closed_form():
    """Instant-NGP's unit (``density_unit=box``): the same weights give ``exp(raw) / L`` per metre,
    ``L`` the box's mean side, against ours (per metre: ``exp(raw)``), in the one-pass density,
    the no-grad density pass and its gradient (``d sigma / d raw = sigma``, the same for both)."""
    from objnerf.train.field.nerf import ObjectField

    box = torch.tensor([[-0.1, -0.2, 0.0], [0.3, 0.2, 0.05]])
    side = float((box[1] - box[0]).double().mean())  # (0.4 + 0.4 + 0.05) / 3 m
    config = HashGridConfig(levels=4, log2_table_size=10, base_resolution=4, finest_resolution=64)
    torch.manual_seed(0)
    metre = ObjectField(box, config, kernels="reference", density_unit="metre")
    unit = ObjectField(box, config, kernels="reference", density_unit="box")
    unit.load_state_dict(metre.state_dict())
    with torch.no_grad():
        metre.encoding.tables.uniform_(-1, 1)
        unit.encoding.tables.copy_(metre.encoding.tables)
    points = box[0] + torch.rand(300, 3) * (box[1] - box[0])
    sigma_metre, sigma_unit = metre.density(points), unit.density(points)
    assert torch.allclose(sigma_unit.double(), sigma_metre.double() / side, rtol=1e-5)
    assert torch.allclose(unit.density_pass(points)[0], sigma_unit.detach(), rtol=1e-6)
    sigma_unit.sum().backward()
    sigma_metre.sum().backward()
    grad_unit, grad_metre = unit.density_net.weights()[-1].grad[0], metre.density_net.weights()[-1].grad[0]
    assert torch.allclose(grad_unit.double(), grad_metre.double() / side, rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="density_unit"):
        ObjectField(box, config, kernels="reference", density_unit="furlong")


def test_reusing_the_density_pass_changes_nothing():
    """The training pass takes the kept samples' encoding and density-MLP activations from the
    no-grad early-termination pass (fused path): outputs and every gradient must be those of
    computing them again."""
    from objnerf.train.field.nerf import ObjectField

    torch.manual_seed(0)
    config = HashGridConfig(levels=6, log2_table_size=14, base_resolution=4, finest_resolution=200)
    field = ObjectField(torch.tensor([[-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]]), config, kernels="fused")
    with torch.no_grad():
        field.encoding.tables.uniform_(-1, 1)
    positions = (torch.rand(3000, 3) * 0.2 + torch.tensor([-0.1, -0.1, 0.0])).requires_grad_(True)
    directions = torch.nn.functional.normalize(torch.randn(3000, 3), dim=-1)
    upstream = torch.randn(3000, 4)

    def outputs_and_grads(reuse):
        field.zero_grad()
        positions.grad = None
        sigma, rgb = field(positions, directions, reuse=reuse)
        (torch.cat([sigma[:, None], rgb], dim=1) * upstream).sum().backward()
        return [sigma.detach(), rgb.detach(), positions.grad.clone()] + [p.grad.clone() for p in field.parameters()]

    # the first pass of a process sometimes rounds exp differently on one thread (seen on the
    # float32 path too, after other tests ran): compare passes after it
    outputs_and_grads(None)
    fresh = outputs_and_grads(None)
    sigma, density_pass = field.density_pass(positions.detach())
    assert torch.equal(sigma, fresh[0])
    reused = outputs_and_grads(density_pass.subset(torch.ones(3000, dtype=torch.bool)))
    for a, b in zip(fresh, reused):
        assert torch.equal(a, b)
    keep = torch.arange(3000) % 3 == 0
    kept = density_pass.subset(keep)
    assert torch.equal(kept.encoding.features, density_pass.encoding.features[keep])
    with pytest.raises(ValueError, match="do not match"):
        field(positions, directions, reuse=kept)
