"""Adam for member-batched parameters whose result does not depend on which members share it.

torch's fused CPU Adam runs a vectorised loop over each tensor and a scalar loop over its last
``numel % vector width`` elements, and the two round differently. For a bias ``[M, 1, 2]`` the
last member's entries land in the scalar tail for some M and in the vector body for others, so
splitting the members over processes (``runtime.workers``) changed results in the last bit.
:class:`MemberAdam` therefore passes a parameter to the fused kernel as it is only when each
member's part holds a multiple of :data:`PAD` elements (then the tensor has no tail for any M:
the weights and the wide biases); the others (narrow biases such as ``[M, 1, 2]``) become views
into one flat buffer padded to a multiple of :data:`PAD`, stepped as one more tensor.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

PAD = 64
"""Tensors the fused kernel sees hold a multiple of this many floats (a multiple of any CPU vector
loop's stride: 2 x 16 floats for AVX-512)."""

OWNER = "_member_adam_packed"
"""Attribute set on a parameter once a :class:`MemberAdam` has made it a view of its flat buffer."""


def fills_whole_pads(p: torch.Tensor) -> bool:
    """True if every member's part of ``p`` [M, ...] holds a multiple of :data:`PAD` elements."""
    return p[0].numel() % PAD == 0


class MemberAdam:
    """Adam (torch's fused kernel, default betas and eps) over ``params``: exactly M independent
    Adams, bit for bit whatever the members' grouping.

    A packed parameter already packed by an earlier MemberAdam (ICIL's released-code variant
    steps phi and pi with two optimisers) is borrowed: copied into this buffer before each step
    and back after. Every parameter must have a gradient at each ``step`` (Adam would skip a
    parameter without one; here that is an error, since no method relies on it)."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float):
        self.params = list(params)
        if not self.params:
            raise ValueError("MemberAdam needs at least one parameter")
        self.direct = [p for p in self.params if fills_whole_pads(p)]
        self.packed = [p for p in self.params if not fills_whole_pads(p)]
        sizes = [p.numel() for p in self.packed]
        total = sum(sizes)
        self.flat = nn.Parameter(torch.zeros(total + (-total) % PAD))
        self.flat.grad = torch.zeros_like(self.flat)  # the padding stays zero; Adam only reads it
        self.packed_grad = self.flat.grad[:total]
        views = [v.view_as(p) for v, p in zip(self.flat.detach()[:total].split(sizes), self.packed)]
        self.borrowed: list[tuple[nn.Parameter, torch.Tensor]] = []
        with torch.no_grad():
            for p, view in zip(self.packed, views):
                view.copy_(p)
                if getattr(p, OWNER, False):
                    self.borrowed.append((p, view))
                else:
                    p.data = view
                    setattr(p, OWNER, True)
        self.adam = torch.optim.Adam(self.direct + ([self.flat] if self.packed else []), lr=lr, fused=True)

    @property
    def lr(self) -> float:
        return self.adam.param_groups[0]["lr"]

    def zero_grad(self) -> None:
        """Drop every gradient."""
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        missing = [i for i, p in enumerate(self.params) if p.grad is None]
        if missing:
            p = self.params[missing[0]]
            raise RuntimeError(f"MemberAdam: parameter {missing[0]} (shape {tuple(p.shape)}) has no gradient")
        for p in self.direct:
            if not p.grad.is_contiguous():  # torch.autograd.grad may return a transposed layout, which
                p.grad = p.grad.contiguous()  # the fused kernel would read in memory order
        if self.packed:
            for p, view in self.borrowed:
                view.copy_(p)
            torch.cat([p.grad.reshape(-1) for p in self.packed], out=self.packed_grad)
        self.adam.step()
        for p, view in self.borrowed:
            p.copy_(view)


def adam(params: Iterable[nn.Parameter], lr: float) -> MemberAdam:
    """Adam over member-batched parameters: elementwise, so exactly M independent Adams, and
    bit-identical whichever members share the batch."""
    return MemberAdam(params, lr)
