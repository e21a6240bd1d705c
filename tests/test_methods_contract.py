"""The contract every registered method keeps, and known-answer checks of BC and IRMv1."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import TEST_MEMBERS

import example_method

from icil.config import EBMConfig, IRMConfig, TrainConfig, parse_section
from icil.data import demos as demo_io
from icil.ebm import EnergyModel
from icil.methods.base import Batch, Method, TaskSpec
from icil.methods.irm import irmv1_objective
from icil.methods.registry import build_method, method_schema, registered_methods
from icil.training import Member, MemberData, TrainJob, load_method, train_members

ITERS = 60
ALL_METHODS = registered_methods()


def default_config(name: str):
    return parse_section({}, method_schema(name, f"methods.{name}"), f"methods.{name}")


def job(name: str, demos_path: Path, members: list[Member], energy: Path | None, iterations: int = ITERS) -> TrainJob:
    demos = demo_io.load(demos_path)
    task = TaskSpec(demos.obs_dim, 2, demos.n_envs)
    return TrainJob(name, default_config(name), task, TrainConfig(iterations=iterations, log_every=20),
                    demos_path, members, pool_stride=3, env_name="cartpole", progress=False, energy_path=energy)


def with_energy(method: Method) -> Method:
    """Give a method that scores predictions an (untrained) energy model."""
    if method.needs_energy_model:
        method.set_energy_model(EnergyModel(method.task.obs_dim, EBMConfig(), method.seeds))
    return method


MEMBERS = TEST_MEMBERS[:4]


@pytest.mark.parametrize("name", ALL_METHODS)
def test_members_do_not_depend_on_their_batch(name: str, cartpole_demos: Path, cartpole_energy: Path) -> None:
    """Bit for bit: members 0 and 3 trained among four equal the same members trained as a pair in
    the other order (groups of one are never formed, see icil.parallel)."""
    together = train_members(job(name, cartpole_demos, MEMBERS, cartpole_energy))
    pair = train_members(job(name, cartpole_demos, [MEMBERS[3], MEMBERS[0]], cartpole_energy))
    for position, in_pair in ((0, 1), (3, 0)):
        for key, value in together.state_dict.items():
            assert torch.equal(value[position], pair.state_dict[key][in_pair]), key
        assert np.array_equal(together.history["loss"][:, position], pair.history["loss"][:, in_pair])


@pytest.mark.parametrize("name", ALL_METHODS)
def test_training_is_deterministic(name: str, cartpole_demos: Path, cartpole_energy: Path) -> None:
    a = train_members(job(name, cartpole_demos, MEMBERS[:2], cartpole_energy))
    b = train_members(job(name, cartpole_demos, MEMBERS[:2], cartpole_energy))
    for key in a.state_dict:
        assert torch.equal(a.state_dict[key], b.state_dict[key])
    assert all(np.array_equal(a.history[k], b.history[k]) for k in a.history)


def policy_cross_entropy(method: Method, data: MemberData) -> torch.Tensor:
    """Each member's cross entropy [M] on its own demonstrations (every environment's rows, padded)."""
    rows = [torch.cat([torch.arange(data.rows(i, e).start, data.rows(i, e).stop) for e in range(data.n_envs)])
            for i in range(data.n_members)]
    n = max(len(r) for r in rows)
    index = torch.stack([torch.cat([r, r[:1].expand(n - len(r))]) for r in rows])  # [M, n]
    valid = torch.stack([torch.arange(n) < len(r) for r in rows])
    with torch.no_grad():
        logits = method.policy_logits(data.obs[index])
        ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), data.actions[index].reshape(-1), reduction="none")
        return (ce.reshape(index.shape) * valid).sum(1) / valid.sum(1)


CROSS_ENTROPY_METHODS = [name for name in ALL_METHODS if not name.startswith("valuedice")]
"""Methods whose loss holds the policy's cross entropy; ValueDICE matches occupancies instead and,
at the appendix's actor learning rate of 1e-5, barely moves in a test's budget (its known-answer
test is in tests/test_baselines.py)."""


@pytest.mark.parametrize("name", CROSS_ENTROPY_METHODS)
def test_training_imitates_the_expert(name: str, cartpole_demos: Path, cartpole_energy: Path) -> None:
    """The policy's cross entropy on the member's own demonstrations falls well below its start."""
    spec = job(name, cartpole_demos, MEMBERS, cartpole_energy, iterations=300)
    result = train_members(spec)
    data = MemberData.from_demos(demo_io.load(cartpole_demos), MEMBERS, 3)
    seeds = [m.seed for m in MEMBERS]
    untrained = with_energy(build_method(name, spec.method_config, spec.task, spec.train, seeds))
    trained = load_method(name, spec.method_config, spec.task, spec.train, MEMBERS, result.state_dict)
    assert torch.all(policy_cross_entropy(trained, data) < 0.6 * policy_cross_entropy(untrained, data))
    assert result.state_dict and all(v.shape[0] == len(MEMBERS) for v in result.state_dict.values())


@pytest.mark.parametrize("name", ALL_METHODS)
def test_policy_logits_shape_and_every_parameter_learns(name: str) -> None:
    task = TaskSpec(obs_shape=7, n_actions=3, n_envs=2)
    method = with_energy(build_method(name, default_config(name), task, TrainConfig(), [1, 2, 3]))
    obs = torch.randn(3, 2, 8, 7)
    batch = Batch(obs, torch.randint(0, 3, (3, 2, 8)), torch.randn(3, 2, 8, 7))
    assert method.policy_logits(obs.reshape(3, 16, 7)).shape == (3, 16, 3)
    before = {k: v.detach().clone() for k, v in method.named_parameters()}
    metrics = method.train_step(batch, 0)
    assert metrics["loss"].shape == (3,)
    for key, value in method.named_parameters():
        assert not torch.equal(before[key], value.detach()), f"{name}: {key} was not updated"


def tiny(name: str) -> Method:
    return with_energy(build_method(name, default_config(name), TaskSpec(7, 3, 2), TrainConfig(), [1, 2, 3]))


SKIPS_NEXT_OBS = [name for name in ALL_METHODS if not tiny(name).uses_next_obs]


def test_bc_and_edm_declare_that_they_skip_next_obs() -> None:
    assert set(SKIPS_NEXT_OBS) == {"bc", "bc_irm", "edm", "edm_irm", *example_method.METHODS}


def test_the_example_of_docs_extending_is_registered() -> None:
    """docs/extending.md's example runs as written, and its IRM variant comes for free."""
    assert set(example_method.METHODS) <= set(ALL_METHODS)
    assert example_method.EntropyBC.__module__ == "example_method"


@pytest.mark.parametrize("name", SKIPS_NEXT_OBS)
def test_a_method_without_next_obs_trains_the_same(name: str) -> None:
    """``uses_next_obs`` False lets the sampler skip the gather: a batch without next_obs gives the
    identical step."""
    obs = torch.randn(3, 2, 8, 7)
    actions = torch.randint(0, 3, (3, 2, 8))
    with_next, without = tiny(name), tiny(name)
    for it in range(3):
        with_next.train_step(Batch(obs, actions, torch.randn(3, 2, 8, 7)), it)
        without.train_step(Batch(obs, actions, None), it)
    for key, value in with_next.state_dict().items():
        assert torch.equal(value, without.state_dict()[key]), key


def test_bc_recovers_the_expert_action_distribution() -> None:
    """One state, an expert that picks action 0/1/2 with probabilities 0.6/0.3/0.1."""
    task = TaskSpec(obs_shape=2, n_actions=3, n_envs=2)
    method = build_method("bc", default_config("bc"), task, TrainConfig(learning_rate=1e-2), [5, 6])
    probs = torch.tensor([0.6, 0.3, 0.1])
    gen = torch.Generator().manual_seed(0)
    obs = torch.ones(2, 2, 500, 2)
    for it in range(400):
        actions = torch.multinomial(probs, 2 * 2 * 500, replacement=True, generator=gen).reshape(2, 2, 500)
        method.train_step(Batch(obs, actions, obs), it)
    learnt = torch.softmax(method.policy_logits(obs[:, 0, :1]), -1)[:, 0]
    torch.testing.assert_close(learnt, probs.expand(2, 3), atol=0.03, rtol=0)


def test_irmv1_penalty_is_the_squared_gradient_at_unit_scale() -> None:
    """Compare the autograd penalty with a central finite difference of each environment's risk."""
    torch.manual_seed(0)
    logits = torch.randn(2, 2, 16, 3, dtype=torch.float64)
    actions = torch.randint(0, 3, (2, 2, 16))

    def risks(scale: torch.Tensor) -> torch.Tensor:
        scaled = logits * scale
        ce = torch.nn.functional.cross_entropy(scaled.reshape(-1, 3), actions.reshape(-1), reduction="none")
        return ce.reshape(2, 2, 16).mean(-1)

    cfg = IRMConfig(penalty_weight=5.0, anneal_iters=0, rescale=False)
    loss, r, penalty = irmv1_objective(lambda w: risks(w.double()), cfg, 0, 2, 2)
    eps = 1e-6
    ones = torch.ones(2, 2, 1, 1, dtype=torch.float64)
    numeric = torch.zeros(2, 2, dtype=torch.float64)
    for m in range(2):
        for e in range(2):
            up, down = ones.clone(), ones.clone()
            up[m, e] += eps
            down[m, e] -= eps
            numeric[m, e] = (risks(up)[m, e] - risks(down)[m, e]) / (2 * eps)
    torch.testing.assert_close(penalty.double(), numeric.pow(2), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(loss.double(), r.sum(1).double() + 5.0 * penalty.sum(1).double())


def test_irm_with_zero_penalty_equals_bc(cartpole_demos: Path) -> None:
    """bc_irm with lambda = 0 throughout is BC (the same gradient up to rounding)."""
    bc = train_members(job("bc", cartpole_demos, MEMBERS[:2], None))
    cfg = default_config("bc_irm")
    cfg.irm = IRMConfig(penalty_weight=0.0, anneal_iters=0, anneal_weight=0.0)
    irm_job = job("bc_irm", cartpole_demos, MEMBERS[:2], None)
    irm = train_members(TrainJob(**{**irm_job.__dict__, "method_config": cfg}))
    for key, value in bc.state_dict.items():
        torch.testing.assert_close(value, irm.state_dict[key], rtol=1e-4, atol=1e-5)
