"""MemberAdam: Adam's numbers, and the same bits for a member whatever the batch's size."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from icil.nn.optim import MemberAdam


def params(n_members: int, seed: int = 0) -> list[nn.Parameter]:
    """A weight [M, 7, 64] and an output bias [M, 1, 2] (whose numel is no multiple of a vector)."""
    gen = torch.Generator().manual_seed(seed)
    return [nn.Parameter(torch.randn(50, 7, 64, generator=gen)[:n_members].clone()),
            nn.Parameter(torch.randn(50, 1, 2, generator=gen)[:n_members].clone())]


def grads(step: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(100 + step)
    return [torch.randn(50, 7, 64, generator=gen), torch.randn(50, 1, 2, generator=gen) * 1e-3]


def run(n_members: int, steps: int = 5, optimiser=MemberAdam) -> list[torch.Tensor]:
    ps = params(n_members)
    opt = optimiser(ps, lr=1e-2)
    for step in range(steps):
        opt.zero_grad()
        for p, g in zip(ps, grads(step)):
            p.grad = g[:n_members].clone()
        opt.step()
    return [p.detach() for p in ps]


def test_member_adam_is_adam() -> None:
    for ours, reference in zip(run(50), run(50, optimiser=lambda ps, lr: torch.optim.Adam(ps, lr=lr, foreach=False))):
        torch.testing.assert_close(ours, reference, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("n_members", [2, 7, 25, 49])
def test_a_member_gets_the_same_bits_whatever_the_number_of_members(n_members: int) -> None:
    for full, part in zip(run(50), run(n_members)):
        assert torch.equal(full[:n_members], part)


def test_a_parameter_without_gradient_is_an_error() -> None:
    ps = params(3)
    opt = MemberAdam(ps, lr=1e-3)
    ps[0].grad = torch.zeros_like(ps[0])
    with pytest.raises(RuntimeError, match=r"parameter 1 \(shape \(3, 1, 2\)\) has no gradient"):
        opt.step()


def test_parameters_changed_elsewhere_are_picked_up() -> None:
    """Two optimisers may share a parameter (ICIL's released-code variant steps phi twice)."""
    ps = params(2)
    first, second = MemberAdam(ps, lr=1e-2), MemberAdam(ps[:1], lr=1e-2)
    for opt in (first, second):
        ps[0].grad, ps[1].grad = torch.ones_like(ps[0]), torch.ones_like(ps[1])
        before = ps[0].detach().clone()
        opt.step()
        torch.testing.assert_close(ps[0].detach(), before - 1e-2, rtol=0, atol=1e-6)  # Adam's first step is lr


def test_a_gradient_in_another_layout_gives_the_same_step() -> None:
    """torch.autograd.grad may hand back a transposed gradient; the fused kernel must not read it
    in memory order."""
    results = []
    for transposed in (False, True):
        ps = params(3)
        opt = MemberAdam(ps, lr=1e-2)
        for p, g in zip(ps, grads(0)):
            g = g[:3].clone()
            p.grad = g.transpose(1, 2).contiguous().transpose(1, 2) if transposed else g
        assert not transposed or not ps[0].grad.is_contiguous()
        opt.step()
        results.append([p.detach().clone() for p in ps])
    for a, b in zip(*results):
        assert torch.equal(a, b)
