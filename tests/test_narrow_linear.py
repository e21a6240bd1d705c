"""The narrow last-layer operator: torch's baddbmm, bit for bit, forward and backward."""

from __future__ import annotations

import pytest
import torch

from icil.nn.batched import BatchedMLP, member_generators, reference_layers
from icil.nn.fused import NARROW_MAX, narrow_linear

SHAPES = [  # (members, rows, width, outputs)
    (3, 64, 64, 2), (5, 64, 64, 3), (4, 64, 64, 4), (2, 128, 64, 1), (3, 32, 64, 2), (2, 64, 37, 3),
    (2, 100, 120, 3), (2, 128, 128, 2), (3, 20, 16, 1), (3, 10, 64, 2), (4, 300, 64, 3),
    (2, 129, 64, 2), (2, 64, 130, 2), (1, 3200, 64, 2), (2, 500, 64, 4),  # longer sums: torch's products
    (1, 64, 64, 1), (1, 64, 64, 2), (2, 1, 64, 2), (2, 5, 3, 1),  # one member, tiny: torch's own paths
]


def inputs(members: int, rows: int, width: int, outputs: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(members, rows, width, generator=gen).requires_grad_(),
            torch.randn(members, width, outputs, generator=gen).requires_grad_(),
            torch.randn(members, 1, outputs, generator=gen).requires_grad_()]


@pytest.mark.parametrize("shape", SHAPES)
def test_same_bits_as_baddbmm(shape: tuple[int, int, int, int]) -> None:
    x, weight, bias = inputs(*shape)
    upstream = torch.randn(shape[0], shape[1], shape[3], generator=torch.Generator().manual_seed(1))
    ours, reference = narrow_linear(x, weight, bias), torch.baddbmm(bias, x, weight)
    assert torch.equal(ours, reference)
    for a, b in zip(torch.autograd.grad(ours, (x, weight, bias), upstream),
                    torch.autograd.grad(reference, (x, weight, bias), upstream)):
        assert torch.equal(a, b)


def test_input_without_gradient_and_expanded_upstream() -> None:
    """A first layer's input needs no gradient; the gradient of a sum arrives expanded."""
    x, weight, bias = inputs(3, 64, 64, 1)
    x = x.detach()
    ours = torch.autograd.grad(narrow_linear(x, weight, bias).sum(), (weight, bias))
    reference = torch.autograd.grad(torch.baddbmm(bias, x, weight).sum(), (weight, bias))
    assert all(torch.equal(a, b) for a, b in zip(ours, reference))


def test_second_derivatives_same_bits_as_baddbmm() -> None:
    """With create_graph (ValueDICE's gradient penalty, IRMv1) the backward is baddbmm's own."""
    x, weight, bias = inputs(3, 64, 64, 1)

    def penalty_grads(fn) -> tuple[torch.Tensor, ...]:
        (dx,) = torch.autograd.grad(torch.tanh(fn(bias, x, weight)).sum(), x, create_graph=True)
        return torch.autograd.grad(dx.pow(2).sum(), (weight, bias, x))

    ours = penalty_grads(lambda b, x, w: narrow_linear(x, w, b))
    reference = penalty_grads(torch.baddbmm)
    assert all(torch.equal(a, b) for a, b in zip(ours, reference))


@pytest.mark.parametrize(("shapes", "message"), [
    (((2, 3, 4), (2, 4, NARROW_MAX + 1), (2, 1, NARROW_MAX + 1)), "O <= 4"),
    (((2, 3, 4), (2, 5, 2), (2, 1, 2)), "weight \\[M, K"),
    (((2, 3, 4), (2, 4, 2), (1, 1, 2)), "bias \\[M, 1, O\\]"),
])
def test_bad_shapes_are_named(shapes, message) -> None:
    with pytest.raises(RuntimeError, match=message):
        narrow_linear(*(torch.zeros(s) for s in shapes))


@pytest.mark.parametrize("activation", ["elu", "relu", "tanh"])
@pytest.mark.parametrize("members", [1, 3])
def test_mlp_last_layer_is_baddbmm(activation: str, members: int) -> None:
    """BatchedMLP's narrow last layer gives what torch's layers (baddbmm) give, bit for bit."""
    net = BatchedMLP(7, 2, [64, 64], activation, member_generators(range(1, members + 1)))
    assert net.last_op is torch.ops.icil.narrow_linear
    x = torch.randn(members, 64, 7, generator=torch.Generator().manual_seed(2))

    def run() -> list[torch.Tensor]:
        out = net(x)
        return [out, *torch.autograd.grad(out.pow(2).sum(), list(net.parameters()))]

    ours = run()
    with reference_layers():
        reference = run()
    assert all(torch.equal(a, b) for a, b in zip(ours, reference))
