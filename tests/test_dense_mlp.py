"""The whole-network operators mlp_elu / mlp_relu: the layer operators' composition, bit for bit.

mlp_<act>(x, w1, b1, w2, b2, w3, b3) = last(dense_<act>(dense_<act>(x, w1, b1), w2, b2), w3, b3), with
last = narrow_linear for at most NARROW_MAX outputs and dense_linear otherwise.
"""

from __future__ import annotations

import pytest
import torch

from icil.nn.batched import BatchedMLP, member_generators, reference_layers
from icil.nn.fused import NARROW_MAX, NETWORK_ACTIVATIONS, dense_op, network_op

SHAPES = [  # (members, rows, inputs, hidden, outputs): the paper's networks, then the fallbacks
    (3, 64, 7, 64, 2), (25, 64, 18, 64, 16), (50, 32, 7, 64, 1), (4, 128, 32, 64, 1), (3, 64, 64, 64, 7),
    (2, 64, 4, 48, 3), (2, 17, 5, 33, 4),
    (1, 64, 7, 64, 2),  # one member: narrow_linear runs torch's product, so the op is the composition
    (2, 64, 200, 64, 2), (2, 10, 7, 64, 2), (2, 129, 7, 64, 2), (2, 64, 7, 64, 200),
]


def layers(activation: str, x: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
    """The composition of the layer operators, as BatchedMLP called them one by one."""
    w1, b1, w2, b2, w3, b3 = params
    hidden = dense_op(activation)
    last = torch.ops.icil.narrow_linear if w3.shape[-1] <= NARROW_MAX else dense_op("linear")
    return last(hidden(hidden(x, w1, b1), w2, b2), w3, b3)


def network_inputs(members: int, rows: int, width: int, hidden: int, out: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    sizes = [width, hidden, hidden, out]
    tensors = [torch.randn(members, rows, width, generator=gen)]
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        tensors.append(torch.randn(members, fan_in, fan_out, generator=gen) / fan_in**0.5)
        tensors.append(torch.randn(members, 1, fan_out, generator=gen) * 0.1)
    return [t.requires_grad_() for t in tensors]


def both(activation: str, tensors: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    return network_op(activation)(*tensors), layers(activation, *tensors)


def same(a: tuple[torch.Tensor | None, ...], b: tuple[torch.Tensor | None, ...]) -> bool:
    return all((u is None and v is None) or (u is not None and v is not None and torch.equal(u, v)) for u, v in zip(a, b))


@pytest.mark.parametrize("activation", NETWORK_ACTIVATIONS)
@pytest.mark.parametrize("shape", SHAPES)
def test_same_bits_as_the_layer_operators(activation: str, shape: tuple[int, ...]) -> None:
    tensors = network_inputs(*shape)
    ours, theirs = both(activation, tensors)
    assert torch.equal(ours, theirs)
    upstream = torch.randn(ours.shape, generator=torch.Generator().manual_seed(1))
    assert same(torch.autograd.grad(ours, tensors, upstream), torch.autograd.grad(theirs, tensors, upstream))


@pytest.mark.parametrize("activation", NETWORK_ACTIVATIONS)
@pytest.mark.parametrize("out", [1, 2, 3, 4, 7, 16])
@pytest.mark.parametrize("upstream_kind", ["expanded", "slice of a wider gradient", "transposed"])
def test_non_contiguous_upstream_gradient(activation: str, out: int, upstream_kind: str) -> None:
    """The gradient of a sum arrives expanded, that of one half of a cat as a slice, that of a
    transpose transposed."""
    tensors = network_inputs(6, 64, 18, 64, out)
    gen = torch.Generator().manual_seed(3)
    if upstream_kind == "expanded":
        upstream = torch.randn(6, 1, out, generator=gen).expand(6, 64, out)
    elif upstream_kind == "transposed":
        upstream = torch.randn(6, out, 64, generator=gen).transpose(1, 2)
    else:
        upstream = torch.randn(6, 64, 2 * out, generator=gen)[..., :out]
    assert not upstream.is_contiguous() or out == 1
    ours, theirs = both(activation, tensors)
    assert same(torch.autograd.grad(ours, tensors, upstream), torch.autograd.grad(theirs, tensors, upstream))


@pytest.mark.parametrize("activation", NETWORK_ACTIVATIONS)
@pytest.mark.parametrize("wanted", [(0,), (1,), (2,), (4,), (5, 6), (3, 4), (0, 6), (1, 2, 3)])
def test_only_the_asked_gradients(activation: str, wanted: tuple[int, ...]) -> None:
    """autograd.grad for a subset (ICIL's routed losses, a frozen energy model) gives the same bits."""
    tensors = network_inputs(5, 64, 16, 64, 2)
    upstream = torch.randn(5, 64, 2, generator=torch.Generator().manual_seed(2))
    subset = [tensors[i] for i in wanted]
    ours, theirs = both(activation, tensors)
    assert same(torch.autograd.grad(ours, subset, upstream), torch.autograd.grad(theirs, subset, upstream))


@pytest.mark.parametrize("activation", NETWORK_ACTIVATIONS)
def test_input_without_gradient(activation: str) -> None:
    tensors = network_inputs(4, 64, 7, 64, 2)
    tensors[0] = tensors[0].detach()
    ours, theirs = both(activation, tensors)
    assert same(torch.autograd.grad(ours.sum(), tensors[1:]), torch.autograd.grad(theirs.sum(), tensors[1:]))


@pytest.mark.parametrize("activation", NETWORK_ACTIVATIONS)
def test_second_derivatives_same_bits(activation: str) -> None:
    """create_graph (ValueDICE's gradient penalty on its inputs): the composition's gradients and graph."""
    results = []
    for fn in (network_op(activation), lambda *t: layers(activation, *t)):
        tensors = network_inputs(4, 64, 9, 64, 1)
        (dx,) = torch.autograd.grad(fn(*tensors).sum(), tensors[0], create_graph=True)
        results.append((dx, *torch.autograd.grad((dx**2).sum(), tensors, allow_unused=True)))
    assert same(results[0], results[1])


@pytest.mark.parametrize("activation", NETWORK_ACTIVATIONS)
def test_a_member_does_not_depend_on_the_others(activation: str) -> None:
    tensors = network_inputs(4, 64, 7, 64, 2)
    changed = [t.detach().clone() for t in tensors]
    for t in changed:
        t[1:] = torch.randn_like(t[1:])
    changed = [t.requires_grad_() for t in changed]
    op = network_op(activation)
    out_a, out_b = op(*tensors), op(*changed)
    assert torch.equal(out_a[0], out_b[0])
    upstream = torch.randn(4, 64, 2, generator=torch.Generator().manual_seed(4))
    for a, b in zip(torch.autograd.grad(out_a, tensors, upstream), torch.autograd.grad(out_b, changed, upstream)):
        assert torch.equal(a[0], b[0])


def test_bad_shapes_and_dtypes_are_named() -> None:
    tensors = [t.detach() for t in network_inputs(2, 64, 7, 64, 2)]
    wrong = list(tensors)
    wrong[3] = torch.zeros(2, 32, 64)
    with pytest.raises(RuntimeError, match=r"mlp_elu: layer 2 expects weight \[M, 64, H\]"):
        network_op("elu")(*wrong)
    with pytest.raises(RuntimeError, match="mlp_relu: float32 tensors expected"):
        network_op("relu")(*[t.double() for t in tensors])


def test_network_op_only_for_elu_and_relu() -> None:
    assert network_op("tanh") is None


@pytest.mark.parametrize("activation", ["elu", "relu", "tanh"])
@pytest.mark.parametrize("hidden", [[64], [64, 64], [32, 48, 64]])
@pytest.mark.parametrize("copies", [1, 2])
def test_batched_mlp_is_torchs_network(activation: str, hidden: list[int], copies: int) -> None:
    """Through BatchedMLP (the whole-network op for two ELU / ReLU hidden layers, the layer ops
    otherwise) the outputs and gradients are those of torch's products (reference_layers)."""
    net = BatchedMLP(7, 2, hidden, activation, member_generators([3, 4, 5]), copies)
    assert (net.network_op is not None) == (len(hidden) == 2 and activation != "tanh")
    x = torch.randn(3 * copies, 64, 7, generator=torch.Generator().manual_seed(5))
    results = []
    for reference in (False, True):
        net.zero_grad()
        if reference:
            with reference_layers():
                out = net(x)
        else:
            out = net(x)
        (out * torch.arange(out.numel()).reshape(out.shape).sin()).sum().backward()
        results.append((out.detach(), *(p.grad.clone() for p in net.parameters())))
    assert same(results[0], results[1])
