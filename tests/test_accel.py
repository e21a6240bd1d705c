"""Our member-MLP operator against torch's operators (within a tolerance), and its fallback."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pytest
import torch

from icil.nn import accel
from icil.nn.batched import BatchedMLP, member_generators

TOLERANCE = 1e-5
"""Relative to the largest magnitude: float32 sums of up to 64 terms in another order."""


@pytest.fixture()
def ours():
    """Our operators for this test (skipped where they cannot run); the earlier choice afterwards."""
    before = os.environ.get(accel.ENV_VAR)
    accel.reset()
    try:
        accel.configure("ours")
    except accel.OperatorsUnavailable as err:
        pytest.skip(str(err))
    yield
    accel.reset()
    if before is not None:
        os.environ[accel.ENV_VAR] = before


def close(a: torch.Tensor, b: torch.Tensor) -> bool:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max()) <= TOLERANCE * max(1.0, float(b.abs().max()))


def members(sizes: list[int], g: int, rows: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(g, rows, sizes[0], generator=gen, requires_grad=True)
    weights = [(torch.randn(g, i, o, generator=gen) / i**0.5).requires_grad_() for i, o in zip(sizes, sizes[1:])]
    biases = [(0.1 * torch.randn(g, 1, o, generator=gen)).requires_grad_() for o in sizes[1:]]
    return x, weights, biases


@pytest.mark.parametrize("activation", sorted(accel.ACTIVATIONS))
@pytest.mark.parametrize("sizes", [[7, 64, 64, 2], [5, 64, 64, 64, 3], [32, 16], [9, 33, 70, 17], [2, 64, 1]])
@pytest.mark.parametrize("rows", [1, 7, 64, 130])
def test_forward_and_gradients_agree_with_torch(ours, activation: str, sizes: list[int], rows: int) -> None:
    x, weights, biases = members(sizes, 3, rows)
    params = [x, *weights, *biases]
    out = accel.member_mlp(x, weights, biases, activation)
    ref = accel.reference_mlp(x, weights, biases, activation)
    assert out.grad_fn is not None and type(out.grad_fn).__name__.startswith("_MemberMLP")
    grad = torch.randn_like(ref)
    assert close(out, ref)
    for a, b in zip(torch.autograd.grad(out, params, grad), torch.autograd.grad(ref, params, grad)):
        assert close(a, b)


def test_no_input_gradient_unless_asked(ours) -> None:
    x, weights, biases = members([7, 64, 2], 2, 10)
    x = x.detach()
    out = accel.member_mlp(x, weights, biases, "elu")
    grads = torch.autograd.grad(out.sum(), weights)
    assert all(g.shape == w.shape for g, w in zip(grads, weights))


def test_second_derivatives_agree_with_torch(ours) -> None:
    """A gradient that is differentiated again (ValueDICE's penalty) goes through torch's composition."""
    x, weights, biases = members([6, 64, 64, 1], 2, 16)

    def penalty(fn):
        (gx,) = torch.autograd.grad(fn(x, weights, biases, "relu").sum(), x, create_graph=True)
        return torch.autograd.grad(gx.pow(2).sum(), weights)

    for a, b in zip(penalty(accel.member_mlp), penalty(accel.reference_mlp)):
        assert close(a, b)


def test_a_member_does_not_depend_on_the_others(ours) -> None:
    """Bit for bit: members 1 and 3 computed among five equal the same members computed alone."""
    x, weights, biases = members([7, 64, 64, 2], 5, 40)
    full = accel.member_mlp(x, weights, biases, "elu")
    full_grads = torch.autograd.grad(full.pow(2).sum(), weights)
    for m in (1, 3):
        xs, ws, bs = x[m:m + 1], [w[m:m + 1] for w in weights], [b[m:m + 1] for b in biases]
        alone = accel.member_mlp(xs, ws, bs, "elu")
        assert torch.equal(alone[0], full[m])
        for g_alone, g_full in zip(torch.autograd.grad(alone.pow(2).sum(), ws), full_grads):
            assert torch.equal(g_alone[0], g_full[m])


def test_batched_mlp_runs_our_operator_on_the_cpu(ours) -> None:
    net = BatchedMLP(7, 2, [64, 64], "elu", member_generators([1, 2]))
    out = net(torch.randn(2, 8, 7))
    assert type(out.grad_fn).__name__.startswith("_MemberMLP")
    with accel.torch_operators():
        assert not type(net(torch.randn(2, 8, 7)).grad_fn).__name__.startswith("_MemberMLP")


def test_a_first_use_under_inference_mode_keeps_our_operators(ours) -> None:
    """An evaluation worker's first network call runs under inference_mode: the self-check still runs."""
    accel.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with torch.inference_mode():
            assert accel.configure("auto") == "ours"


def test_torch_mode_never_builds() -> None:
    accel.reset()
    try:
        assert accel.configure("torch") == "torch"
        assert not accel.applies(torch.zeros(1, 1, 1), "elu")
        assert os.environ[accel.ENV_VAR] == "torch"
    finally:
        accel.reset()


def test_a_failed_build_falls_back_with_one_warning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    cartpole_demos: Path) -> None:
    """The operators' source does not compile: auto warns once and training runs on torch's operators;
    ours refuses, naming the key."""
    from helpers import TEST_MEMBERS
    from helpers import bc_job

    from icil.training import train_members

    broken = tmp_path / "member_mlp.cpp"
    broken.write_text("#include <torch/extension.h>\nthis does not compile;\n")
    monkeypatch.setattr(accel, "SOURCE", broken)
    accel.reset()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert accel.configure("auto") == "torch"
            result = train_members(bc_job(cartpole_demos, TEST_MEMBERS[:2], iterations=5, log_every=5))
        ours_warnings = [w for w in caught if "CPU operators are off" in str(w.message)]
        assert len(ours_warnings) == 1, [str(w.message) for w in caught]
        assert result.history["loss"].shape[0] == 1 and not result.failed.any()
        accel.reset()
        with pytest.raises(accel.OperatorsUnavailable, match="runtime.operators"):
            accel.configure("ours")
    finally:
        accel.reset()


def test_no_compiler_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CXX", "no-such-compiler-icil")
    accel.reset()
    try:
        with pytest.warns(UserWarning, match="no C\\+\\+ compiler"):
            assert accel.configure("auto") == "torch"
    finally:
        accel.reset()


@pytest.mark.parametrize("name", ["bc", "bc_irm", "rcal", "edm", "valuedice", "valuedice_irm", "icil"])
def test_one_training_step_agrees_across_operators(ours, name: str) -> None:
    """The same members, the same batch: a step with our operators and one with torch's agree to float
    rounding, in the loss and in every gradient (compared before Adam: its first step moves a weight
    by the learning rate times the gradient's sign, which rounding flips where a gradient is ~0)."""
    from icil.config import EBMConfig, TrainConfig, parse_section
    from icil.ebm import EnergyModel
    from icil.methods.base import Batch, TaskSpec
    from icil.methods.registry import build_method, method_schema

    task = TaskSpec((7,), 2, 2)
    gen = torch.Generator().manual_seed(5)
    batch = Batch(torch.randn(3, 2, 16, 7, generator=gen), torch.randint(0, 2, (3, 2, 16), generator=gen),
                  torch.randn(3, 2, 16, 7, generator=gen))
    config = parse_section({}, method_schema(name, f"methods.{name}"), f"methods.{name}")

    def stepped():
        method = build_method(name, config, task, TrainConfig(), [1, 2, 3])
        if method.needs_energy_model:
            method.set_energy_model(EnergyModel(7, EBMConfig(), [1, 2, 3]))
        metrics = method.train_step(batch, 0)
        return {k: p.grad.clone() for k, p in method.named_parameters()}, metrics["loss"]

    grads_ours, loss_ours = stepped()
    with accel.torch_operators():
        grads_torch, loss_torch = stepped()
    assert close(loss_ours, loss_torch)
    for key, value in grads_ours.items():
        assert float((value - grads_torch[key]).abs().max()) <= 1e-4 * max(1e-2, float(grads_torch[key].abs().max())), key


def test_a_stale_build_lock_is_cleared_at_once(tmp_path: Path) -> None:
    """A killed build leaves torch's lock file: the next build removes it (with a warning) instead of
    waiting on it, however fresh it is; a live build holds our flock, and the next one waits for it."""
    import fcntl
    import threading
    import time

    (tmp_path / "lock").write_text("")
    with pytest.warns(UserWarning, match="stale build lock"), accel.build_guard(tmp_path):
        assert not (tmp_path / "lock").exists()
    entered = threading.Event()

    def build() -> None:
        with accel.build_guard(tmp_path):
            entered.set()

    with open(tmp_path / "icil.flock", "w") as live:
        fcntl.flock(live, fcntl.LOCK_EX)  # a build in progress
        waiter = threading.Thread(target=build)
        waiter.start()
        time.sleep(0.5)
        assert not entered.is_set()
    waiter.join(timeout=10)
    assert entered.is_set()
