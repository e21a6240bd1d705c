"""Vectorised evaluation of members, scaled return, and Table 3's random policies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from icil.config import SpuriousConfig, TrainConfig
from icil.data import demos as demo_io
from icil.envs import spurious
from icil.evaluation import EvalEnv, evaluate_members, scaled_return
from icil.methods.base import Batch, Method, TaskSpec
from icil.methods.bc import BCConfig
from icil.seeding import episode_seeds
from icil.table3 import table3_row, untrained_network_policy
from icil.training import Member, TrainJob, load_method, train_members


def balance(states: np.ndarray) -> np.ndarray:
    return (states[:, 2] + 0.5 * states[:, 3] > 0).astype(np.int64)


class ControllerPolicy(Method):
    """A 'trained' policy that is exactly the expert controller on the raw-state part of the obs."""

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        right = (obs[..., 2] + 0.5 * obs[..., 3] > 0).float()
        return torch.stack([1 - right, right], -1)

    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        raise NotImplementedError


def test_a_policy_equal_to_the_expert_matches_it_everywhere() -> None:
    spec = SpuriousConfig()
    method = ControllerPolicy(TaskSpec(7, 2, 2), TrainConfig(), None, [0, 1])
    envs = [EvalEnv(spurious.test_matrix(spec, s), 3.0) for s in (1, 2)]
    seeds = [episode_seeds(0, "t", m, count=4) for m in range(2)]
    res = evaluate_members(method, "CartPole-v1", envs, spec, balance, seeds, noise_seed=0, progress=False)
    np.testing.assert_array_equal(res.action_match, [1.0, 1.0])
    np.testing.assert_array_equal(res.mean_return, [500.0, 500.0])


def test_member_results_do_not_depend_on_grouping(cartpole_demos: Path) -> None:
    demos = demo_io.load(cartpole_demos)
    task = TaskSpec(demos.obs_dim, 2, 2)
    members = [Member(1, 0, 3), Member(2, 1, 4)]
    job = TrainJob("bc", BCConfig(), task, TrainConfig(iterations=50), cartpole_demos, members, 3, "cartpole",
                   progress=False)
    result = train_members(job)
    spec = SpuriousConfig()
    envs = [EvalEnv(spurious.test_matrix(spec, 10 + i), 3.0) for i in range(2)]
    seeds = [episode_seeds(0, "g", i, count=5) for i in range(2)]
    both = evaluate_members(load_method("bc", BCConfig(), task, job.train, members, result.state_dict),
                            "CartPole-v1", envs, spec, balance, seeds, 0, progress=False)
    for i in range(2):
        alone = load_method("bc", BCConfig(), task, job.train, [members[i]],
                            {k: v[i:i + 1] for k, v in result.state_dict.items()})
        single = evaluate_members(alone, "CartPole-v1", envs[i:i + 1], spec, balance, seeds[i:i + 1], 0,
                                  progress=False)
        assert single.mean_return[0] == both.mean_return[i]
        assert single.action_match[0] == both.action_match[i]


def test_scaled_return() -> None:
    np.testing.assert_allclose(scaled_return([19.12, 500.0, 259.56], 19.12, 500.0), [0.0, 1.0, 0.5])


def test_table3_row_measures_three_policies() -> None:
    row = table3_row("CartPole-v1", lambda s, active: balance(s), episodes=20, n_nets=4, hidden=[64, 64],
                     activation="elu", seed=0)
    assert row["expert"]["mean"] == 500.0 and row["expert"]["episodes"] == 20
    assert 8.0 <= row["uniform"]["mean"] <= 60.0
    assert row["untrained_network"]["mean"] < 500.0
    again = table3_row("CartPole-v1", lambda s, active: balance(s), episodes=20, n_nets=4, hidden=[64, 64],
                       activation="elu", seed=0)
    assert again == row


def test_untrained_networks_differ_per_net() -> None:
    act = untrained_network_policy("CartPole-v1", n_nets=4, per_net=50, hidden=[64, 64], activation="elu", seed=0)
    states = np.random.default_rng(0).normal(size=(200, 4))
    actions = act(np.tile(states[:50], (4, 1)), np.ones(200, bool)).reshape(4, 50)
    assert len({tuple(a) for a in actions}) > 1
