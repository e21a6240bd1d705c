"""The fused hidden layer: bmm + bias_elu, bit for bit, forward and backward."""

from __future__ import annotations

import itertools

import pytest
import torch

from icil.nn.batched import BatchedMLP, member_generators
from icil.nn.fused import bias_elu, dense_elu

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


@pytest.mark.parametrize("shape", SHAPES)
def test_same_bits_as_bmm_and_bias_elu(shape: tuple[int, int, int, int]) -> None:
    x, weight, bias = inputs(*shape)
    upstream = torch.randn(shape[0], shape[1], shape[3], generator=torch.Generator().manual_seed(1))
    ours, theirs = dense_elu(x, weight, bias), reference(x, weight, bias)
    assert torch.equal(ours, theirs)
    for a, b in zip(torch.autograd.grad(ours, (x, weight, bias), upstream),
                    torch.autograd.grad(theirs, (x, weight, bias), upstream)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("wanted", [w for n in (1, 2) for w in itertools.combinations(range(3), n)])
def test_only_the_asked_gradients(wanted: tuple[int, ...]) -> None:
    """autograd.grad for a subset (ICIL's two passes) gives the same bits as the full backward."""
    tensors = inputs(3, 64, 18, 64)
    upstream = torch.randn(3, 64, 64, generator=torch.Generator().manual_seed(2))
    subset = [tensors[i] for i in wanted]
    ours = torch.autograd.grad(dense_elu(*tensors), subset, upstream)
    theirs = torch.autograd.grad(reference(*tensors), subset, upstream)
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))


def test_input_without_gradient_and_expanded_upstream() -> None:
    """A first layer's input needs no gradient; the gradient of a sum arrives expanded."""
    x, weight, bias = inputs(3, 64, 7, 64)
    x = x.detach()
    ours = torch.autograd.grad(dense_elu(x, weight, bias).sum(), (weight, bias))
    theirs = torch.autograd.grad(reference(x, weight, bias).sum(), (weight, bias))
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))


def test_second_derivatives_same_bits() -> None:
    """With create_graph (ValueDICE's gradient penalty) the backward is bmm's and bias_elu's formulas."""
    x, weight, bias = inputs(3, 64, 16, 64)

    def penalty_grads(fn) -> tuple[torch.Tensor, ...]:
        (dx,) = torch.autograd.grad(fn(x, weight, bias).pow(2).sum(), x, create_graph=True)
        return torch.autograd.grad(dx.pow(2).sum(), (weight, bias, x))

    assert all(torch.equal(a, b) for a, b in zip(penalty_grads(dense_elu), penalty_grads(reference)))


def test_a_member_does_not_depend_on_the_others() -> None:
    x, weight, bias = inputs(5, 64, 16, 64)
    upstream = torch.randn(5, 64, 64, generator=torch.Generator().manual_seed(3))
    grads = torch.autograd.grad(dense_elu(x, weight, bias), (x, weight, bias), upstream)
    alone = torch.autograd.grad(dense_elu(x[2:3], weight[2:3], bias[2:3]), (x, weight, bias), upstream[2:3])
    assert all(torch.equal(a[2], b[2]) for a, b in zip(grads, alone))


@pytest.mark.parametrize("shapes", [
    ((2, 3, 4), (2, 5, 6), (2, 1, 6)), ((2, 3, 4), (2, 4, 6), (2, 2, 6)), ((2, 3, 4), (3, 4, 6), (3, 1, 6)),
])
def test_bad_shapes_are_named(shapes) -> None:
    expected = r"icil::dense_elu: x \[M, N, K\], weight \[M, K, H\] and bias \[M, 1, H\] expected, got "
    with pytest.raises(RuntimeError, match=expected + r"\[" + ", ".join(map(str, shapes[0]))):
        dense_elu(*(torch.zeros(s) for s in shapes))


def test_float64_is_refused() -> None:
    x, weight, bias = (t.detach().double() for t in inputs(2, 16, 4, 8))
    with pytest.raises(RuntimeError, match="icil::dense_elu: float32"):
        dense_elu(x, weight, bias)


@pytest.mark.parametrize("copies", [1, 2])
def test_mlp_hidden_layers_are_bmm_and_bias_elu(copies: int) -> None:
    """BatchedMLP's hidden layers go through dense_elu and give the per-op network's bits."""
    mlp = BatchedMLP(7, 16, [64, 64], "elu", member_generators([1, 2, 3]), copies)
    x = torch.randn(3 * copies, 64, 7, generator=torch.Generator().manual_seed(4))
    ours = mlp(x)
    h = x
    for layer in mlp.linears[:-1]:
        h = reference(h, *layer.matrices())
    weight, bias = mlp.linears[-1].matrices()
    theirs = torch.baddbmm(bias, h, weight)
    assert torch.equal(ours, theirs)
    params = list(mlp.parameters())
    assert all(torch.equal(a, b) for a, b in zip(torch.autograd.grad(ours.pow(2).sum(), params),
                                                 torch.autograd.grad(theirs.pow(2).sum(), params)))
