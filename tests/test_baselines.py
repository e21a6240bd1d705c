"""Known-answer and gradient-path checks of the baselines RCAL, EDM and ValueDICE (appendix E.2)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from test_methods_contract import MEMBERS, default_config, job

from icil.config import TrainConfig
from icil.methods.base import Batch, TaskSpec
from icil.methods.edm import EDM
from icil.methods.registry import build_method
from icil.methods.valuedice import ValueDICE
from icil.training import NonFiniteLossError, TrainJob, train_members

TASK = TaskSpec(obs_shape=2, n_actions=3, n_envs=2)
EXPERT_PROBS = torch.tensor([0.6, 0.3, 0.1])


def random_batch(m: int = 3, b: int = 8, task: TaskSpec = TASK, seed: int = 0) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(m, task.n_envs, b, task.obs_dim, generator=gen)
    return Batch(obs, torch.randint(0, task.n_actions, (m, task.n_envs, b), generator=gen),
                 torch.randn(m, task.n_envs, b, task.obs_dim, generator=gen))


def one_state_fit(name: str, actions_of, iterations: int, config=None, lr: float = 1e-2) -> torch.Tensor:
    """Train ``name`` on one state (every observation is ones) with expert actions drawn by
    ``actions_of(iteration)`` -> [M, E, b]; returns the learnt action probabilities [M, A]."""
    method = build_method(name, config or default_config(name), TASK, TrainConfig(learning_rate=lr), [5, 6])
    obs = torch.ones(2, 2, 256, 2)
    for it in range(iterations):
        method.train_step(Batch(obs, actions_of(it), obs), it)
    return torch.softmax(method.policy_logits(obs[:, 0, :1]), -1)[:, 0].detach()


def sampled_expert_actions(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    return lambda it: torch.multinomial(EXPERT_PROBS, 2 * 2 * 256, replacement=True, generator=gen).reshape(2, 2, 256)


# ----------------------------------------------------------------------------------------- RCAL


def test_rcal_without_sparsity_is_bc(cartpole_demos: Path) -> None:
    bc = train_members(job("bc", cartpole_demos, MEMBERS[:2], None))
    cfg = default_config("rcal")
    cfg.sparsity_weight = 0.0
    rcal_job = job("rcal", cartpole_demos, MEMBERS[:2], None)
    rcal = train_members(TrainJob(**{**rcal_job.__dict__, "method_config": cfg}))
    assert bc.state_dict.keys() == rcal.state_dict.keys()
    for key, value in bc.state_dict.items():
        torch.testing.assert_close(value, rcal.state_dict[key], rtol=1e-4, atol=1e-5)


def test_rcal_risk_is_cross_entropy_plus_l1_of_implied_rewards() -> None:
    cfg = default_config("rcal")
    cfg.sparsity_weight, cfg.discount = 0.5, 0.9
    method = build_method("rcal", cfg, TASK, TrainConfig(), [1, 2, 3])
    batch = random_batch()
    with torch.no_grad():
        q, q_next = method.policy_logits(batch.obs.flatten(1, 2)), method.policy_logits(batch.next_obs.flatten(1, 2))
        actions = batch.actions.flatten(1)
        ce = F.cross_entropy(q.transpose(1, 2), actions, reduction="none")
        reward = q.gather(-1, actions.unsqueeze(-1)).squeeze(-1) - 0.9 * q_next.max(-1).values
        expected = (ce + 0.5 * reward.abs()).reshape(3, 2, 8).mean(-1)
        torch.testing.assert_close(method.env_risks(batch, None, None), expected)


def test_rcal_recovers_the_expert_action_distribution() -> None:
    """On one state the implied-reward penalty is a small bias: the policy still matches the expert."""
    learnt = one_state_fit("rcal", sampled_expert_actions(), 400)
    torch.testing.assert_close(learnt, EXPERT_PROBS.expand(2, 3), atol=0.05, rtol=0)


# ------------------------------------------------------------------------------------------ EDM


def test_edm_recovers_the_expert_action_distribution() -> None:
    learnt = one_state_fit("edm", sampled_expert_actions(), 400)
    torch.testing.assert_close(learnt, EXPERT_PROBS.expand(2, 3), atol=0.05, rtol=0)


def test_edm_sgld_climbs_the_log_density_and_refills_its_buffer() -> None:
    cfg = default_config("edm")
    cfg.sgld_noise, cfg.sgld_reinit, cfg.sgld_buffer_size, cfg.sgld_steps = 0.0, 0.0, 16, 50
    method: EDM = build_method("edm", cfg, TASK, TrainConfig(), [1, 2, 3])
    before = method.sgld_buffer.clone()
    samples = method.sample_negatives()
    assert samples.shape == (3, 2 * cfg.negatives_per_env, 2)
    assert samples.grad_fn is None and not samples.requires_grad
    with torch.no_grad():
        # Every sample came from its member's buffer and went back into it, higher on log-density.
        for m in range(3):
            rows = method.sgld_buffer[m]
            changed = ~(rows == before[m]).all(-1)
            assert changed.any()
            assert all(bool((rows == s).all(-1).any()) for s in samples[m])
            density_now = method.policy(rows[changed].unsqueeze(0).expand(3, -1, -1))[m].logsumexp(-1)
            density_before = method.policy(before[m][changed].unsqueeze(0).expand(3, -1, -1))[m].logsumexp(-1)
            assert torch.all(density_now > density_before)


# ------------------------------------------------------------------------------------ ValueDICE


@pytest.mark.parametrize("name", ["valuedice", "valuedice_irm"])
def test_valuedice_recovers_a_deterministic_expert(name: str) -> None:
    """On one state with an expert that always takes action 0, the actor learns to take it."""
    cfg = default_config(name)
    (cfg.valuedice if name.endswith("_irm") else cfg).actor_learning_rate = 1e-4
    learnt = one_state_fit(name, lambda it: torch.zeros(2, 2, 256, dtype=torch.long), 600, cfg)
    assert torch.all(learnt[:, 0] > 0.95), learnt


def actor_gradients(method: ValueDICE, batch: Batch) -> list[torch.Tensor | None]:
    risks = method.env_risks(batch, None, method.risk_draws(batch))
    return list(torch.autograd.grad(risks.sum(), list(method.actor.parameters()), allow_unused=True))


def test_valuedice_actor_learns_only_through_its_gumbel_actions(monkeypatch: pytest.MonkeyPatch) -> None:
    method: ValueDICE = build_method("valuedice", default_config("valuedice"), TASK, TrainConfig(), [1, 2, 3])
    batch = random_batch()
    assert all(g is not None and g.abs().sum() > 0 for g in actor_gradients(method, batch))
    straight = method.sample_actions
    monkeypatch.setattr(method, "sample_actions", lambda logits, noise: straight(logits, noise).detach())
    assert all(g is None for g in actor_gradients(method, batch))


def test_valuedice_orthogonality_penalises_off_diagonal_gram_entries() -> None:
    method: ValueDICE = build_method("valuedice", default_config("valuedice"), TASK, TrainConfig(), [1, 2])
    expected = torch.zeros(2)
    for layer in method.actor.mlp.linears:
        for m in range(2):
            w = layer.weight[m].detach()
            gram = w.T @ w
            expected[m] += (gram.pow(2).sum() - gram.diagonal().pow(2).sum())
    torch.testing.assert_close(method.orthogonality().detach(), expected, rtol=1e-5, atol=1e-6)


def test_valuedice_gradient_penalty_stays_finite_where_nu_is_flat() -> None:
    """Every ReLU of member 0's nu off (nu constant, its gradient exactly 0): the penalty is
    (||eps|| - 1)^2 as in the reference code and its derivative is finite, so a training step leaves
    nu's weights finite (without the eps the norm's derivative at 0 turned them to NaN)."""
    method: ValueDICE = build_method("valuedice", default_config("valuedice"), TASK, TrainConfig(), [1, 2])
    with torch.no_grad():
        method.nu.mlp.linears[0].bias[0] = -100.0
    batch = random_batch(m=2)
    penalty = method.gradient_penalty(batch, method.risk_draws(batch))
    assert torch.isfinite(penalty).all() and penalty[0].item() == pytest.approx(1.0, abs=1e-5)
    grads = torch.autograd.grad(penalty.sum(), list(method.nu.parameters()), allow_unused=True)
    assert all(g is None or torch.isfinite(g).all() for g in grads)
    method.train_step(batch, 0)
    assert all(torch.isfinite(p).all() for p in method.nu.parameters())


def test_valuedice_nu_and_actor_use_their_own_learning_rates() -> None:
    cfg = default_config("valuedice")
    method: ValueDICE = build_method("valuedice", cfg, TASK, TrainConfig(), [1, 2])
    actor_opt, nu_opt = method.optimisers()
    assert actor_opt.lr == cfg.actor_learning_rate == 1e-5
    assert nu_opt.lr == cfg.nu_learning_rate == 1e-3
    assert {id(p) for p in actor_opt.params} == {id(p) for p in method.actor.parameters()}
    assert {id(p) for p in nu_opt.params} == {id(p) for p in method.nu.parameters()}


def test_diverging_sgld_stops_the_run_naming_method_member_and_iteration(cartpole_demos: Path) -> None:
    """A huge SGLD step sends the negatives' logsumexp to infinity: caught at once, or marked failed."""
    cfg = default_config("edm")
    cfg.sgld_step_size = 1e30
    spec = TrainJob(**{**job("edm", cartpole_demos, MEMBERS[:2], None).__dict__, "method_config": cfg})
    with pytest.raises(NonFiniteLossError, match=r"method 'edm' .* member n_traj=\d, repetition=\d .* iteration 0"):
        train_members(spec)
    marked = train_members(TrainJob(**{**spec.__dict__, "train": TrainConfig(iterations=5, on_nonfinite="mark_failed")}))
    assert marked.failed.all() and (marked.failed_at == 0).all()
