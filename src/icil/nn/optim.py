"""Adam for member-batched parameters whose result does not depend on which members share it.

torch's fused CPU Adam runs a vectorised loop over each tensor and a scalar loop over its last
``numel % vector width`` elements, and the two round differently. For a bias ``[M, 1, 2]`` the
last member's entries land in the scalar tail for some M and in the vector body for others, so
splitting the members over processes (``runtime.workers``) changed results in the last bit.
:class:`MemberAdam` steps one flat copy of all its parameters, padded to a multiple of
:data:`PAD` elements: every element takes the vector path, whatever M is.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

PAD = 64
"""Flat buffers are padded to a multiple of this many floats (a multiple of any CPU vector loop's
stride: 2 x 16 floats for AVX-512)."""


class MemberAdam:
    """Adam (torch's fused kernel, default betas and eps) over ``params``, stepped on one flat
    padded buffer. Exactly M independent Adams, bit for bit whatever the members' grouping.

    Every parameter must have a gradient at each ``step`` (Adam would skip a parameter without
    one; here that is an error, since no method relies on it)."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float):
        self.params = list(params)
        if not self.params:
            raise ValueError("MemberAdam needs at least one parameter")
        self.sizes = [p.numel() for p in self.params]
        total = sum(self.sizes)
        self.pad = torch.zeros((-total) % PAD)
        self.flat = nn.Parameter(torch.zeros(total + self.pad.numel()))
        self.flat_grad = torch.zeros_like(self.flat)
        self.views = [v.view_as(p) for v, p in zip(self.flat.detach()[:total].split(self.sizes), self.params)]
        self.adam = torch.optim.Adam([self.flat], lr=lr, fused=True)

    @property
    def lr(self) -> float:
        return self.adam.param_groups[0]["lr"]

    def zero_grad(self) -> None:
        """Drop every gradient."""
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        grads = [p.grad for p in self.params]
        if any(g is None for g in grads):
            name = next(i for i, g in enumerate(grads) if g is None)
            raise RuntimeError(f"MemberAdam: parameter {name} (shape {tuple(self.params[name].shape)}) has no gradient")
        torch.cat([p.detach().reshape(-1) for p in self.params] + [self.pad], out=self.flat.data)
        torch.cat([g.reshape(-1) for g in grads] + [self.pad], out=self.flat_grad)
        self.flat.grad = self.flat_grad
        self.adam.step()
        torch._foreach_copy_([p.data for p in self.params], self.views)
