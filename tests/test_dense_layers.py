"""The dense layer operators: torch's products, bit for bit, forward and backward.

dense_elu = bmm + bias_elu, dense_relu = relu(baddbmm), dense_linear = baddbmm.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from icil.nn.batched import BatchedMLP, member_generators, reference_layers
from icil.nn.fused import DENSE_ACTIVATIONS, bias_elu, dense_op

SHAPES = [  # (members, rows, inputs, hidden): the networks' layers, then edges of the tile loops
    (3, 64, 7, 64), (3, 64, 64, 64), (4, 32, 64, 64), (3, 128, 32, 64), (2, 64, 18, 64), (2, 64, 16, 64),
    (1, 64, 64, 64), (1, 64, 7, 64), (2, 17, 5, 33), (2, 100, 100, 100), (2, 128, 128, 48), (3, 31, 3, 16),
    (2, 64, 2, 2), (1, 16, 2, 3),
    (2, 129, 64, 64), (2, 64, 129, 64), (2, 64, 64, 129), (2, 15, 64, 64), (2, 300, 8, 64),  # bmm's path
    (2, 1, 64, 64), (2, 64, 1, 64), (2, 64, 64, 1), (2, 4, 4, 4),
]


def inputs(members: int, rows: int, width: int, hidden: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(members, rows, width, generator=gen).requires_grad_(),
            (torch.randn(members, width, hidden, generator=gen) / width**0.5).requires_grad_(),
            torch.randn(members, 1, hidden, generator=gen).requires_grad_()]


def reference(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    return bias_elu(torch.bmm(x, weight), bias)


TORCH_LAYERS = {"elu": reference, "relu": lambda x, w, b: torch.relu(torch.baddbmm(b, x, w)),
                "linear": lambda x, w, b: torch.baddbmm(b, x, w)}
OPERATORS = {f"dense_{a}": (dense_op(a), TORCH_LAYERS[a]) for a in DENSE_ACTIVATIONS}  # ours, torch's


@pytest.mark.parametrize("op", OPERATORS)
@pytest.mark.parametrize("shape", SHAPES)
def test_same_bits_as_torch(op: str, shape: tuple[int, int, int, int]) -> None:
    ours_fn, theirs_fn = OPERATORS[op]
    x, weight, bias = inputs(*shape)
    upstream = torch.randn(shape[0], shape[1], shape[3], generator=torch.Generator().manual_seed(1))
    ours, theirs = ours_fn(x, weight, bias), theirs_fn(x, weight, bias)
    assert torch.equal(ours, theirs)
    for a, b in zip(torch.autograd.grad(ours, (x, weight, bias), upstream),
                    torch.autograd.grad(theirs, (x, weight, bias), upstream)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("op", OPERATORS)
@pytest.mark.parametrize("wanted", [w for n in (1, 2) for w in itertools.combinations(range(3), n)])
def test_only_the_asked_gradients(op: str, wanted: tuple[int, ...]) -> None:
    """autograd.grad for a subset (ICIL's two passes, a frozen energy model) gives the full backward's bits."""
    ours_fn, theirs_fn = OPERATORS[op]
    tensors = inputs(3, 64, 18, 64)
    upstream = torch.randn(3, 64, 64, generator=torch.Generator().manual_seed(2))
    subset = [tensors[i] for i in wanted]
    ours = torch.autograd.grad(ours_fn(*tensors), subset, upstream)
    theirs = torch.autograd.grad(theirs_fn(*tensors), subset, upstream)
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))


@pytest.mark.parametrize("op", OPERATORS)
def test_input_without_gradient_and_expanded_upstream(op: str) -> None:
    """A first layer's input needs no gradient; the gradient of a sum arrives expanded."""
    ours_fn, theirs_fn = OPERATORS[op]
    x, weight, bias = inputs(3, 64, 7, 64)
    x = x.detach()
    ours = torch.autograd.grad(ours_fn(x, weight, bias).sum(), (weight, bias))
    theirs = torch.autograd.grad(theirs_fn(x, weight, bias).sum(), (weight, bias))
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))


@pytest.mark.parametrize("op", OPERATORS)
def test_second_derivatives_same_bits(op: str) -> None:
    """With create_graph (ValueDICE's gradient penalty) the backward is torch's own formulas."""
    ours_fn, theirs_fn = OPERATORS[op]
    x, weight, bias = inputs(3, 64, 16, 64)

    def penalty_grads(fn) -> tuple[torch.Tensor, ...]:
        (dx,) = torch.autograd.grad(fn(x, weight, bias).pow(2).sum(), x, create_graph=True)
        return torch.autograd.grad(dx.pow(2).sum(), (weight, bias, x))

    assert all(torch.equal(a, b) for a, b in zip(penalty_grads(ours_fn), penalty_grads(theirs_fn)))


@pytest.mark.parametrize("op", OPERATORS)
def test_a_member_does_not_depend_on_the_others(op: str) -> None:
    ours_fn = OPERATORS[op][0]
    x, weight, bias = inputs(5, 64, 16, 64)
    upstream = torch.randn(5, 64, 64, generator=torch.Generator().manual_seed(3))
    grads = torch.autograd.grad(ours_fn(x, weight, bias), (x, weight, bias), upstream)
    alone = torch.autograd.grad(ours_fn(x[2:3], weight[2:3], bias[2:3]), (x, weight, bias), upstream[2:3])
    assert all(torch.equal(a[2], b[2]) for a, b in zip(grads, alone))


@pytest.mark.parametrize("shapes", [
    ((2, 3, 4), (2, 5, 6), (2, 1, 6)), ((2, 3, 4), (2, 4, 6), (2, 2, 6)), ((2, 3, 4), (3, 4, 6), (3, 1, 6)),
])
@pytest.mark.parametrize("op", OPERATORS)
def test_bad_shapes_are_named(op: str, shapes) -> None:
    expected = rf"icil::{op}: x \[M, N, K\], weight \[M, K, H\] and bias \[M, 1, H\] expected, got "
    with pytest.raises(RuntimeError, match=expected + r"\[" + ", ".join(map(str, shapes[0]))):
        OPERATORS[op][0](*(torch.zeros(s) for s in shapes))


@pytest.mark.parametrize("op", OPERATORS)
def test_float64_is_refused(op: str) -> None:
    x, weight, bias = (t.detach().double() for t in inputs(2, 16, 4, 8))
    with pytest.raises(RuntimeError, match=f"icil::{op}: float32"):
        OPERATORS[op][0](x, weight, bias)


@pytest.mark.parametrize(("activation", "out_dim", "copies"), [
    ("elu", 16, 1), ("elu", 16, 2), ("elu", 2, 1), ("relu", 1, 1), ("relu", 7, 2), ("tanh", 16, 1)])
def test_mlp_is_torchs_layers(activation: str, out_dim: int, copies: int) -> None:
    """BatchedMLP through our operators gives the bits of torch's products (reference_layers)."""
    mlp = BatchedMLP(7, out_dim, [64, 64], activation, member_generators([1, 2, 3]), copies)
    x = torch.randn(3 * copies, 64, 7, generator=torch.Generator().manual_seed(4))
    params = list(mlp.parameters())
    ours = mlp(x)
    with reference_layers():
        theirs = mlp(x)
    assert torch.equal(ours, theirs)
    assert all(torch.equal(a, b) for a, b in zip(torch.autograd.grad(ours.pow(2).sum(), params),
                                                 torch.autograd.grad(theirs.pow(2).sum(), params)))


def test_reference_layers_are_torchs_ops() -> None:
    """Inside reference_layers the network is bmm + bias_elu and baddbmm, as torch's FLOP counter sees."""
    from torch.utils.flop_counter import FlopCounterMode

    mlp = BatchedMLP(7, 16, [64, 64], "elu", member_generators([1, 2]))
    x = torch.randn(2, 64, 7)
    with FlopCounterMode(display=False) as counter, reference_layers():
        mlp(x)
    assert counter.get_total_flops() == 2 * 2 * 64 * (7 * 64 + 64 * 64 + 64 * 16)


def test_unknown_dense_activation_is_named() -> None:
    with pytest.raises(ValueError, match="'tanh'"):
        dense_op("tanh")
