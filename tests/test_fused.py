"""The fused bias + ELU operator and the member-batched MLP built on it."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from icil.nn.batched import BatchedMLP, member_generators
from icil.nn.fused import bias_elu


def inputs(members: int = 3, rows: int = 5, width: int = 64, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    z = (torch.randn(members, rows, width, generator=gen) * 4).requires_grad_()
    bias = torch.randn(members, 1, width, generator=gen).requires_grad_()
    return z, bias


def test_forward_matches_torch_elu() -> None:
    z, bias = inputs()
    torch.testing.assert_close(bias_elu(z, bias), F.elu(z + bias), rtol=1e-6, atol=1e-7)


def test_exp_is_accurate_over_the_whole_negative_range() -> None:
    z = torch.linspace(-100.0, 0.0, 1_000_001).reshape(1, 1, -1)
    ours = bias_elu(z, torch.zeros(1, 1, z.shape[-1])).double()
    assert float((ours - torch.expm1(z.double())).abs().max()) < 1e-7


def test_gradients_match_torch_elu() -> None:
    z, bias = inputs()
    upstream = torch.randn(z.shape, generator=torch.Generator().manual_seed(1))
    ours = torch.autograd.grad(bias_elu(z, bias), (z, bias), upstream)
    reference = torch.autograd.grad(F.elu(z + bias), (z, bias), upstream)
    for a, b in zip(ours, reference):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_second_derivatives_match_torch_elu() -> None:
    """With create_graph the backward is differentiable (ValueDICE's gradient penalty needs it)."""
    z, bias = inputs()

    def hessian_diagonal(fn) -> torch.Tensor:
        (first,) = torch.autograd.grad(fn(z, bias).sum(), z, create_graph=True)
        (second,) = torch.autograd.grad(first.sum(), z)
        return second

    torch.testing.assert_close(hessian_diagonal(bias_elu), hessian_diagonal(lambda z, b: F.elu(z + b)),
                               rtol=1e-5, atol=1e-6)


def test_special_values() -> None:
    z = torch.tensor([[[float("nan"), float("inf"), -float("inf"), 0.0, 3.0, -200.0]]])
    y = bias_elu(z, torch.zeros(1, 1, 6))
    assert torch.isnan(y[0, 0, 0])
    assert torch.equal(y[0, 0, 1:], torch.tensor([float("inf"), -1.0, 0.0, 3.0, -1.0]))


def test_a_member_does_not_depend_on_the_others() -> None:
    z, bias = inputs(members=4)
    alone = bias_elu(z[2:3].detach(), bias[2:3].detach())
    assert torch.equal(bias_elu(z, bias)[2:3], alone)


@pytest.mark.parametrize(("z_shape", "bias_shape", "dtype", "message"), [
    ((2, 3, 4), (2, 1, 5), torch.float32, "bias \\[M, 1, H\\]"),
    ((2, 3, 4), (1, 1, 4), torch.float32, "bias \\[M, 1, H\\]"),
    ((6, 4), (6, 4), torch.float32, "z \\[M, N, H\\]"),
    ((2, 3, 4), (2, 1, 4), torch.float64, "float32"),
])
def test_bad_inputs_are_named(z_shape, bias_shape, dtype, message) -> None:
    with pytest.raises(RuntimeError, match=message):
        bias_elu(torch.zeros(z_shape, dtype=dtype), torch.zeros(bias_shape, dtype=dtype))


def reference_forward(net: BatchedMLP, x: torch.Tensor) -> torch.Tensor:
    """The MLP with torch's own layers: baddbmm and nn.ELU."""
    for module in net.net:
        if isinstance(module, nn.ELU):
            x = F.elu(x)
        else:
            weight, bias = module.matrices()
            x = torch.baddbmm(bias, x, weight)
    return x


@pytest.mark.parametrize("copies", [1, 3])
def test_batched_mlp_is_the_elu_network(copies: int) -> None:
    net = BatchedMLP(7, 2, [64, 64], "elu", member_generators([1, 2]), copies)
    x = torch.randn(2 * copies, 9, 7, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(net(x), reference_forward(net, x), rtol=1e-5, atol=1e-6)


def test_copies_are_independent_networks() -> None:
    """Copy c of member m is the network whose parameters are the [m, c] slices."""
    net = BatchedMLP(5, 3, [16], "elu", member_generators([3, 4]), copies=2)
    x = torch.randn(4, 6, 5, generator=torch.Generator().manual_seed(3))
    single = BatchedMLP(5, 3, [16], "elu", member_generators([0]))
    with torch.no_grad():
        for ours, theirs in zip(net.parameters(), single.parameters()):
            theirs.copy_(ours[1, 0:1].reshape(theirs.shape))
    assert torch.equal(net(x)[2:3], single(x[2:3]))  # member 1, copy 0 is row block 1 * 2 + 0
