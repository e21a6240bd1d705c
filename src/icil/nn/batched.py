"""Member-batched layers: every parameter has a leading member dimension ``[M, ...]``.

One forward pass evaluates M independent networks on M independent inputs with batched
matrix multiplies. Member m's output depends only on member m's parameters and inputs, so the
gradient of a sum of per-member losses with respect to member m's parameters is exactly member
m's own gradient.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence

import torch
from torch import nn

from icil.nn import fused

ACTIVATIONS: dict[str, type[nn.Module]] = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}

_reference = False


@contextlib.contextmanager
def reference_layers() -> Iterator[None]:
    """Inside: every :class:`BatchedMLP` runs torch's matrix products (``bmm`` + ``bias_elu``,
    ``baddbmm``) instead of our layer operators, which give the same numbers, bit for bit. torch's
    FLOP counter sees only torch's products (the benchmark counts with it); tests compare with it."""
    global _reference
    before, _reference = _reference, True
    try:
        yield
    finally:
        _reference = before


def member_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """One CPU generator per member, seeded with that member's seed."""
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


class BatchedLinear(nn.Module):
    """M independent affine maps: ``y[m] = x[m] @ weight[m] + bias[m]``.

    weight: [M, in_features, out_features]; bias: [M, 1, out_features]. With ``copies`` = C > 1
    each member holds C maps (weight [M, C, in, out], bias [M, C, 1, out]) applied to
    x [M*C, B, in] (member-major), so that C same-shaped networks of a member run as one.
    Initialised like ``torch.nn.Linear`` (Kaiming-uniform weights, uniform bias), member m from
    its own generator, so a member's initial weights do not depend on the other members.
    """

    def __init__(self, in_features: int, out_features: int, generators: Sequence[torch.Generator], copies: int = 1):
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.copies = copies
        shape = (copies,) if copies > 1 else ()
        bound = 1.0 / math.sqrt(in_features)
        weights, biases = [], []
        for gen in generators:
            # nn.Linear's default: kaiming_uniform_(a=sqrt(5)) gives U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
            weights.append(torch.empty(*shape, in_features, out_features).uniform_(-bound, bound, generator=gen))
            biases.append(torch.empty(*shape, 1, out_features).uniform_(-bound, bound, generator=gen))
        self.weight = nn.Parameter(torch.stack(weights))
        self.bias = nn.Parameter(torch.stack(biases))

    @property
    def n_members(self) -> int:
        return self.weight.shape[0]

    def matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(weight [M*C, in, out], bias [M*C, 1, out]): views, one map per row block of the input."""
        if self.copies == 1:
            return self.weight, self.bias
        return (self.weight.reshape(-1, self.in_features, self.out_features),
                self.bias.reshape(-1, 1, self.out_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [M*C, B, in_features] -> [M*C, B, out_features]."""
        weight, bias = self.matrices()
        return torch.baddbmm(bias, x, weight)


class BatchedMLP(nn.Module):
    """M independent MLPs ``in_dim -> hidden... -> out_dim`` with one activation between layers.

    forward: x [M*C, B, in_dim] -> [M*C, B, out_dim] (C = ``copies``, see :class:`BatchedLinear`).
    Our operators (:mod:`icil.nn.fused`) run the layers with the results of torch's ``baddbmm`` and
    ``nn.ELU`` / ``nn.ReLU`` (up to float rounding in the ELU, bit for bit otherwise), faster: a
    hidden layer is ``dense_elu`` or ``dense_relu`` (matrix product, bias and activation in one op;
    tanh stays torch's), a last layer of at most ``fused.NARROW_MAX`` outputs is ``narrow_linear``,
    and a wider one ``dense_linear``; a network of two ELU or ReLU hidden layers (the paper's) is one
    ``mlp_elu`` / ``mlp_relu``, those layers' composition computed member by member.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int],
        activation: str,
        generators: Sequence[torch.Generator],
        copies: int = 1,
    ):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose from {sorted(ACTIVATIONS)}")
        sizes = [in_dim, *hidden, out_dim]
        layers: list[nn.Module] = []
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(BatchedLinear(fan_in, fan_out, generators, copies))
            if i < len(sizes) - 2:
                layers.append(ACTIVATIONS[activation]())
        self.net = nn.Sequential(*layers)
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.activation = activation
        self.linears: list[BatchedLinear] = layers[::2]  # registered through self.net
        self.activations: list[nn.Module] = layers[1::2]
        fused.load()
        self.hidden_op = fused.dense_op(activation) if activation in fused.DENSE_ACTIVATIONS else None
        self.last_op = torch.ops.icil.narrow_linear if out_dim <= fused.NARROW_MAX else fused.dense_op("linear")
        self.network_op = fused.network_op(activation) if len(hidden) == 2 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.network_op is not None and not _reference:
            return self.network_op(x, *(t for layer in self.linears for t in layer.matrices()))
        *hidden, last = self.linears
        for layer, activation in zip(hidden, self.activations):
            if self.hidden_op is not None and not _reference:
                x = self.hidden_op(x, *layer.matrices())
            elif self.activation == "elu":  # torch's bmm + our bias_elu, the numbers of dense_elu
                weight, bias = layer.matrices()
                x = fused.bias_elu(torch.bmm(x, weight), bias)
            else:
                x = activation(layer(x))
        if _reference:
            return last(x)
        return self.last_op(x, *last.matrices())
