"""Adam for member-batched parameters whose result does not depend on which members share it.

torch's fused CPU Adam runs a vectorised loop over each tensor and a scalar loop over its last
``numel % vector width`` elements, and the two round differently. For a bias ``[M, 1, 2]`` the
last member's entries land in the scalar tail for some M and in the vector body for others, so
splitting the members over processes (``runtime.workers``) changed results in the last bit.
:class:`MemberAdam` steps one flat buffer holding all its parameters, padded to a multiple of
:data:`PAD` elements: every element takes the vector path, whatever M is. The parameters become
views into that buffer, so a step moves no parameter data (only the gradients are gathered).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

PAD = 64
"""Flat buffers are padded to a multiple of this many floats (a multiple of any CPU vector loop's
stride: 2 x 16 floats for AVX-512)."""


OWNER = "_member_adam_owned"
"""Attribute set on a parameter once a :class:`MemberAdam` has made it a view of its buffer."""


class MemberAdam:
    """Adam (torch's fused kernel, default betas and eps) over ``params``, stepped on one flat
    padded buffer. Exactly M independent Adams, bit for bit whatever the members' grouping.

    Each parameter's data becomes a view into the buffer, unless an earlier MemberAdam already
    owns it (ICIL's released-code variant steps phi and pi with two optimisers): such a borrowed
    parameter is copied in before and out after each step. Every parameter must have a gradient
    at each ``step`` (Adam would skip a parameter without one; here that is an error, since no
    method relies on it)."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float):
        self.params = list(params)
        if not self.params:
            raise ValueError("MemberAdam needs at least one parameter")
        self.sizes = [p.numel() for p in self.params]
        total = sum(self.sizes)
        self.flat = nn.Parameter(torch.zeros(total + (-total) % PAD))
        self.flat_grad = torch.zeros_like(self.flat)  # the padding stays zero
        self.grad_values = self.flat_grad[:total]
        views = [v.view_as(p) for v, p in zip(self.flat.detach()[:total].split(self.sizes), self.params)]
        self.borrowed: list[tuple[nn.Parameter, torch.Tensor]] = []
        with torch.no_grad():
            for p, view in zip(self.params, views):
                view.copy_(p)
                if getattr(p, OWNER, False):
                    self.borrowed.append((p, view))
                else:
                    p.data = view
                    setattr(p, OWNER, True)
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
        for p, view in self.borrowed:
            view.copy_(p)
        torch.cat([g.reshape(-1) for g in grads], out=self.grad_values)
        self.flat.grad = self.flat_grad
        self.adam.step()
        for p, view in self.borrowed:
            p.copy_(view)
