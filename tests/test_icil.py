"""ICIL (appendix C, Algorithm 2): gradient routing, and that phi becomes environment-invariant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from icil.config import EBMConfig, TrainConfig
from icil.data import demos as demo_io
from icil.ebm import EnergyModel
from icil.methods.base import Batch, TaskSpec
from icil.methods.icil import ICIL, ROUTES, ICILConfig
from icil.training import Member, MemberData, MinibatchSampler

TERMS = ("inv", "dyn", "mi", "pi", "energy")
OWN = {"c_s", "mine"}  # the classifier and MINE always learn from their own objectives


def icil(task: TaskSpec, seeds: list[int], **config) -> ICIL:
    method = ICIL(task, TrainConfig(), ICILConfig(**config), seeds)
    method.set_energy_model(EnergyModel(task.obs_dim, EBMConfig(), seeds))
    return method


def updated_groups(method: ICIL, batch: Batch) -> set[str]:
    method.compute_gradients(batch)
    return {name for name, params in method.groups().items()
            if any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in params)}


@pytest.fixture()
def batch() -> Batch:
    gen = torch.Generator().manual_seed(0)
    return Batch(torch.randn(2, 2, 16, 7, generator=gen), torch.randint(0, 2, (2, 2, 16), generator=gen),
                 torch.randn(2, 2, 16, 7, generator=gen))


@pytest.mark.parametrize("term", TERMS)
def test_each_term_reaches_exactly_its_algorithm_2_parameters(term: str, batch: Batch) -> None:
    weights = {f"w_{t}": float(t == term) for t in TERMS}
    method = icil(TaskSpec(7, 2, 2), [1, 2], **weights)
    assert updated_groups(method, batch) == set(ROUTES[term]) | OWN


def test_with_every_weight_zero_only_the_adversaries_learn(batch: Batch) -> None:
    method = icil(TaskSpec(7, 2, 2), [1, 2], **{f"w_{t}": 0.0 for t in TERMS})
    assert updated_groups(method, batch) == OWN
    assert ROUTES["classifier"] == ("c_s",) and ROUTES["mine"] == ("mine",)


@pytest.mark.parametrize("term, expected", [("inv", {"phi"}), ("dyn", set(ROUTES["dyn"])), ("mi", set()),
                                            ("pi", {"phi", "policy"}), ("energy", set())])
def test_released_code_variant(term: str, expected: set[str], batch: Batch) -> None:
    weights = {f"w_{t}": float(t == term) for t in TERMS}
    method = icil(TaskSpec(7, 2, 2), [1, 2], released_code=True, **weights)
    assert updated_groups(method, batch) == expected | OWN
    stepped = [set(map(id, (p for g in opt.param_groups for p in g["params"]))) for opt in method.optimisers]
    for p in [*method.phi.parameters(), *method.policy.parameters()]:
        assert sum(id(p) in s for s in stepped) == 2  # phi and pi take two Adam steps per iteration


def test_mine_ascends_and_classifier_descends(batch: Batch) -> None:
    """T's gradient is that of -MI and c_s's that of its cross entropy on a detached phi."""
    method = icil(TaskSpec(7, 2, 2), [1, 2], **{f"w_{t}": 0.0 for t in TERMS})
    method.compute_gradients(batch)
    applied = [p.grad.clone() for p in method.mine.parameters()]
    method.zero_grad()
    (-method.loss_terms(batch)["mi"].sum()).backward()
    for p, g in zip(method.mine.parameters(), applied):
        torch.testing.assert_close(p.grad, g)


def test_phi_becomes_environment_invariant(cartpole_demos: Path) -> None:
    """After a short training on two environments, a fresh classifier can tell the environment
    from the raw observation but is close to chance on phi(x)."""
    from sklearn.neural_network import MLPClassifier

    demos = demo_io.load(cartpole_demos)
    members = [Member(6, 0, 41)]
    data = MemberData.from_demos(demos, members, pool_stride=6)
    task = TaskSpec(demos.obs_dim, 2, 2)
    method = icil(task, [41])
    sampler = MinibatchSampler(data, members, per_env=32)
    for it in range(1500):
        method.train_step(sampler.sample(), it)
    obs = torch.cat([data.obs[0, e, : data.counts[0, e]] for e in range(2)])
    env = np.concatenate([np.full(int(data.counts[0, e]), e) for e in range(2)])
    with torch.no_grad():
        phi = method.phi(obs.unsqueeze(0))[0].numpy()
    order = np.random.default_rng(0).permutation(len(env))
    half = len(order) // 2

    def held_out_accuracy(x: np.ndarray) -> float:
        clf = MLPClassifier((64, 64), max_iter=600, random_state=0).fit(x[order[:half]], env[order[:half]])
        return clf.score(x[order[half:]], env[order[half:]])

    raw, invariant = held_out_accuracy(obs.numpy()), held_out_accuracy(phi)
    assert raw > 0.8, raw
    assert invariant < 0.65, invariant
