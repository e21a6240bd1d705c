"""ICIL (appendix C, Algorithm 2): gradient routing, and that phi becomes environment-invariant."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from icil.config import EBMConfig, TrainConfig
from icil.data import demos as demo_io
from icil.ebm import EnergyModel
from icil.methods.base import Batch, TaskSpec
from icil.methods.icil import ICIL, ROUTES, ICILConfig
from icil.nn.batched import BatchedMLP, member_generators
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


@pytest.mark.parametrize("term, expected", [("inv", {"phi"}), ("dyn", set(ROUTES["dyn"])), ("mi", set()),
                                            ("pi", {"phi", "policy"}), ("energy", set())])
def test_released_code_variant(term: str, expected: set[str], batch: Batch) -> None:
    weights = {f"w_{t}": float(t == term) for t in TERMS}
    method = icil(TaskSpec(7, 2, 2), [1, 2], released_code=True, **weights)
    assert updated_groups(method, batch) == expected | OWN
    stepped = [set(map(id, opt.params)) for opt in method.optimisers()]
    for p in [*method.phi.parameters(), *method.policy.parameters()]:
        assert sum(id(p) in s for s in stepped) == 2  # phi and pi take two Adam steps per iteration


def test_mine_ascends_and_classifier_descends(batch: Batch) -> None:
    """T's gradient is that of -MI and c_s's that of its own cross entropy (two twin members sets
    with the same seeds draw the same permutation)."""
    method = icil(TaskSpec(7, 2, 2), [1, 2])
    method.compute_gradients(batch)
    twin = icil(TaskSpec(7, 2, 2), [1, 2])
    terms = twin.loss_terms(batch)
    (terms["classifier"].sum() - terms["mi"].sum()).backward()
    for name in ("mine", "c_s"):
        for p, q in zip(getattr(method, name).parameters(), getattr(twin, name).parameters()):
            assert p.grad is not None and float(p.grad.abs().sum()) > 0
            if name == "mine":
                torch.testing.assert_close(p.grad, q.grad)
    # c_s's own gradient excludes the encoder's invariance term, which pushes the other way
    only_classifier = icil(TaskSpec(7, 2, 2), [1, 2])
    cls = only_classifier.loss_terms(batch)["classifier"].sum()
    grads = torch.autograd.grad(cls, list(only_classifier.c_s.parameters()))
    for p, g in zip(method.c_s.parameters(), grads):
        torch.testing.assert_close(p.grad, g)


def test_environment_classifier_on_phi_is_near_chance(cartpole_demos: Path) -> None:
    """After a short training on two environments, ICIL's environment classifier c_s on phi(x) is
    close to chance, while the same classifier trained on the raw observation is not."""
    demos = demo_io.load(cartpole_demos)
    members = [Member(6, 0, 41)]
    data = MemberData.from_demos(demos, members, pool_stride=6)
    method = icil(TaskSpec(demos.obs_dim, 2, 2), [41])
    sampler = MinibatchSampler(data, members, per_env=32)
    for it in range(1500):
        method.train_step(sampler.sample(), it)
    obs = torch.cat([data.obs[data.rows(0, e)] for e in range(2)]).unsqueeze(0)
    env = torch.cat([torch.full((int(data.counts[0, e]),), e) for e in range(2)])
    with torch.no_grad():
        on_phi = (method.c_s(method.phi(obs))[0].argmax(-1) == env).float().mean()
    raw = BatchedMLP(demos.obs_dim, 2, [64, 64], "elu", member_generators([41]))
    opt = torch.optim.Adam(raw.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(1500):
        idx = torch.randint(len(env), (64,), generator=gen)
        loss = F.cross_entropy(raw(obs[:, idx])[0], env[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        on_raw = (raw(obs)[0].argmax(-1) == env).float().mean()
    assert on_raw > 0.8, float(on_raw)
    assert abs(float(on_phi) - 0.5) < 0.1, float(on_phi)


@pytest.mark.parametrize("term, route", [("pi", ("policy",)), ("dyn", ("psi", "g_s")), ("inv", ("phi", "c_s"))])
def test_the_gradient_routes_are_built_from_routes(term: str, route: tuple[str, ...], batch: Batch,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Change one entry of ROUTES and the groups that receive that term's gradient change with it."""
    import icil.methods.icil as icil_module

    monkeypatch.setitem(icil_module.ROUTES, term, route)
    weights = {f"w_{t}": float(t == term) for t in TERMS}
    method = icil(TaskSpec(7, 2, 2), [1, 2], **weights)
    assert updated_groups(method, batch) == set(route) | OWN


def test_diagnostics_say_how_often_the_energy_prefers_the_expert(batch: Batch) -> None:
    method = icil(TaskSpec(7, 2, 2), [1, 2])
    diag = method.diagnostics(batch)
    assert set(diag) == {"energy_prefers_expert", "energy_action_gap", "energy_spread"}
    assert all(v.shape == (2,) for v in diag.values())
    assert ((diag["energy_prefers_expert"] >= 0) & (diag["energy_prefers_expert"] <= 1)).all()
    assert (diag["energy_action_gap"] > 0).all() and (diag["energy_spread"] > 0).all()
    # by hand for member 0: the expert's action has the lowest predicted-next-observation energy
    m, e, b = batch.actions.shape
    obs, actions, _ = batch.flat()
    with torch.no_grad():
        s = method.phi(obs)
        eta = method.mu(batch.obs.reshape(m * e, b, 7)).reshape(m, e * b, -1)
        energies = torch.stack([method.energy_model(method._next_obs(
            s, eta, F.one_hot(torch.full_like(actions, a), 2).float(), "energy")) for a in range(2)], -1)
    assert torch.allclose(diag["energy_prefers_expert"], (energies.argmin(-1) == actions).float().mean(1))
