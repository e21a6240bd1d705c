"""cross_entropy_rows: F.cross_entropy(logits, target, reduction="none"), bit for bit."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from icil.nn import fused

pytestmark = pytest.mark.skipif(not fused.TORCH_KERNELS_AVX512, reason="torch's own op without AVX-512 kernels")


def op(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    fused.load()
    return torch.ops.icil.cross_entropy_rows(logits, target)


def both(x: torch.Tensor, target: torch.Tensor, upstream: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """[(loss, dlogits)] of ours and torch's, NaN replaced so that torch.equal compares them."""
    out = []
    for fn in (op, lambda a, b: F.cross_entropy(a, b, reduction="none")):
        leaf = x.clone().requires_grad_()
        loss = fn(leaf, target)
        (grad,) = torch.autograd.grad(loss, leaf, upstream)
        out.append((loss.nan_to_num(7.5), grad.nan_to_num(7.5)))
    return out


@pytest.mark.parametrize("classes", [2, 3, 4, 9, 15, 16, 20])
@pytest.mark.parametrize("rows", [1, 7, 64, 3200])
@pytest.mark.parametrize("scale", [0.1, 3.0, 30.0])
def test_same_bits_as_torch(classes: int, rows: int, scale: float) -> None:
    gen = torch.Generator().manual_seed(classes * 100 + rows)
    x = torch.randn(rows, classes, generator=gen) * scale
    target = torch.randint(0, classes, (rows,), generator=gen)
    (ours, ours_grad), (theirs, theirs_grad) = both(x, target, torch.randn(rows, generator=gen))
    assert torch.equal(ours, theirs)
    assert torch.equal(ours_grad, theirs_grad)


@pytest.mark.parametrize("target", [[0, 1, 0, 0, 1, 1, 0, 1], [0, -100, 1, 0, -100, 1, 0, 1]])
def test_special_values_and_ignore_index(target: list[int]) -> None:
    inf, nan = float("inf"), float("nan")
    x = torch.tensor([[0.0, 0.0], [-0.0, 0.0], [inf, 1.0], [-inf, 1.0], [nan, 1.0], [1e30, -1e30], [-100.0, -100.0],
                      [88.0, 89.0]])
    (ours, ours_grad), (theirs, theirs_grad) = both(x, torch.tensor(target), torch.randn(8))
    assert torch.equal(ours, theirs) and torch.equal(ours_grad, theirs_grad)


@pytest.mark.parametrize("upstream", ["expanded", "zero"])
def test_upstream_gradients(upstream: str) -> None:
    """The gradient of a mean arrives expanded."""
    x = torch.randn(64, 3, generator=torch.Generator().manual_seed(1))
    g = torch.tensor(0.25).expand(64) if upstream == "expanded" else torch.zeros(64)
    (_, ours), (_, theirs) = both(x, torch.randint(0, 3, (64,)), g)
    assert torch.equal(ours, theirs)


def test_second_derivatives_are_torchs_values() -> None:
    """create_graph differentiates torch's op (values equal up to rounding, since the two gradients are
    summed in another order: fused.cross_entropy's callers that take them, IRMv1, use torch's)."""
    x = torch.randn(64, 2, generator=torch.Generator().manual_seed(2))
    target = torch.randint(0, 2, (64,), generator=torch.Generator().manual_seed(3))
    results = []
    for fn in (op, lambda a, b: F.cross_entropy(a, b, reduction="none")):
        leaf, scale = x.clone().requires_grad_(), torch.tensor(1.0, requires_grad=True)
        risk = fn(leaf * scale, target).mean()
        (dscale,) = torch.autograd.grad(risk, scale, create_graph=True)
        results.append(torch.autograd.grad(risk + dscale**2, leaf)[0])
    torch.testing.assert_close(results[0], results[1], rtol=1e-5, atol=1e-7)


def test_bad_targets_are_named() -> None:
    with pytest.raises(IndexError, match="cross_entropy_rows: target 2 is out of bounds for 2 classes"):
        op(torch.randn(4, 2), torch.tensor([0, 1, 2, 0]))
    with pytest.raises(RuntimeError, match="cross_entropy_rows: logits \\[R, C\\] and target \\[R\\] expected"):
        op(torch.randn(4, 2), torch.tensor([0, 1]))
    with pytest.raises(RuntimeError, match="cross_entropy_rows: int64 targets expected"):
        op(torch.randn(4, 2), torch.tensor([0, 1, 1, 0], dtype=torch.int32))


def test_float64_is_torchs() -> None:
    x, target = torch.randn(8, 2, dtype=torch.float64), torch.randint(0, 2, (8,))
    assert torch.equal(op(x, target), F.cross_entropy(x, target, reduction="none"))
