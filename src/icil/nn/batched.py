"""Member-batched layers: every parameter has a leading member dimension ``[M, ...]``.

One forward pass evaluates M independent networks on M independent inputs with batched
matrix multiplies. Member m's output depends only on member m's parameters and inputs, so the
gradient of a sum of per-member losses with respect to member m's parameters is exactly member
m's own gradient.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from icil.nn.fused import bias_elu

ACTIVATIONS: dict[str, type[nn.Module]] = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}


def member_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """One CPU generator per member, seeded with that member's seed."""
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


class BatchedLinear(nn.Module):
    """M independent affine maps: ``y[m] = x[m] @ weight[m] + bias[m]``.

    weight: [M, in_features, out_features]; bias: [M, 1, out_features].
    Initialised like ``torch.nn.Linear`` (Kaiming-uniform weights, uniform bias), member m from
    its own generator, so a member's initial weights do not depend on the other members.
    """

    def __init__(self, in_features: int, out_features: int, generators: Sequence[torch.Generator]):
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        bound = 1.0 / math.sqrt(in_features)
        weights, biases = [], []
        for gen in generators:
            # nn.Linear's default: kaiming_uniform_(a=sqrt(5)) gives U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
            weights.append(torch.empty(in_features, out_features).uniform_(-bound, bound, generator=gen))
            biases.append(torch.empty(1, out_features).uniform_(-bound, bound, generator=gen))
        self.weight = nn.Parameter(torch.stack(weights))
        self.bias = nn.Parameter(torch.stack(biases))

    @property
    def n_members(self) -> int:
        return self.weight.shape[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [M, B, in_features] -> [M, B, out_features]."""
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """M independent MLPs ``in_dim -> hidden... -> out_dim`` with one activation between layers.

    forward: x [M, B, in_dim] -> [M, B, out_dim]. With ``"elu"`` each hidden layer is ``bmm`` then
    the fused bias + ELU operator (:mod:`icil.nn.fused`): the same function as ``baddbmm`` + ``nn.ELU``
    up to float rounding, in fewer memory passes.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int],
        activation: str,
        generators: Sequence[torch.Generator],
    ):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose from {sorted(ACTIVATIONS)}")
        sizes = [in_dim, *hidden, out_dim]
        layers: list[nn.Module] = []
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(BatchedLinear(fan_in, fan_out, generators))
            if i < len(sizes) - 2:
                layers.append(ACTIVATIONS[activation]())
        self.net = nn.Sequential(*layers)
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.fused_elu = activation == "elu"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.fused_elu:
            return self.net(x)
        *hidden, last = self.net[::2]
        for layer in hidden:
            x = bias_elu(torch.bmm(x, layer.weight), layer.bias)
        return last(x)

