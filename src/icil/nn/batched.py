"""Member-batched dense layers: every parameter has a leading member dimension ``[M, ...]``.

One forward pass evaluates M independent networks on M independent inputs with batched
matrix products. Member m's output depends only on member m's parameters and inputs, so the
gradient of a sum of per-member losses with respect to member m's parameters is exactly member
m's own gradient.

Why batched products and not ``torch.func.vmap`` or ``torch.compile``: ``vmap`` over a per-member
``functional_call`` lowers an MLP's layers to the same batched matrix products (``bmm``) with more
dispatch around them, and ``torch.compile`` spends tens of seconds compiling each method's step at
every stage start and still calls the same products for the matrices, for networks whose whole
step takes milliseconds. The products themselves are the cost on the CPU, so the one step beyond
torch's operators that pays is our member-by-member MLP (:mod:`icil.nn.accel`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from icil.nn import accel


def member_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """One CPU generator per member, seeded with that member's seed."""
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def uniform_members(shape: tuple[int, ...], bound: float, generators: Sequence[torch.Generator]) -> torch.Tensor:
    """U(-bound, bound) of ``shape`` for each member from its own generator: [M, *shape]."""
    return torch.stack([torch.empty(shape).uniform_(-bound, bound, generator=g) for g in generators])


class BatchedLinear(nn.Module):
    """M independent affine maps: ``y[m] = x[m] @ weight[m] + bias[m]``.

    weight: [M, in_features, out_features]; bias: [M, 1, out_features]. With ``copies`` = C > 1
    each member holds C maps (weight [M, C, in, out], bias [M, C, 1, out]) applied to
    x [M*C, B, in] (member-major), so that C same-shaped networks of a member run as one.
    Initialised like ``torch.nn.Linear`` (U(-1/sqrt(in), 1/sqrt(in)) weights and bias), member m
    from its own generator, so a member's initial weights do not depend on the other members.
    """

    def __init__(self, in_features: int, out_features: int, generators: Sequence[torch.Generator], copies: int = 1):
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.copies = copies
        shape = (copies,) if copies > 1 else ()
        bound = 1.0 / math.sqrt(in_features)
        weights, biases = [], []
        for gen in generators:  # weight then bias, member by member (nn.Linear's order)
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
    """M independent MLPs ``in_dim -> hidden... -> out_dim`` with one activation between layers and a
    linear last layer. forward: x [M*C, B, in_dim] -> [M*C, B, out_dim] (C = ``copies``).

    The whole network is one :func:`icil.nn.accel.member_mlp` call: our operator member by member
    where it applies (float32 on the CPU, ``runtime.operators``), torch's ``baddbmm`` and activation
    layer by layer otherwise."""

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int], activation: str,
                 generators: Sequence[torch.Generator], copies: int = 1):
        super().__init__()
        if activation not in accel.ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose from {sorted(accel.ACTIVATIONS)}")
        sizes = [in_dim, *hidden, out_dim]
        self.linears = nn.ModuleList(BatchedLinear(i, o, generators, copies) for i, o in zip(sizes[:-1], sizes[1:]))
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.activation = activation

    def forward(self, x: torch.Tensor, frozen: bool = False, twice_differentiable: bool = False) -> torch.Tensor:
        """``frozen``: the parameters as constants (no gradient reaches them; gradients still flow to x).
        ``twice_differentiable``: see :func:`icil.nn.accel.member_mlp`."""
        weights, biases = zip(*(layer.matrices() for layer in self.linears))
        if frozen:
            weights, biases = [w.detach() for w in weights], [b.detach() for b in biases]
        return accel.member_mlp(x, list(weights), list(biases), self.activation, twice_differentiable)
